"""Recording one trial from the live state stream, and storing finished trials crash-safe.

The 1 kHz state stream is best effort (Zenoh drops under congestion and loses everything sent
while a router restarts), so a recording never trusts it to be complete: every sample carries
the device's sequence number, gaps are counted as they happen, and at the end of the trial a
recording with gaps is either repaired from the device's own record of the trial or refused
with the reason — never silently thinned.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import numpy as np

from learner.demonstration import Demonstration
from learner.storage import atomic_write

__all__ = ["TrialRecording", "RecordedTrial", "RecordingStore", "RecordingRefused"]

_FIELDS = ("trial_time_s", "position_m", "velocity_m_s", "acceleration_m_s2", "force_n", "assist_force_n")


class RecordingRefused(Exception):
    """A trial cannot be kept as a demonstration; the message says why."""


@dataclass
class RecordedTrial:
    """A finished trial: full-rate arrays (n,) / (n, 3) and where they came from."""

    trial_uid: str
    task: str
    device_id: str
    session_id: str
    seq: np.ndarray
    trial_time_s: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    force_n: np.ndarray
    assist_force_n: np.ndarray
    source: str = "stream"
    metrics: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        return int(self.seq.size)

    def to_demonstration(
        self, axes: tuple[int, ...], stiffness_n_m, damping_n_s_m, rate_hz: float = 100.0
    ) -> Demonstration:
        """The trial on the task axes, decimated to ``rate_hz`` (the paper logs at 100 Hz).

        The samples kept are the rows nearest the moments k / ``rate_hz`` of the trial's own
        clock (t = 0 at its first sample on the device), not every n-th row: a recording stored
        before the learner checked the device's row count (``complete_for``) may lack the
        trial's first few rows, and every n-th row from there sampled that demonstration a few
        ms off the others' grid — enough to move the held-out selection of K (a full demo's
        door: K = 2 live against K = 3 on the same seeds offline, issue 14).
        """
        t = self.trial_time_s
        if t.size < 2:
            raise RecordingRefused(f"trial {self.trial_uid} has {t.size} sample(s); at least 2 are needed")
        native = (t.size - 1) / max(t[-1] - t[0], 1e-9)
        ix = np.array(axes, dtype=int)
        sl = _grid_rows(t, rate_hz, 0.5 / native) if native / rate_hz >= 1.5 else slice(None)
        return Demonstration(
            time_s=t[sl],
            position_m=self.position_m[sl][:, ix],
            velocity_m_s=self.velocity_m_s[sl][:, ix],
            acceleration_m_s2=self.acceleration_m_s2[sl][:, ix],
            force_n=self.force_n[sl][:, ix],
            stiffness_n_m=stiffness_n_m,
            damping_n_s_m=damping_n_s_m,
            trial_id=self.trial_uid,
            meta={"source": self.source, **self.meta},
        )


def _grid_rows(t: np.ndarray, rate_hz: float, slack_s: float) -> np.ndarray:
    """Indices of the rows of ``t`` (increasing) nearest the moments k / ``rate_hz`` that lie
    within the recording (give or take ``slack_s``, half a native sample), each row within half
    a period of its moment."""
    period = 1.0 / rate_hz
    grid = np.arange(math.ceil((t[0] - slack_s) / period), math.floor((t[-1] + slack_s) / period) + 1) * period
    after = np.clip(np.searchsorted(t, grid), 1, t.size - 1)
    nearest = np.where(np.abs(t[after] - grid) < np.abs(t[after - 1] - grid), after, after - 1)
    keep = np.abs(t[nearest] - grid) <= 0.5 * period
    return np.unique(nearest[keep])


class TrialRecording:
    """Accumulates one trial's samples in order of arrival; counts sequence gaps."""

    def __init__(self, trial_uid: str, task: str, device_id: str, session_id: str, meta: dict | None = None):
        self.trial_uid, self.task, self.device_id, self.session_id = trial_uid, task, device_id, session_id
        self.meta = dict(meta or {})
        self._rows: list[tuple] = []
        self._last_seq: int | None = None
        self.missing = 0
        self.gaps = 0
        self.out_of_order = 0

    def add(self, seq: int, trial_time_s: float, position_m, velocity_m_s, acceleration_m_s2, force_n,
            assist_force_n=(0.0, 0.0, 0.0)) -> None:
        """Append one state sample (the vectors are (3,) sequences; assist = what was applied)."""
        if self._last_seq is not None:
            if seq <= self._last_seq:
                self.out_of_order += 1
                return
            jump = seq - self._last_seq - 1
            if jump > 0:
                self.gaps += 1
                self.missing += jump
        self._last_seq = seq
        self._rows.append((seq, trial_time_s, tuple(position_m), tuple(velocity_m_s), tuple(acceleration_m_s2),
                           tuple(force_n), tuple(assist_force_n)))

    @property
    def n_samples(self) -> int:
        return len(self._rows)

    @property
    def complete(self) -> bool:
        """No gap in the sequence received so far (see :meth:`complete_for` at the trial's end)."""
        return self.missing == 0

    def complete_for(self, metrics: dict | None) -> bool:
        """No gap, and every row the device says the trial had (its ``n_rows``, when given): a
        first or last state message lost, or arriving after the trial's end event (states and
        events travel on different keys, unordered), leaves no gap in the sequence."""
        n_rows = (metrics or {}).get("n_rows")
        expected = n_rows if isinstance(n_rows, int) and not isinstance(n_rows, bool) else None
        return self.complete and (expected is None or self.n_samples == expected)

    def finish(self, metrics: dict | None = None) -> RecordedTrial:
        """The recording as arrays; raises RecordingRefused if it has gaps or lacks rows the
        device's ``metrics`` count (see ``repaired``)."""
        if not self._rows:
            raise RecordingRefused(f"trial {self.trial_uid}: no samples were received")
        if not self.complete:
            raise RecordingRefused(
                f"trial {self.trial_uid}: {self.missing} sample(s) missing in {self.gaps} gap(s)"
            )
        if not self.complete_for(metrics):
            raise RecordingRefused(f"trial {self.trial_uid}: {self.n_samples} sample(s) received of "
                                   f"the {metrics['n_rows']} the device recorded")
        seq = np.array([r[0] for r in self._rows], dtype=np.int64)
        t = np.array([r[1] for r in self._rows], dtype=float)
        arrays = [np.array([r[k] for r in self._rows], dtype=float) for k in range(2, 7)]
        return RecordedTrial(self.trial_uid, self.task, self.device_id, self.session_id, seq, t, *arrays,
                             source="stream", metrics=dict(metrics or {}), meta=self.meta)

    def repaired(self, device_record: dict, metrics: dict | None = None) -> RecordedTrial:
        """Replace the streamed samples by the device's own complete record of the trial.

        ``device_record`` holds equal-length arrays ``seq``, ``trial_time_s``, ``position_m``,
        ``velocity_m_s``, ``acceleration_m_s2``, ``force_n``, ``assist_force_n``; it must itself
        be gap-free.
        """
        try:
            seq = np.asarray(device_record["seq"], dtype=np.int64)
            arrays = [np.asarray(device_record[k], dtype=float) for k in _FIELDS]
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingRefused(f"trial {self.trial_uid}: device record unusable ({exc})") from None
        n = seq.size
        if n < 2 or any(a.shape[0] != n for a in arrays) or any(a.shape[1:] != (3,) for a in arrays[1:]):
            raise RecordingRefused(f"trial {self.trial_uid}: device record has inconsistent shapes")
        if not all(np.all(np.isfinite(a)) for a in arrays):
            raise RecordingRefused(f"trial {self.trial_uid}: device record contains NaN/inf")
        steps = np.diff(seq)
        if np.any(steps <= 0):
            raise RecordingRefused(f"trial {self.trial_uid}: device record is out of order")
        return RecordedTrial(self.trial_uid, self.task, self.device_id, self.session_id, seq, *arrays,
                             source="device", metrics=dict(metrics or {}), meta=self.meta)


class RecordingStore:
    """Finished trials on disk, one file each, written atomically (a crash loses none)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, trial_uid: str) -> Path:
        if not trial_uid or any(c in trial_uid for c in "/\\.") or len(trial_uid) > 128:
            raise ValueError(f"invalid trial id {trial_uid!r}")
        return self.root / f"{trial_uid}.npz"

    def save(self, trial: RecordedTrial) -> Path:
        header = {
            "trial_uid": trial.trial_uid, "task": trial.task, "device_id": trial.device_id,
            "session_id": trial.session_id, "source": trial.source, "metrics": trial.metrics,
            "meta": trial.meta, "n_samples": trial.n_samples,
        }
        buffer = BytesIO()
        np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), dtype=np.uint8), seq=trial.seq,
                 **{k: getattr(trial, k) for k in _FIELDS})
        path = self._path(trial.trial_uid)
        atomic_write(path, buffer.getvalue())
        return path

    def load(self, trial_uid: str) -> RecordedTrial:
        path = self._path(trial_uid)
        if not path.exists():
            raise KeyError(f"no recorded trial {trial_uid!r}")
        with np.load(path) as data:
            header = json.loads(bytes(data["header"]).decode())
            arrays = {k: data[k] for k in _FIELDS if k in data}
            arrays.setdefault("assist_force_n", np.zeros_like(arrays["force_n"]))
            seq = data["seq"]
        return RecordedTrial(header["trial_uid"], header["task"], header["device_id"], header["session_id"],
                             seq, source=header["source"], metrics=header["metrics"], meta=header["meta"], **arrays)

    def header(self, trial_uid: str) -> dict:
        """A stored trial's header (ids, source, metrics, meta, n_samples) without its arrays.

        An .npz member is read only when asked for, so listing trials stays cheap however many
        there are."""
        path = self._path(trial_uid)
        if not path.exists():
            raise KeyError(f"no recorded trial {trial_uid!r}")
        with np.load(path) as data:
            header = json.loads(bytes(data["header"]).decode())
            if "n_samples" not in header:  # written before the header carried it
                header["n_samples"] = int(data["seq"].size)
        return header

    def list(self) -> list[str]:
        return sorted(p.stem for p in self.root.glob("*.npz"))
