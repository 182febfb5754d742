"""The assistance law (paper eq. 10–12): a PID on the force error, coupled to the therapist's variability.

Per axis j, with the therapist's expected force μ_j and spread σ_j from the model, the live
force f_j the patient applies and the band half-width w_j = b·σ_j (b = ``band_sigmas``, 2 by
default: the ±2σ band the reports use)::

    e_j      = μ_j − f_j                                   (eq. 11)
    f_assist = K e + I ∫e dt + D de/dt                      (eq. 10), saturated per axis

How the variability enters is ``coupling``:

* ``"band"`` (default) — assist as needed (issue 14). With y_j = e_j − f_assist,j the error of
  the force the task receives (patient plus robot) and dz(v) = sign(v)·max(|v| − w, 0) the dead
  zone of the band:

  - the error the law closes is measured to the band's edge, not its mean: the proportional term
    acts on dz(ē − c) (ē the patient's error low-passed over ``error_filter_s``, c the integral
    and derivative terms), the fast integral on I·dz(y): nothing is added while the task
    receives a force inside the range the therapist showed;
  - the fast integral *leaks* toward zero while y is inside the band, at
    ``leak_per_s``·(1 − y²/w²) (the forgetting term of Wolbrecht et al. 2008, full at the centre
    and zero at the edge, so it is continuous), handing back help no longer needed;
  - a slow integral of the error to the *mean*, ``recentre_per_s``·y, removes a deficit that
    persists (the therapist's band is the spread of their force at each moment, not a licence to
    stay 2σ short for the whole trial: a task held at the band's edge, e.g. a door 0.3 N short
    of the therapist's hold force, is never done). It is driven only as the patient's own error
    leaves the band and forgets, at the leak rate, while the patient alone is inside it;
  - optionally the band has a width in time (``lag_tolerance_s`` > 0; 0.3 s in ``TIME_BAND``,
    0.5 s in ``PROGRESS_BAND``, 0 by default): the therapist's force is looked up at the patient's progress along the
    therapist's mean hand path, up to ``lag_tolerance_s`` behind the clock
    (:class:`learner.time_reference.ProgressClock`, applied by ``assist.controller``): a
    patient a little behind the therapist's schedule is compared with where they are, not
    pushed toward where the therapist already was (on the cake that push pointed the knife
    along the therapist's later tangent, off the arc);
  - the vertical axis has a width in time of its own (``vertical_lag_tolerance_s``, 0.7 s in the
    default law since session 7; off in ``TIME_BAND`` and ``PROGRESS_BAND`` as they were measured): z's reference is read at the patient's progress up to that long
    behind the clock, by a second progress clock, the other axes' at ``lag_tolerance_s``. Lag on
    a straight, one-axis motion (the knife's lowering, before the arc) only delays it, while lag
    around the arc cuts its corner: the patient's hand leads along the chord and the stiff
    springs of an uneven arm pull the knife off the arc. On the cake models the z band in the
    cut is ±0.003 N (2σ), so the law and the fixed gains give the same z help there and patient-1's
    gain over them is made in the lowering (docs/METHOD.md, issue 14, session 7, the full cake).
    Whether a patient is held up (below) stays the main clock's;
  - a patient *held up* — further behind than the tolerance, so that the reference runs pinned
    at ``lag_tolerance_s`` behind the clock — is recentred at ``late_recentre_per_s`` even while
    their own force is inside the band, and that help is not forgotten while it lasts: on a wide
    band (a K = 2 door model) a patient can stall inside it, short of the door's target, where
    neither integral is otherwise driven. Slowly (0.5/s against the 2/s of the recentring
    outside the band): the help is what gets the patient going again, not the therapist's whole
    force, so little of it is given inside the band (docs/METHOD.md, issue 14);
  - optionally (``held_up_closing_s`` > 0, off by default) a *completion safeguard*: the longer a
    patient is held up (net time at lateness 1, counted down as fast while they keep within the
    tolerance), the narrower the dead zone, closing linearly to nothing over ``held_up_closing_s``:
    a patient persistently behind the therapist's schedule gets the error to the mean closed, the
    help the band withholds. Under the live loop's watchdog trips the cake's patient-2 drifts off
    the arc while held up (docs/METHOD.md, session 7); this gives the margin back at a price in
    the patient's share;
  - the gains are scheduled on ρ = y²/w² (eq. 12 written with e² against Σ², dimensionless):
    ``K = clamp(K0 + K'(ρ − 1), 0, K_max)`` — below K0 inside the band, K0 at its edge, above it
    outside (likewise I and D; K' here has no unit). On the task's error, not the patient's own:
    the assistance unloads the patient's hand (the handle is pushed ahead of it), so the
    patient's own error stays outside the band under any law and a schedule on it only ever
    raises the gains.
* ``"gains"`` — eq. 12 as printed, the gain schedule alone on the error to the mean:
  ``K = clamp(K0 − K'(s − |e|), 0, K_max)`` with the spread term ``s`` of ``form``:
  ``"sigma"`` — ``s = b·σ`` in newtons, unit-consistent (K' in 1/N, K = K0 at the band's edge);
  ``"variance"`` — the literal ``s = Σ̂_jj`` (N² against N), for comparison with the paper only.
  This is the law as it was before the band coupling (issue 14), unchanged.

With ``adaptive=False`` the law ignores the variability altogether: gains K0, I0, D0, error to
the mean, no leak — the fixed-gain PID baseline of the reports (whatever ``coupling`` says).

The integral accumulates the gain-weighted error ∫ I(t) e dt (in newtons) rather than I(t)·∫e,
so the force it holds does not jump when the adaptive gain changes (bumpless scheduling).
Anti-windup: it is clamped to ±``integral_limit_n`` and frozen while the output saturates in
the direction of the error (conditional integration).

Cooperative form (``own_output_n`` given): the task receives the patient's force *plus* the
assistance, so the integral closes the residual y = e − f_assist (the therapist's force against
the total the task receives) and the proportional term's algebraic loop through the robot's own
output is solved exactly. With the error to the mean, u = K(e − u) + c (c the integral and
derivative terms) gives u = (K e + c)/(1 + K); with the error to the band, u = K·dz(e − u) + c
gives u = c + K/(1 + K)·dz(e − c) (continuous in e, exact on either side of the edge). K sets
the share K/(1+K) of the shortfall given at once, I how fast the rest follows. At rest the task
receives the therapist's mean with the error to the mean; with the band coupling the task is
first brought to the band's near edge (fast) and then to the mean (``recentre_per_s``) while the
patient is short by more than the band, and nothing is added while the patient alone is inside
it. Without ``own_output_n`` the law is eq. 10 as printed.

This module is pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["CLOCK_BAND", "COUPLINGS", "PROGRESS_BAND", "TIME_BAND", "PidGains", "AdaptivePidSettings", "AdaptivePid", "PidTerms"]

#: How the therapist's variability enters the law (module doc).
COUPLINGS = ("band", "gains")


@dataclass(frozen=True)
class PidGains:
    """Base gains (K0 in N/N, I0 in 1/s, D0 in s), adaptation slopes (per N) and upper clamps."""

    k0: float = 1.0
    i0: float = 4.0
    d0: float = 0.002
    k_slope: float = 0.5
    i_slope: float = 2.0
    d_slope: float = 0.001
    k_max: float = 4.0
    i_max: float = 16.0
    d_max: float = 0.005

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"PidGains.{name} must be finite and ≥ 0; got {value!r}")
        for base, top in (("k0", "k_max"), ("i0", "i_max"), ("d0", "d_max")):
            if getattr(self, base) > getattr(self, top):
                raise ValueError(
                    f"PidGains.{base} ({getattr(self, base)}) exceeds {top} ({getattr(self, top)})"
                )


@dataclass(frozen=True)
class AdaptivePidSettings:
    """Everything that shapes the assistance law; validated at construction.

    ``coupling`` "band" (default) or "gains" (eq. 12 as printed; module doc); ``form`` is the
    spread term of the "gains" coupling. The band coupling's own: ``leak_per_s`` the forgetting
    rate (1/s) at the band's centre, ``recentre_per_s`` the slow integral gain (1/s) on the error
    to the mean, ``error_filter_s`` the time constant of the patient error its proportional term
    sees, ``lag_tolerance_s`` how far behind the clock the patient's progress may index the
    reference (0: the clock alone), ``late_recentre_per_s`` the recentring rate (1/s) for a
    patient held up — the reference pinned ``lag_tolerance_s`` behind the clock — whether or not
    their own force is inside the band (0: off), ``held_up_closing_s`` the time held up over which
    the dead zone closes (0: off; the completion safeguard of the module doc),
    ``vertical_lag_tolerance_s`` the tolerance in time of the device's vertical (z) axis alone (0:
    the same clock as the other axes; module doc; ``assist.controller`` applies it); ``path_channel_sigmas``
    the half-width, in the therapist's positional σ, of the path channel beside the force band (0:
    off; :mod:`assist.path_channel`, applied by ``assist.controller``), ``path_channel_min_m`` its
    least half-width, ``path_stiffness_n_m`` and ``path_force_limit_n`` its spring beyond the wall
    and the force it saturates at. The defaults are
    the band law on the clock (``CLOCK_BAND``: recentring 3/s, forgetting 5/s), its vertical axis
    0.7 s wide in time (issue 14, session 7: quick cake patient-1's gain over the fixed law
    +0.084 … +0.130 offline and +0.130 live, from −0.004 … +0.045; the knife at depth at 2.30 s,
    before the arc; completion unchanged, with 10 outages/s too: docs/METHOD.md). Options:
    ``TIME_BAND`` (issue 14, session 6: a 0.3 s width in time, recentring 2/s, forgetting 20/s,
    0.5/s for a patient held up; it meets the issue's share and inside-band criteria offline and
    in one live quick demo, but left the cake's patient-2 at 99 % of the cut when the 6 s ran out
    in 2 of 3 live quick demos — past the arc's 12 mm tolerance, by the offline trip model of
    session 7 — so it is not the default: docs/METHOD.md) and ``PROGRESS_BAND`` (0.5 s, 1.5/s:
    it left a door patient without help on a wide, K = 2, door band); the printed law is
    ``coupling="gains"``.
    """

    gains: PidGains = field(default_factory=PidGains)
    adaptive: bool = True
    coupling: str = "band"
    form: str = "sigma"
    band_sigmas: float = 2.0
    leak_per_s: float = 5.0
    recentre_per_s: float = 3.0
    error_filter_s: float = 0.03
    lag_tolerance_s: float = 0.0
    late_recentre_per_s: float = 0.0
    held_up_closing_s: float = 0.0
    vertical_lag_tolerance_s: float = 0.7  # the default law's (class doc); 0: z on the main clock
    path_channel_sigmas: float = 0.0
    path_channel_min_m: float = 0.0
    path_stiffness_n_m: float = 200.0
    path_force_limit_n: float = 3.0
    derivative_filter_s: float = 0.05
    integral_limit_n: float = 8.0
    force_limit_n: float = 12.0

    def __post_init__(self) -> None:
        if self.coupling not in COUPLINGS:
            raise ValueError(f"coupling must be one of {COUPLINGS}; got {self.coupling!r}")
        if self.form not in ("sigma", "variance"):
            raise ValueError(f"form must be 'sigma' or 'variance'; got {self.form!r}")
        if self.coupling == "band" and self.form != "sigma":
            raise ValueError(f"the band coupling measures the error in σ (form 'sigma'); got form {self.form!r}")
        for name in ("band_sigmas", "derivative_filter_s", "integral_limit_n", "force_limit_n"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be finite and > 0; got {value!r}")
        for name in ("leak_per_s", "recentre_per_s", "error_filter_s", "lag_tolerance_s", "late_recentre_per_s",
                     "held_up_closing_s", "vertical_lag_tolerance_s", "path_channel_sigmas", "path_channel_min_m",
                     "path_stiffness_n_m", "path_force_limit_n"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be finite and ≥ 0; got {value!r}")

    @property
    def uses_band(self) -> bool:
        """True when the law measures the error to the band (adaptive, band coupling)."""
        return self.adaptive and self.coupling == "band"


#: The band law on the clock, the vertical axis 0.7 s wide in time: the default (docs/METHOD.md,
#: issue 14).
CLOCK_BAND = AdaptivePidSettings(leak_per_s=5.0, recentre_per_s=3.0, lag_tolerance_s=0.0, late_recentre_per_s=0.0,
                               vertical_lag_tolerance_s=0.7)
#: The band law with a 0.3 s width in time and the held-up recentring (issue 14, session 6): an
#: option until its live completion margin on the cake's patient-2 holds (class doc).
TIME_BAND = AdaptivePidSettings(leak_per_s=20.0, recentre_per_s=2.0, lag_tolerance_s=0.3, late_recentre_per_s=0.5,
                              vertical_lag_tolerance_s=0.0)
#: The band law with a 0.5 s width in time (issue 14; module doc), an option, not the default.
PROGRESS_BAND = AdaptivePidSettings(leak_per_s=5.0, recentre_per_s=1.5, lag_tolerance_s=0.5, late_recentre_per_s=0.0,
                                  vertical_lag_tolerance_s=0.0)


@dataclass(frozen=True)
class PidTerms:
    """One cycle's result, per axis (p,): the saturated assistance and how it was made."""

    force_n: tuple[float, ...]
    error_n: tuple[float, ...]
    k: tuple[float, ...]
    i: tuple[float, ...]
    d: tuple[float, ...]
    saturated: bool


def _clip(value: float, lo: float, hi: float) -> float:
    return lo if value < lo else (hi if value > hi else value)


def _outside(value: float, width: float) -> float:
    """The dead zone: how far ``value`` lies beyond ±``width`` (0 inside), signed."""
    if value > width:
        return value - width
    if value < -width:
        return value + width
    return 0.0


class AdaptivePid:
    """Stateful per-axis adaptive PID. ``step`` once per sample; ``reset`` between trials.

    The per-sample path works on plain floats, axis by axis: with p ≤ 3, NumPy's per-call cost
    on arrays of one to three elements would be most of the cycle.
    """

    def __init__(self, settings: AdaptivePidSettings, p: int):
        if p < 1:
            raise ValueError(f"p must be ≥ 1; got {p}")
        self.settings = settings
        self.p = p
        g = settings.gains
        self._base = (g.k0, g.i0, g.d0)
        self._slope = (g.k_slope, g.i_slope, g.d_slope)
        self._top = (g.k_max, g.i_max, g.d_max)
        self._band = settings.band_sigmas if settings.form == "sigma" else 1.0
        self._uses_band = settings.uses_band
        self.reset()

    def reset(self) -> None:
        """Forget the integral, the derivative filter and the previous error."""
        self._integral = [0.0] * self.p  # ∫ I(t) e dt, N
        self._slow_integral = [0.0] * self.p  # band coupling: the slow integral of the error to the mean, N
        self._e_filtered: list[float] | None = None  # band coupling: low-passed patient error, N
        self._d_filtered = [0.0] * self.p  # filtered de/dt, N/s
        self._last_error: list[float] | None = None
        self._held_up_s = 0.0  # band coupling: how long the patient has been held up without a break, s

    def _axis_gains(self, error: float, spread: float) -> tuple[float, float, float]:
        settings = self.settings
        if not settings.adaptive:
            return self._base
        (k0, i0, d0), (ks, is_, ds), (kt, it, dt) = self._base, self._slope, self._top
        if settings.coupling == "band":
            width = self._band * spread
            # ρ − 1 with ρ = e²/w²: −1 at the centre, 0 at the edge; a band of zero width is
            # all edge (the gains go to their top for any error, as ρ → ∞ would).
            if width > 0.0:
                excess = error * error / (width * width) - 1.0
            else:
                excess = math.inf if error != 0.0 else 0.0
            return (_clip(k0 + ks * excess, 0.0, kt), _clip(i0 + is_ * excess, 0.0, it),
                    _clip(d0 + ds * excess, 0.0, dt))
        gap = self._band * spread - (error if error >= 0.0 else -error)
        return (_clip(k0 - ks * gap, 0.0, kt), _clip(i0 - is_ * gap, 0.0, it), _clip(d0 - ds * gap, 0.0, dt))

    def gains(self, error_n, spread) -> np.ndarray:
        """(3, p) gains [K; I; D] for this error and spread (σ in N, or variance in N²)."""
        per_axis = [self._axis_gains(float(e), float(s)) for e, s in zip(np.ravel(error_n), np.ravel(spread))]
        return np.array(per_axis, dtype=float).T

    def step(self, expected_force_n, measured_force_n, spread, dt_s: float, own_output_n=None,
             lateness: float = 0.0) -> PidTerms:  # fmt: skip
        """Advance one sample of ``dt_s`` seconds and return the saturated assistance (p,).

        Vectors are length-p sequences of floats. ``spread`` is σ per axis (N) for form
        "sigma", the variance diagonal (N²) for "variance". ``own_output_n`` is the assistance
        actually applied at this sample: given, the law is the cooperative form (module doc);
        None, eq. 10 as printed.
        """
        if self._uses_band:
            return self._step_band(expected_force_n, measured_force_n, spread, dt_s, own_output_n, lateness)
        cfg = self.settings
        limit, i_limit = cfg.force_limit_n, cfg.integral_limit_n
        alpha = dt_s / (cfg.derivative_filter_s + dt_s) if dt_s > 0 else 0.0
        last = self._last_error
        forces, errors, ks, is_, ds = [], [], [], [], []
        saturated = False
        for j in range(self.p):
            error = float(expected_force_n[j]) - float(measured_force_n[j])
            k, i, d = self._axis_gains(error, float(spread[j]))
            if own_output_n is None:
                residual, scale = error, 1.0
            else:
                residual, scale = error - float(own_output_n[j]), 1.0 / (1.0 + k)
            if last is not None and dt_s > 0:
                self._d_filtered[j] += alpha * ((error - last[j]) / dt_s - self._d_filtered[j])
            derivative = d * self._d_filtered[j]
            held = self._integral[j]
            proposed = held + i * residual * dt_s
            unsaturated = (k * error + proposed + derivative) * scale
            # Conditional integration: hold the integral while the output is already saturated
            # in the direction it would grow, and clamp the force it holds so it cannot wind up.
            pushing_out = (unsaturated > limit and residual > 0) or (unsaturated < -limit and residual < 0)
            integral = _clip(held if pushing_out else proposed, -i_limit, i_limit)
            self._integral[j] = integral
            output = (k * error + integral + derivative) * scale
            if output > limit or output < -limit:
                saturated = True
                output = limit if output > 0 else -limit
            forces.append(output)
            errors.append(error)
            ks.append(k), is_.append(i), ds.append(d)
        self._last_error = errors
        return PidTerms(tuple(forces), tuple(errors), tuple(ks), tuple(is_), tuple(ds), saturated)

    def _step_band(self, expected_force_n, measured_force_n, spread, dt_s: float, own_output_n,
                   lateness: float = 0.0) -> PidTerms:  # fmt: skip
        """``step`` for the band coupling (module doc), axis by axis."""
        cfg = self.settings
        limit, i_limit, band, leak, slow = (cfg.force_limit_n, cfg.integral_limit_n, self._band, cfg.leak_per_s,
                                            cfg.recentre_per_s)
        alpha = dt_s / (cfg.derivative_filter_s + dt_s) if dt_s > 0 else 0.0
        beta = dt_s / (cfg.error_filter_s + dt_s) if dt_s > 0 and cfg.error_filter_s > 0 else 1.0
        cooperative = own_output_n is not None
        last, smooth = self._last_error, self._e_filtered
        # a patient held up, the reference pinned at the tolerance behind the clock (module doc)
        late = lateness >= 1.0 and cfg.late_recentre_per_s > 0.0 and cfg.lag_tolerance_s > 0.0
        # completion safeguard: a patient held up for long has the dead zone close (module doc)
        # (net time held up: it counts down as fast while the patient keeps within the tolerance,
        # so the search's 10 ms flicker of the lateness does not restart it)
        held = self._held_up_s + (dt_s if lateness >= 1.0 and cfg.lag_tolerance_s > 0.0 else -dt_s)
        self._held_up_s = held if held > 0.0 else 0.0
        closing = cfg.held_up_closing_s
        zone_scale = max(0.0, 1.0 - self._held_up_s / closing) if closing > 0.0 else 1.0
        if smooth is None:
            smooth = self._e_filtered = [float(expected_force_n[j]) - float(measured_force_n[j]) for j in range(self.p)]
        forces, errors, beyonds, ks, is_, ds = [], [], [], [], [], []
        saturated = False
        for j in range(self.p):
            error = float(expected_force_n[j]) - float(measured_force_n[j])
            sigma = float(spread[j])
            width = band * sigma if sigma > 0.0 else 0.0
            # What the task receives against the therapist: the schedule, the integrals and the
            # forgetting all act on it (the patient's own error is inflated by the assistance,
            # which unloads the hand).
            task = error - float(own_output_n[j]) if cooperative else error
            k, i, d = self._axis_gains(task, sigma)
            zone = width * zone_scale  # the dead zone's half-width: the band, or less once held up long
            beyond = _outside(error, zone)
            if last is not None and dt_s > 0:
                self._d_filtered[j] += alpha * ((beyond - last[j]) / dt_s - self._d_filtered[j])
            smooth[j] += beta * (error - smooth[j])
            residual = _outside(task, zone)
            weight = 1.0 - (task / zone) ** 2 if residual == 0.0 and zone > 0.0 else 0.0
            # The patient alone inside the band needs nothing: the slow integral is driven only
            # once the patient's own (smoothed) error is outside the band (fully from one band
            # width beyond its edge), and forgets while it is inside.
            outside = _clip(abs(_outside(smooth[j], width)) / width, 0.0, 1.0) if width > 0.0 else 1.0
            alone = 1.0 - (smooth[j] / width) ** 2 if width > 0.0 and abs(smooth[j]) < width else 0.0
            held, held_slow = self._integral[j], self._slow_integral[j]
            proposed = held + (i * residual - leak * weight * held) * dt_s
            if late:
                # held up: recentred whether or not the patient's own force is inside the band,
                # and that help is not forgotten while it lasts
                drive = max(slow * outside, cfg.late_recentre_per_s)
                proposed_slow = held_slow + drive * task * dt_s
            else:
                proposed_slow = held_slow + (slow * task * outside - leak * alone * held_slow) * dt_s
            unsaturated = self._band_output(proposed + proposed_slow + d * self._d_filtered[j], smooth[j], k, zone,
                                            cooperative)
            # Conditional integration, each integral in the direction it would push.
            high, low = unsaturated > limit, unsaturated < -limit
            fast = held if (high and residual > 0) or (low and residual < 0) else proposed
            slow_part = held_slow if (high and task > 0) or (low and task < 0) else proposed_slow
            self._integral[j] = _clip(fast, -i_limit, i_limit)
            self._slow_integral[j] = _clip(slow_part, -i_limit, i_limit)
            output = self._band_output(self._integral[j] + self._slow_integral[j] + d * self._d_filtered[j], smooth[j], k,
                                       zone, cooperative)
            if output > limit or output < -limit:
                saturated = True
                output = limit if output > 0 else -limit
            forces.append(output)
            errors.append(error)
            beyonds.append(beyond)
            ks.append(k), is_.append(i), ds.append(d)
        self._last_error = beyonds  # the derivative acts on the error to the band
        return PidTerms(tuple(forces), tuple(errors), tuple(ks), tuple(is_), tuple(ds), saturated)

    @staticmethod
    def _band_output(held: float, error: float, k: float, width: float, cooperative: bool) -> float:
        """The assistance for the integral and derivative terms ``held`` and the patient error.

        Cooperative: u = K·dz(e − u) + held solved exactly, u = held + K/(1+K)·dz(e − held).
        """
        if cooperative:
            return held + k / (1.0 + k) * _outside(error - held, width)
        return k * _outside(error, width) + held
