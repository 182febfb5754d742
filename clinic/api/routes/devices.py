"""Devices: online state from liveliness, status and faults, protective stop / re-arm, telemetry."""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response
from fastapi.responses import StreamingResponse

from clinic.api.deps import (BusDep, ClinicDep, Reader, Rearmer, Stopper, StreamReader,
                             audit_note, errors)
from clinic.api.schemas import DeviceLoopPublic, DevicePublic, StreamTicketPublic
from clinic.bus import DeviceInfo
from clinic.service import bus_error
from clinic.bus import BusError
from clinic.telemetry import Decimator, sse_comment, sse_event

router = APIRouter(prefix="/devices", tags=["devices"])
DeviceIdPath = Annotated[str, Path(max_length=64, examples=["sim-1"])]
_ESTOP_NOTE = (
    "**Software protective stop only.** The device commands zero assistance and holds. The "
    "hardware emergency stop of the robot is wired outside all software and is not reachable "
    "through this API; it must stay within the therapist's reach. Any role, viewer included, may "
    "trigger a protective stop.")
KEEPALIVE_S = 15.0


def _public(info: DeviceInfo) -> DevicePublic:
    return DevicePublic(device_id=info.device_id, online=info.online, state=info.state,
                        faults=list(info.faults), current_trial_id=info.current_trial_id,
                        kind=info.kind, last_seen_ns=info.last_seen_ns,
                        loop=DeviceLoopPublic(**info.loop) if info.loop else None)


def _call(fn, *args):
    try:
        return fn(*args)
    except BusError as exc:
        raise bus_error(exc) from None


@router.get("", response_model=list[DevicePublic], responses=errors(503), summary="List devices")
def list_devices(caller: Reader, bus: BusDep) -> list[DevicePublic]:
    return [_public(d) for d in _call(bus.list_devices)]


@router.get("/{device_id}", response_model=DevicePublic, responses=errors(404, 503),
            summary="Get a device's status and faults")
def get_device(device_id: DeviceIdPath, caller: Reader, bus: BusDep) -> DevicePublic:
    return _public(_call(bus.device_status, device_id))


@router.post("/{device_id}/protective-stop", response_model=DevicePublic,
             responses=errors(404, 409, 503), summary="Software protective stop of a device",
             description=_ESTOP_NOTE)
def protective_stop(device_id: DeviceIdPath, caller: Stopper, bus: BusDep,
                    request: Request) -> DevicePublic:
    info = _call(bus.protective_stop, device_id)
    audit_note(request, f"device {device_id} -> {info.state}")
    return _public(info)


@router.post("/{device_id}/rearm", response_model=DevicePublic, responses=errors(404, 409, 503),
             summary="Re-arm a device after a protective stop",
             description="Refused (409) while the device reports a fault. " + _ESTOP_NOTE.split(".")[0] + ".")
def rearm(device_id: DeviceIdPath, caller: Rearmer, bus: BusDep, request: Request) -> DevicePublic:
    info = _call(bus.rearm, device_id)
    audit_note(request, f"device {device_id} -> {info.state}")
    return _public(info)


async def _pump(source, queue: asyncio.Queue) -> None:
    try:
        async for sample in source:
            await queue.put(sample)
    finally:
        await queue.put(None)


class _SlotStream(StreamingResponse):
    """A stream that gives its token's slot back however it ends (finished, client gone, error),
    even if its body never started."""

    def __init__(self, content, release, **kwargs) -> None:
        super().__init__(content, **kwargs)
        self._release = release

    async def __call__(self, scope, receive, send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self._release()


def _streams_full(token_id: str, limit: int) -> str:
    return (f"token {token_id} already has {limit} telemetry streams open (the limit); "
            "close one before opening another")


@router.post("/{device_id}/telemetry/tickets", status_code=201, response_model=StreamTicketPublic,
             responses=errors(404, 429, 503),
             summary="A single-use ticket that opens one telemetry stream (for a browser)",
             description="A browser's `EventSource` cannot send the Authorization header, and a "
                         "bearer token must never be put in a URL (URLs land in logs). This "
                         "ticket, passed as `?ticket=` to GET /devices/{device_id}/telemetry, "
                         "opens one stream of this device within `expires_in_s` (30 s) and "
                         "is then used up; the token's validity and its stream bound are "
                         "checked when the stream opens.")
def telemetry_ticket(device_id: DeviceIdPath, caller: Reader, clinic: ClinicDep,
                     request: Request, response: Response) -> StreamTicketPublic:
    _call(clinic.bus.device_status, device_id)
    # A browser's EventSource cannot read the status of a refused stream: refuse here, where the
    # page can show the API's words, when the stream could not open anyway.
    if clinic.streams.open_streams(caller.token_id) >= clinic.streams.per_token:
        raise HTTPException(429, _streams_full(caller.token_id, clinic.streams.per_token))
    issued = clinic.tickets.issue(caller.token_id, device_id, time.monotonic())
    audit_note(request, f"stream ticket for {device_id}")
    response.headers["Cache-Control"] = "no-store"
    return StreamTicketPublic(ticket=issued.ticket, device_id=device_id,
                              expires_in_s=issued.expires_in_s,
                              url=f"/devices/{device_id}/telemetry?ticket={issued.ticket}")


@router.get("/{device_id}/telemetry", responses={
    **errors(404, 429, 503),
    200: {"description": "`text/event-stream`: `event: state` with a JSON state sample, "
                         "decimated by sample time; `event: end` when the device stream ends.",
          "content": {"text/event-stream": {"schema": {"type": "string"}}}}},
    response_class=StreamingResponse, summary="Live state stream (Server-Sent Events, ~50 Hz)",
    description="Authenticated by the Authorization header, or by `?ticket=` (a single-use "
                "stream ticket, for a browser's EventSource). A token may hold "
                "`telemetry_streams_per_token` streams (default 4) open at once; the next is "
                "refused with 429 until one closes. Opening a stream is audited (one row per "
                "stream).")
async def telemetry(device_id: DeviceIdPath, caller: StreamReader, clinic: ClinicDep,
                    rate_hz: Annotated[float | None, Query(ge=1, le=200, description=
                                       "Decimate to this rate (default: the service's, ~50 Hz)")] = None,
                    max_events: Annotated[int | None, Query(ge=1, le=10_000_000, description=
                                          "End the stream after this many events")] = None):
    _call(clinic.bus.device_status, device_id)
    rate = min(rate_hz or clinic.settings.telemetry_rate_hz, clinic.settings.telemetry_rate_hz)
    if not clinic.streams.acquire(caller.token_id):
        raise HTTPException(429, _streams_full(caller.token_id, clinic.streams.per_token))

    async def events():
        decimator, queue, sent = Decimator(rate), asyncio.Queue(maxsize=1000), 0
        source = clinic.bus.telemetry(device_id, rate)
        task = asyncio.create_task(_pump(source, queue))
        try:
            while max_events is None or sent < max_events:
                try:
                    sample = await asyncio.wait_for(queue.get(), KEEPALIVE_S)
                except TimeoutError:
                    yield sse_comment("keep-alive")
                    continue
                if sample is None:
                    yield sse_event({"device_id": device_id}, event="end")
                    return
                if decimator.keep(int(sample.get("stamp_ns", 0))):
                    yield sse_event(sample, event_id=sent)
                    sent += 1
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
            aclose = getattr(source, "aclose", None)
            if aclose is not None:
                with contextlib.suppress(Exception):
                    await aclose()

    return _SlotStream(events(), lambda: clinic.streams.release(caller.token_id),
                       media_type="text/event-stream",
                       headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
