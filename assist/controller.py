"""One assist cycle, pure: hand estimate (eq. 2) → model query (GMR) → force error → adaptive PID.

The controller never raises into the loop. Whenever it cannot assist safely — no model, no
active trial, assistance disabled for this trial, or a non-finite input — it commands zero force
and says why in ``AssistOutput.flags`` (the wire contract's ``CommandFlags``), which the service
publishes with the command.

Everything that can be done when a model arrives is done in :class:`PreparedModel` (eq. 2's Γ⁻¹
and Ψ, the axis selection, the model's own precomputed regression), so a cycle is a handful of
small array operations.

Two choices of :class:`AssistLaw` depart from the printed equations, each kept as an option:

* ``reference`` — what the patient is compared with. ``"hand_time"`` is the paper's E[r | h, t]
  at the patient's eq. 2 hand estimate. On a rendered impedance it is blind: eq. 2 computes h
  *from* the measured force with the pre-selected Γ, and the task's impedance ties force to
  position, so E[r | h_est, t] ≈ the patient's own force whatever the patient does (quasi-
  statically the error is Γ/(Γ+k)·(door force − patient force), i.e. proportional to the
  robot's own assistance). ``"time"`` (default) is E[r | t] of the same model
  (:class:`learner.time_reference.TimeReference`): the therapist's force at this moment of the
  task. The hand estimate is still computed and reported.
* ``error`` — what the PID closes. ``"patient"`` is eq. 11, e = f_therapist − f_patient. With a
  compliant hand it is a positive feedback: assistance moves the handle ahead of the hand, which
  unloads the patient's measured force, which raises e — the assist runs away to saturation.
  ``"cooperative"`` (default) integrates e − f_assist, the therapist's force against the total
  the task receives, and solves the proportional term's loop through the robot's own output
  exactly (``assist.adaptive_pid``). How the therapist's variability shapes it is the PID's
  ``coupling``: ``"band"`` (default) measures the error to the edge of the ±2σ band, lets the
  help leak away while the force is inside it and schedules the gains on the task's error;
  ``"gains"`` is eq. 12 as printed (gains scheduled on the patient's deviation, error to the
  mean), which converges to the patient's whole shortfall like the fixed-gain baseline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from assist.adaptive_pid import AdaptivePid, AdaptivePidSettings
from assist.path_channel import ChannelShape, PathChannel
from learner.interaction import HandEstimator
from learner.time_reference import ProgressClock, TimeReference, TimeTable
from wire.messages import CommandFlags as AssistFlag
from wire.state_batch import COLUMNS

__all__ = ["AssistFlag", "AssistLaw", "AssistOutput", "AssistController", "ForceModel", "PreparedModel"]

DEVICE_AXES = 3
_VERTICAL = 2  # the device's z axis: the knife's depth on the cake
# Where each quantity starts in a device row (wire.state_batch.COLUMNS; the core reads the row
# the gateway records and streams, with no other representation between them).
_ROW = len(COLUMNS)
_TIME, _POS, _VEL, _ACC, _FORCE, _ASSIST = (COLUMNS.index(c) for c in (
    "trial_time_s", "position_m_x", "velocity_m_s_x", "acceleration_m_s2_x", "force_n_x", "assist_force_n_x"))


class ForceModel(Protocol):
    """What the controller needs from a fitted impedance model."""

    p_: int
    q_: int

    def predict(self, h: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class AssistLaw:
    """Which reference the patient is compared with and which error the PID closes (see above)."""

    reference: str = "time"
    error: str = "cooperative"
    # Assistance fades in linearly over the first moments of a trial, so the contact transient
    # when the hand takes the handle is never met with a full-gain jolt.
    soft_start_s: float = 0.2

    def __post_init__(self) -> None:
        if not (self.soft_start_s >= 0.0 and math.isfinite(self.soft_start_s)):
            raise ValueError(f"soft_start_s must be finite and ≥ 0; got {self.soft_start_s!r}")
        if self.reference not in ("time", "hand_time"):
            raise ValueError(f"reference must be 'time' or 'hand_time'; got {self.reference!r}")
        if self.error not in ("cooperative", "patient"):
            raise ValueError(f"error must be 'cooperative' or 'patient'; got {self.error!r}")


@dataclass(frozen=True)
class PreparedModel:
    """A model made ready for the hot path: which device axes it covers and eq. 2 for them.

    ``axes`` are device axis indices (0=x, 1=y, 2=z) of the model's force/hand dimensions;
    ``stiffness_n_m`` / ``damping_n_s_m`` are the Γ, Ψ the demonstrations were estimated with.
    Construction does all the work a model allows ahead of time: Γ⁻¹ and Ψ as plain floats,
    the time reference tabulated (:class:`learner.time_reference.TimeTable`).
    """

    model: ForceModel
    axes: tuple[int, ...]
    stiffness_n_m: float | np.ndarray
    damping_n_s_m: float | np.ndarray
    version: int = 0
    model_id: str = ""

    def __post_init__(self) -> None:
        q = len(self.axes)
        if q == 0 or any(a not in range(DEVICE_AXES) for a in self.axes) or len(set(self.axes)) != q:
            raise ValueError(f"axes must be distinct device axes in 0..2; got {self.axes}")
        if self.model.p_ != q or self.model.q_ != q:
            raise ValueError(
                f"model has p={self.model.p_}, q={self.model.q_} but {q} task axes {self.axes}"
            )
        hand = HandEstimator(self.stiffness_n_m, self.damping_n_s_m, q)
        fast = getattr(self.model, "predict_one", None)
        has_mixture = hasattr(self.model, "weights_") and hasattr(self.model, "covariances_")
        table = TimeTable(TimeReference.from_model(self.model)) if has_mixture else None
        # the therapist's mean hand path E[h | t], for the band law's tolerance in time
        path = TimeTable(TimeReference.from_model(self.model, "hand"), step_s=0.01) if has_mixture else None
        for name, value in (("_ix", tuple(self.axes)), ("_compliance", hand.compliance.tolist()),
                            ("_damping", hand.damping.tolist()), ("_table", table), ("_path", path),
                            ("_predict", fast if callable(fast) else self.model.predict)):
            object.__setattr__(self, name, value)

    def progress_clock(self, lag_s: float) -> ProgressClock | None:
        """A clock that follows a patient's progress along this model's mean hand path (None for
        models without mixture arrays, or ``lag_s`` = 0: the clock alone)."""
        path = self._path  # type: ignore[attr-defined]
        return ProgressClock(path, lag_s) if path is not None and lag_s > 0 else None

    def path_channel(self, shape: ChannelShape) -> PathChannel | None:
        """The band law's path channel on this model's mean device path (None for models without
        mixture arrays). Built when asked (0.3–0.6 s in Python on the quick models), not with every
        model; its per-sample search makes it an offline study option so far (docs/METHOD.md)."""
        if self._path is None:  # type: ignore[attr-defined]
            return None
        return PathChannel.from_model(self.model, self.stiffness_n_m, self.damping_n_s_m, shape)

    @property
    def index(self) -> tuple[int, ...]:
        return self._ix  # type: ignore[attr-defined]

    def hand_position(self, position_m, velocity_m_s, acceleration_m_s2, force_n) -> list[float]:
        """Eq. 2 on the task axes of (3,) device vectors; returns q floats."""
        row = [0.0, 0.0, 0.0, *map(float, position_m[:3]), *map(float, velocity_m_s[:3]),
               *map(float, acceleration_m_s2[:3]), *map(float, force_n[:3])]  # fmt: skip
        return self.hand_position_row(row, 0)

    def hand_position_row(self, v, b: int) -> list[float]:
        """Eq. 2 on the task axes of the device row at ``v[b:b + 22]`` (wire.state_batch.COLUMNS)."""
        ix, c, d = self._ix, self._compliance, self._damping  # type: ignore[attr-defined]
        if len(ix) == 1:  # the door: one axis, the same sums without the generators
            a = ix[0]
            return [v[b + _POS + a] + c[0][0] * (v[b + _ACC + a] + d[0][0] * v[b + _VEL + a] + v[b + _FORCE + a])]
        vel = [v[b + _VEL + a] for a in ix]
        drive = [v[b + _ACC + a] + sum(dr * vj for dr, vj in zip(d[i], vel)) + v[b + _FORCE + a]
                 for i, a in enumerate(ix)]  # fmt: skip
        return [v[b + _POS + a] + sum(cr * dj for cr, dj in zip(c[i], drive)) for i, a in enumerate(ix)]

    def predict(self, h, t: float) -> tuple[np.ndarray, np.ndarray]:
        """E[r | h, t]: mean (p,) and covariance (p, p) of the therapist's force (fast path)."""
        return self._predict(np.asarray(h, dtype=float), t)  # type: ignore[attr-defined]

    def reference(self, h: list[float], t: float, by_time: bool) -> tuple[list[float], list[float]]:
        """The therapist's expected force and σ per axis (p floats each) for this sample:
        E[r | t] from the table when ``by_time`` (models without mixture arrays use (h, t))."""
        table = self._table  # type: ignore[attr-defined]
        if by_time and table is not None:
            return table.lookup(t)
        mean, cov = self.predict(h, t)
        diag = np.diagonal(cov) if np.ndim(cov) == 2 else np.atleast_1d(cov)
        return np.asarray(mean, dtype=float).tolist(), np.sqrt(np.maximum(diag, 0.0)).tolist()


@dataclass(frozen=True)
class AssistOutput:
    """One cycle's command: device-frame assist force (3 floats, N), flags, and the terms
    behind it on the task axes (p floats each) when a comparison was made."""

    force_n: tuple[float, float, float]
    flags: AssistFlag
    expected_force_n: list[float] | None = None
    sigma_n: list[float] | None = None
    error_n: list[float] | None = None
    hand_position_m: list[float] | None = None


_ZERO = (0.0, 0.0, 0.0)


def _finite(*vectors) -> bool:
    """True if every component of the (3,) vectors is finite (a sum is finite only then)."""
    total = 0.0
    for v in vectors:
        total += float(v[0]) + float(v[1]) + float(v[2])
    return total - total == 0.0


class AssistController:
    """Holds the current model and PID state; ``step`` once per state sample."""

    def __init__(self, settings: AdaptivePidSettings | None = None, law: AssistLaw | None = None):
        self.settings = settings or AdaptivePidSettings()
        self.law = law or AssistLaw()
        self._prepared: PreparedModel | None = None
        self._pid: AdaptivePid | None = None
        self._progress: ProgressClock | None = None  # band law: the reference's time (see adaptive_pid)
        self._vertical: ProgressClock | None = None  # band law: the vertical axis's own, if it has one
        self._vertical_ix: int | None = None  # where the vertical axis is among the model's axes
        self._channel: PathChannel | None = None  # band law: the path channel (assist.path_channel), opt-in
        self._trial_id = 0
        self._assist_enabled = False
        self._last_trial_time_s: float | None = None

    @property
    def model(self) -> PreparedModel | None:
        return self._prepared

    def set_model(self, prepared: PreparedModel | None) -> None:
        """Swap to a new model between two cycles; PID state is kept when the axes match.

        ``None`` clears the model (:meth:`clear_model`): from the next cycle on the controller
        commands zero force flagged ``NO_MODEL``.
        """
        if prepared is None:
            self.clear_model()
            return
        if self._pid is None or self._pid.p != len(prepared.axes):
            self._pid = AdaptivePid(self.settings, len(prepared.axes))
        self._prepared = prepared
        by_progress = self.settings.uses_band and self.law.reference == "time"
        lag = self.settings.lag_tolerance_s if by_progress else 0.0
        previous, self._progress = self._progress, prepared.progress_clock(lag)
        if previous is not None and self._progress is not None and self._trial_id:
            self._progress.reset(previous.progress_s)  # a new model mid-trial: keep the patient's progress
        vertical = self.settings.vertical_lag_tolerance_s if by_progress and _VERTICAL in prepared.axes else 0.0
        previous, self._vertical = self._vertical, prepared.progress_clock(vertical)
        self._vertical_ix = prepared.axes.index(_VERTICAL) if self._vertical is not None else None
        if previous is not None and self._vertical is not None and self._trial_id:
            self._vertical.reset(previous.progress_s)
        cfg = self.settings
        self._channel = prepared.path_channel(ChannelShape(
            cfg.path_channel_sigmas, cfg.path_channel_min_m, cfg.path_stiffness_n_m, cfg.path_force_limit_n,
        )) if cfg.uses_band and cfg.path_channel_sigmas > 0 else None  # fmt: skip

    def clear_model(self) -> None:
        """Forget the model (e.g. a trial of a task that has none): zero force, ``NO_MODEL``."""
        self._prepared = None
        self._pid = None
        self._progress = None
        self._vertical = None
        self._vertical_ix = None
        self._channel = None

    def start_trial(self, trial_id: int, assist_enabled: bool) -> None:
        """Begin a trial: assistance starts from a clean integral and derivative."""
        self._trial_id = trial_id
        self._assist_enabled = assist_enabled
        self._last_trial_time_s = None
        if self._pid is not None:
            self._pid.reset()
        if self._progress is not None:
            self._progress.reset()
        if self._vertical is not None:
            self._vertical.reset()

    def end_trial(self) -> None:
        self._trial_id = 0
        self._assist_enabled = False
        self._last_trial_time_s = None

    def step(self, trial_id: int, trial_time_s: float, position_m, velocity_m_s, acceleration_m_s2,
             force_n, assist_force_n=None) -> AssistOutput:
        """Compute the assist force for one state sample (device-frame 3-vectors, any sequence).

        ``assist_force_n`` is the assistance the device actually applied in this sample (after
        its safety layer); the cooperative error needs it (taken as zero when not given).
        """
        prepared, pid = self._prepared, self._pid
        if prepared is None or pid is None:
            return AssistOutput(_ZERO, AssistFlag.NO_MODEL)
        if trial_id == 0:
            return AssistOutput(_ZERO, AssistFlag.NO_SESSION)
        if trial_id != self._trial_id:
            # A trial we were not told about (e.g. the session event was lost): follow the device.
            self.start_trial(trial_id, self._assist_enabled)
        applied = _ZERO if assist_force_n is None else assist_force_n
        if not (math.isfinite(trial_time_s)
                and _finite(position_m, velocity_m_s, acceleration_m_s2, force_n, applied)):
            pid.reset()
            return AssistOutput(_ZERO, AssistFlag.BAD_INPUT)
        row = [0.0, 0.0, float(trial_time_s)]
        for vector in (position_m, velocity_m_s, acceleration_m_s2, force_n, _ZERO, applied):
            row.extend((float(vector[0]), float(vector[1]), float(vector[2])))
        return self._compare(prepared, pid, row, 0, assist_force_n is not None)

    def step_rows(self, trial_id: int, rows, n: int, perf=None, on_output=None) -> AssistOutput:
        """Every sample of ``n`` consecutive device rows, oldest first; the last one's output.

        ``rows`` is a StateBatch's flat tuple of ``n`` × 22 floats (wire.state_batch.COLUMNS);
        ``perf`` (an :class:`assist.performance.TrialPerformance`) is given each compared sample
        and ``on_output`` each output. The outputs are :meth:`step`'s on each row
        (``tests/unit/test_controller_golden.py``), with what a batch allows done once for all
        its rows: the model and trial checks and one finiteness test of every value.
        """
        prepared, pid = self._prepared, self._pid
        total = sum(rows)
        fast = prepared is not None and pid is not None and trial_id != 0 and total - total == 0.0
        if fast and trial_id != self._trial_id:
            self.start_trial(trial_id, self._assist_enabled)
        out = None
        for b in range(0, n * _ROW, _ROW):
            if fast:
                out = self._compare(prepared, pid, rows, b, True)
            else:  # no model, no trial, or a non-finite value somewhere: row by row, as step()
                out = self.step(trial_id, rows[b + _TIME], rows[b + _POS:b + _POS + 3], rows[b + _VEL:b + _VEL + 3],
                                rows[b + _ACC:b + _ACC + 3], rows[b + _FORCE:b + _FORCE + 3],
                                rows[b + _ASSIST:b + _ASSIST + 3])  # fmt: skip
            if perf is not None and out.expected_force_n is not None:
                ix = self._prepared.index  # type: ignore[union-attr]
                perf.add([rows[b + _FORCE + a] for a in ix], [rows[b + _ASSIST + a] for a in ix],
                         out.expected_force_n, out.sigma_n)  # fmt: skip
            if on_output is not None:
                on_output(out)
        if out is None:
            raise ValueError(f"step_rows needs at least one row; got n={n}")
        return out

    def _compare(self, prepared: PreparedModel, pid: AdaptivePid, v, b: int, has_applied: bool) -> AssistOutput:
        """One finite device row at ``v[b:b + 22]`` against the model: the cycle after its checks."""
        trial_time_s = v[b + _TIME]
        last = self._last_trial_time_s
        dt = 0.0 if last is None else trial_time_s - last
        if dt < 0 or dt > 0.1:  # time went back or a long gap: restart the PID's memory
            pid.reset()
            dt = 0.0
        self._last_trial_time_s = trial_time_s

        hand = prepared.hand_position_row(v, b)
        progress = self._progress
        at = trial_time_s if progress is None else progress.time(trial_time_s, hand)
        mean, sigma = prepared.reference(hand, at, self.law.reference == "time")
        vertical = self._vertical
        if vertical is not None:  # the vertical axis read at its own progress (adaptive_pid's module doc)
            j = self._vertical_ix
            mean_z, sigma_z = prepared.reference(hand, vertical.time(trial_time_s, hand), True)
            mean, sigma = list(mean), list(sigma)  # the table's own rows are never written
            mean[j], sigma[j] = mean_z[j], sigma_z[j]
        if not _finite_list(mean) or not _finite_list(sigma):
            pid.reset()
            return AssistOutput(_ZERO, AssistFlag.BAD_INPUT)
        ix = prepared.index
        measured = [v[b + _FORCE + a] for a in ix]
        patient_error = [m - f for m, f in zip(mean, measured)]
        if not self._assist_enabled:
            # Unassisted trial: no force, but the comparison with the therapist is still made
            # (the per-trial measures of an unassisted patient need it).
            return AssistOutput(_ZERO, AssistFlag.ASSIST_DISABLED, mean, sigma, patient_error, hand)
        spread = sigma if self.settings.form == "sigma" else [s * s for s in sigma]
        own = [v[b + _ASSIST + a] for a in ix] if self.law.error == "cooperative" and has_applied else None
        terms = pid.step(mean, measured, spread, dt, own, 0.0 if progress is None else progress.lateness)
        forces, saturated = terms.force_n, terms.saturated
        if self._channel is not None:
            # the channel's push toward the therapist's path (its nearest point about the clock),
            # added through the law's own force limit (the PID sees it in the assist applied)
            push = self._channel.force(trial_time_s, [v[b + _POS + a] for a in ix])
            limit = self.settings.force_limit_n
            total = [f + c for f, c in zip(forces, push)]
            forces = [limit if f > limit else (-limit if f < -limit else f) for f in total]
            saturated = saturated or forces != total
        flags = AssistFlag.SATURATED if saturated else AssistFlag.NONE
        ramp = self.law.soft_start_s
        fade = 1.0 if trial_time_s >= ramp else trial_time_s / ramp
        out = [0.0, 0.0, 0.0]
        for a, f in zip(ix, forces):
            out[a] = f * fade
        return AssistOutput((out[0], out[1], out[2]), flags, mean, sigma, patient_error, hand)


def _finite_list(values: list[float]) -> bool:
    total = sum(values)
    return total - total == 0.0
