"""The assist's command to a gateway: the one fast message in a FIXED LIST LAYOUT.

``ForceCommand = [1, "command", seq, stamp_ns, sender, device_id, trial_id, task, state_seq,
force_n[3], flags, model_version, hold_s]`` (13 items; why a list and not a map or a struct:
:mod:`wire.messages`). :func:`encode_command` is the assist's hot-path encoder.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from wire.codec import (
    SCHEMA_VERSION,
    Vec3,
    _check_header,
    _float,
    _new,
    _packb,
    _uint,
    _unpack,
    _vec3,
)
from wire.errors import InvalidValue, MalformedPayload
from wire.map_codec import _str

__all__ = ["ForceCommand", "encode_command"]

_id = _str(128)  # a device id or task name: a str of at most 128 characters


@dataclass(frozen=True)
class ForceCommand:
    """An assist force for one device's running trial, answering the state numbered ``state_seq``.

    ``force_n`` (3,) N is the assist to add on top of the task impedance (before device-side
    safety). The command names whom it is for (``device_id``, ``trial_id``, ``task``) so a
    gateway refuses one meant for another device or trial, who sent it (``sender``: a random
    id per assist instance, so two publishers cannot interleave), the model that computed it
    (``model_version``, 0 = none) and how long it may be held (``hold_s``: the gateway holds it
    at most this long, capped by its own limit, then its watchdog ramps the assist to zero).
    """

    seq: int
    stamp_ns: int
    state_seq: int
    force_n: Vec3
    flags: int = 0
    model_version: int = 0
    device_id: str = ""
    trial_id: int = 0
    task: str = ""
    sender: int = 0
    hold_s: float = 0.008

    KIND: ClassVar[str] = "command"
    # two ids of up to 128 characters, each up to 4 bytes in UTF-8, plus the fixed fields
    MAX_BYTES: ClassVar[int] = 1280
    LENGTH: ClassVar[int] = 13

    def _to_wire(self) -> bytes:
        return encode_command(
            self.seq, self.stamp_ns, self.state_seq, _vlist(self.force_n), int(self.flags),
            self.model_version, self.device_id, self.trial_id, self.task, self.sender,
            self.hold_s,
        )  # fmt: skip

    @classmethod
    def _from_wire(cls, payload: Any) -> "ForceCommand":
        obj = _unpack(payload, cls.MAX_BYTES)
        if type(obj) is not tuple:
            raise MalformedPayload(f"top level is {type(obj).__name__}, expected array")
        _check_header(obj, cls.KIND, cls.LENGTH)
        _, _, seq, stamp, sender, device_id, trial_id, task, state_seq, force, flags, model_version, hold = obj
        hold_s = _float(hold, "hold_s")
        if not 0.0 < hold_s <= 1.0:
            raise InvalidValue(f"hold_s={hold_s!r} must be in (0, 1] s")
        msg = _new(cls)
        msg.__dict__.update(
            seq=_uint(seq, "seq"),
            stamp_ns=_uint(stamp, "stamp_ns"),
            state_seq=_uint(state_seq, "state_seq"),
            force_n=_vec3(force, "force_n"),
            flags=_uint(flags, "flags"),
            model_version=_uint(model_version, "model_version"),
            device_id=_id(device_id, "device_id"),
            trial_id=_uint(trial_id, "trial_id"),
            task=_id(task, "task"),
            sender=_uint(sender, "sender"),
            hold_s=hold_s,
        )
        return msg


def encode_command(
    seq: int, stamp_ns: int, state_seq: int, force_n: Any, flags: int, model_version: int,
    device_id: str, trial_id: int, task: str, sender: int, hold_s: float,
) -> bytes:  # fmt: skip
    """Hot-path encoder of a ForceCommand: ``force_n`` a list/tuple of 3 Python floats.

    Layout: ``[1, "command", seq, stamp_ns, sender, device_id, trial_id, task, state_seq,
    force_n[3], flags, model_version, hold_s]`` (13 items).
    """
    return _packb([SCHEMA_VERSION, "command", seq, stamp_ns, sender, device_id, trial_id, task,
                   state_seq, force_n, flags, model_version, hold_s])  # fmt: skip


def _vlist(v: Any) -> list[float]:
    return [float(v[0]), float(v[1]), float(v[2])]
