"""What the learner asks a gateway: the trials it keeps, and a trial's device-side record.

The gateway keeps a short history of each trial's full 1 kHz record. The learner asks for it
to repair a recording the stream lost samples of, and to catch up on trials that ended while
it was down. Every failure comes back as a :class:`RecordingRefused` that says why, or as an
empty list: a gateway that does not answer never stops the learner.
"""

from __future__ import annotations

import logging

from learner.recording import RecordingRefused, TrialRecording
from wire.keys import Keys
from wire.messages import TrialRecord
from wire.rpc import PeerUnavailable, RemoteError, call

log = logging.getLogger("rehab.learner")

__all__ = ["DeviceRecords"]


class DeviceRecords:
    """Queries one bus's gateways, each bounded by ``timeout_s``."""

    def __init__(self, session, keys: Keys, timeout_s: float) -> None:
        self.session, self.keys, self.timeout_s = session, keys, timeout_s

    def kept(self, device: str) -> list[dict]:
        """The trials ``device`` still keeps (its ``list`` op's entries); [] if it does not answer."""
        try:
            return list(call(self.session, self.keys.for_device(device).trials, "list", {}, self.timeout_s)["trials"])
        except (PeerUnavailable, RemoteError, KeyError, TypeError) as exc:
            log.info("could not list the trials %s keeps: %s", device, exc)
            return []

    def record(self, recording: TrialRecording, with_metrics: bool = False):
        """The device's record of ``recording``'s trial as ``TrialRecording.repaired`` takes it
        (with the device's task metrics too if ``with_metrics``); RecordingRefused if none."""
        keys = self.keys.for_device(recording.device_id)
        trial_id = recording.meta["trial_id"]
        try:
            record: TrialRecord = call(self.session, keys.trial(trial_id), "get", {}, self.timeout_s,
                                       payload_type=TrialRecord)
        except (PeerUnavailable, RemoteError) as exc:
            raise RecordingRefused(
                f"trial {recording.trial_uid}: {recording.missing} sample(s) missing in {recording.gaps} "
                f"gap(s) and the device record is unavailable ({exc})"
            ) from None
        rows = record.rows()
        cols = {name: i for i, name in enumerate(record.columns)}
        try:
            def vec(prefix: str):
                return rows[:, [cols[f"{prefix}_{axis}"] for axis in "xyz"]]
            data = {"seq": rows[:, cols["seq"]].astype("int64"), "trial_time_s": rows[:, cols["trial_time_s"]],
                    "position_m": vec("position_m"), "velocity_m_s": vec("velocity_m_s"),
                    "acceleration_m_s2": vec("acceleration_m_s2"), "force_n": vec("force_n"),
                    "assist_force_n": vec("assist_force_n")}
        except KeyError as exc:
            raise RecordingRefused(f"trial {recording.trial_uid}: device record lacks column {exc}") from None
        if record.dropped_rows:
            raise RecordingRefused(f"trial {recording.trial_uid}: the device record itself dropped "
                                   f"{record.dropped_rows} row(s)")
        return (data, dict(record.metrics)) if with_metrics else data
