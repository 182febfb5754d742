"""Golden values of the assist cycle: the controller's outputs on fixed models and inputs,
recorded from the per-sample driver before it was made cheaper (issue 10). The per-row
``step`` and the batch driver ``step_rows`` must both reproduce them to 1e-9 N: an optimisation
of the driver may never change what the patient feels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from assist.adaptive_pid import CLOCK_BAND, PROGRESS_BAND, TIME_BAND, AdaptivePidSettings
from assist.controller import AssistController, AssistLaw, PreparedModel
from assist.performance import TrialPerformance
from learner.impedance_model import ImpedanceModel

ROW = 22


def _model(axes: tuple[int, ...]) -> PreparedModel:
    """A fixed 3-component mixture of force (p) over [hand (q), t], p = q = len(axes)."""
    p = len(axes)
    d = 2 * p + 1
    rng = np.random.default_rng(7)
    means = np.zeros((3, d))
    means[:, :p] = [[-2.0], [-4.0], [-3.0]] if p == 1 else [[-2.0, 0.5], [-4.0, 1.0], [-3.0, -0.5]]
    means[:, p:2 * p] = 0.02 * rng.standard_normal((3, p))
    means[:, -1] = [0.5, 2.0, 3.5]
    covs = []
    for _ in range(3):
        a = 0.3 * rng.standard_normal((d, d))
        covs.append(a @ a.T + np.diag([0.4] * p + [1e-4] * p + [0.8]))
    model = ImpedanceModel.from_mixture([0.3, 0.4, 0.3], means, np.array(covs), p, time_range_s=(0.0, 4.0))
    return PreparedModel(model, axes, 300.0, 10.0, version=1, model_id="golden")


def _rows(p_axes: tuple[int, ...], n: int = 800) -> list[list[float]]:
    """n state rows: a reach with a force short of the therapist's, a NaN sample, a 0.2 s gap."""
    rows, t = [], 0.0
    for k in range(n):
        t += 0.2 if k == 500 else 1e-3
        row = [0.0] * ROW
        row[0], row[1], row[2] = float(k), t, t
        for a in range(3):
            row[3 + a] = 0.01 * math.sin(2.0 * t + a)
            row[6 + a] = 0.02 * math.cos(2.0 * t + a)
            row[9 + a] = -0.04 * math.sin(2.0 * t + a)
            row[12 + a] = (0.5 + 0.8 * math.sin(3.0 * t)) if a in p_axes else 0.1
            row[18 + a] = 0.3 * math.sin(t + a) if a in p_axes else 0.0
        if k == 300:
            row[12] = math.nan
        rows.append(row)
    return rows


# The band law as the values were recorded (the default until issue 14's session 6): the clock
# reference alone, recentring at 3/s, forgetting at 5/s (assist.adaptive_pid.CLOCK_BAND; the
# band with a width in time, PROGRESS_BAND and the default, is the last test).

SCENARIOS = {
    "door_time": ((0,), CLOCK_BAND, AssistLaw(), True),
    "cake_time": ((0, 1), CLOCK_BAND, AssistLaw(), True),
    "door_hand": ((0,), CLOCK_BAND, AssistLaw(reference="hand_time"), True),
    "fixed": ((0,), AdaptivePidSettings(adaptive=False), AssistLaw(), True),
}


def scenario_outputs(name: str, batch: bool, batch_size: int = 4) -> list[tuple[float, ...]]:
    """Per sample: the force (3), and the expected force and σ on the first task axis (0 when
    not compared), then the performance summary's values of the whole run."""
    axes, pid, law, assist = SCENARIOS[name]
    ctl = AssistController(pid, law)
    ctl.set_model(_model(axes))
    ctl.start_trial(5, assist)
    perf = TrialPerformance()
    rows = _rows(axes)
    outs = []

    def record(out):
        mean = out.expected_force_n[0] if out.expected_force_n is not None else 0.0
        sigma = out.sigma_n[0] if out.sigma_n is not None else 0.0
        outs.append((*out.force_n, mean, sigma))

    if batch:
        for i in range(0, len(rows), batch_size):
            chunk = rows[i:i + batch_size]
            flat = tuple(v for row in chunk for v in row)
            ctl.step_rows(5, flat, len(chunk), perf, on_output=record)
    else:
        for r in rows:
            out = ctl.step(5, r[2], r[3:6], r[6:9], r[9:12], r[12:15], r[18:21])
            if out.expected_force_n is not None:
                ix = ctl.model.index
                perf.add([r[12 + a] for a in ix], [r[18 + a] for a in ix], out.expected_force_n, out.sigma_n)
            record(out)
    summary = perf.summary()
    outs.append(tuple(float(summary[k]) for k in sorted(summary) if isinstance(summary[k], (int, float))))
    return outs


# Recorded with the per-sample driver as it was before step_rows (commit bd00889).
GOLDEN = {
    'door_time': {
        'every_50th': [(-0.0019011086496271527, 0.0, 0.0, -2.5158263372954313, 1.175448147210961), (-0.14426073866473246, 0.0, 0.0, -2.5290794409473802, 1.1803894860488535), (-0.4055945782802744, 0.0, 0.0, -2.543067862996976, 1.1854241445199594), (-0.946103039372198, 0.0, 0.0, -2.557814139702865, 1.1905297600775469), (-1.8380062783153785, 0.0, 0.0, -2.5733404967496143, 1.1956813450762125), (-2.510219825369817, 0.0, 0.0, -2.589668562621968, 1.200851094379993), (0.0, 0.0, 0.0, 0.0, 0.0), (-1.1814285113273644, 0.0, 0.0, -2.6248113147934573, 1.2111186768986357), (-1.7682343939413006, 0.0, 0.0, -2.6436630474946776, 1.2161452101530892), (-2.729941584391929, 0.0, 0.0, -2.6633896620234196, 1.2210470250501135), (-0.9710259712084259, 0.0, 0.0, -2.7749628400862014, 1.2419420249126045), (-1.2928067936520036, 0.0, 0.0, -2.8000436780818228, 1.2450502432813657), (-1.9407384073559928, 0.0, 0.0, -2.8259917674341524, 1.2476524363007184), (-2.8391564059755523, 0.0, 0.0, -2.8527801298357645, 1.2496824214170028), (-3.678772821346908, 0.0, 0.0, -2.8803726168303876, 1.2510725423558489), (-4.455401699966737, 0.0, 0.0, -2.908722973724602, 1.2517545168119555)],
        'column_sums': (-1618.820616838552, 0.0, 0.0, -2149.9663323218947, 973.7721539663438),
        'summary': (3.8065202308700186, 0.0, 0.1302134798516213, 3.6721608658524363, 0.0, 0.8818762098784301, 0.2522790785569865, 799.0),
        'nonzero_forces': 799,
    },
    'cake_time': {
        'every_50th': [(-0.001763208277826802, 0.0, 0.0, -2.337030957333601, 1.1096764305777704), (-0.13346780182577664, 0.0, 0.0, -2.3676105057081953, 1.1228946064317487), (-0.3790173440262713, 0.0, 0.0, -2.3991002646920707, 1.1357545398975692), (-0.8897506852688649, 0.0, 0.0, -2.4314450208557115, 1.1481759236287246), (-1.7391903074578712, 0.0, 0.0, -2.4645809643070624, 1.1600811104708009), (-2.3892377705691383, 0.0, 0.0, -2.4984360704994635, 1.1713962899723644), (0.0, 0.0, 0.0, 0.0, 0.0), (-1.1596160486645464, 0.0, 0.0, -2.567977968803983, 1.1919872380827603), (-1.746004439249152, 0.0, 0.0, -2.603485193619848, 1.2011442641130117), (-2.705679072522115, 0.0, 0.0, -2.639354197581665, 1.2094755391499779), (-1.0133220321115102, 0.0, 0.0, -2.819739315732675, 1.2376040506110497), (-1.3544162320054487, 0.0, 0.0, -2.8555670367073165, 1.2404826548581993), (-2.064918345867982, 0.0, 0.0, -2.8910161796906286, 1.2424481773250442), (-3.0375473864271427, 0.0, 0.0, -2.9259857132632283, 1.243523342750262), (-3.9579997664656554, 0.0, 0.0, -2.9603787113313382, 1.2437384315836635), (-4.820425156643252, 0.0, 0.0, -2.994103054823106, 1.243130546869172)],
        'column_sums': (-1658.767426072439, 0.0, 0.0, -2125.26464370401, 955.773323680154),
        'summary': (3.834669660425137, 0.0, 0.3204201397650326, 3.66575692751514, 0.0, 0.8109867083987031, 0.3716540727177464, 799.0),
        'nonzero_forces': 799,
    },
    'door_hand': {
        'every_50th': [(-0.0020469455500719855, 0.0, 0.0, -2.451980253624435, 1.1226323971854277), (-0.15422700967182754, 0.0, 0.0, -2.464558198491422, 1.128056409760528), (-0.4301890465746959, 0.0, 0.0, -2.4778505293136366, 1.133611865201048), (-1.0196633440249758, 0.0, 0.0, -2.491887694995502, 1.1392857124988192), (-1.9733581114538783, 0.0, 0.0, -2.5067005518190477, 1.1450622636213055), (-2.6858531619189474, 0.0, 0.0, -2.5223200792237055, 1.1509228805890839), (0.0, 0.0, 0.0, 0.0, 0.0), (-1.2190671866739038, 0.0, 0.0, -2.5561016101780445, 1.1628051378006525), (-1.8562970948325395, 0.0, 0.0, -2.5743228849305724, 1.1687719735007709), (-2.8611446777322036, 0.0, 0.0, -2.5934684058571458, 1.1747127042410137), (-0.9832829944019064, 0.0, 0.0, -2.703342900986627, 1.2024390661138298), (-1.3049237901857516, 0.0, 0.0, -2.7284219500776965, 1.2072735928713507), (-1.97920677699571, 0.0, 0.0, -2.754516808151286, 1.2117214083833678), (-2.889062589773214, 0.0, 0.0, -2.7816161653250084, 1.215713420073437), (-3.735024151583224, 0.0, 0.0, -2.8096997381975233, 1.2191772559458336), (-4.5132120870903645, 0.0, 0.0, -2.838737281156778, 1.2220380202591303)],
        'column_sums': (-1674.935013466259, 0.0, 0.0, -2095.127051392396, 938.8615042468816),
        'summary': (3.737936264505707, 0.0, 0.1302134798516213, 3.603548310418762, 0.0, 0.8818762098784301, 0.2522790785569865, 799.0),
        'nonzero_forces': 799,
    },
    'fixed': {
        'every_50th': [(-0.0075455658342385825, 0.0, 0.0, -2.5158263372954313, 1.175448147210961), (-0.48107384538143727, 0.0, 0.0, -2.5290794409473802, 1.1803894860488535), (-1.149699425457814, 0.0, 0.0, -2.543067862996976, 1.1854241445199594), (-2.022133702740481, 0.0, 0.0, -2.557814139702865, 1.1905297600775469), (-3.0900380996685675, 0.0, 0.0, -2.5733404967496143, 1.1956813450762125), (-3.5098774484868813, 0.0, 0.0, -2.589668562621968, 1.200851094379993), (0.0, 0.0, 0.0, 0.0, 0.0), (-2.3062311607401336, 0.0, 0.0, -2.6248113147934573, 1.2111186768986357), (-2.738286636688324, 0.0, 0.0, -2.6436630474946776, 1.2161452101530892), (-3.16966242649176, 0.0, 0.0, -2.6633896620234196, 1.2210470250501135), (-1.98276516670265, 0.0, 0.0, -2.7749628400862014, 1.2419420249126045), (-2.3750739229705875, 0.0, 0.0, -2.8000436780818228, 1.2450502432813657), (-2.7571238453979454, 0.0, 0.0, -2.8259917674341524, 1.2476524363007184), (-3.1284562023441134, 0.0, 0.0, -2.8527801298357645, 1.2496824214170028), (-3.488998886797059, 0.0, 0.0, -2.8803726168303876, 1.2510725423558489), (-3.839026603566391, 0.0, 0.0, -2.908722973724602, 1.2517545168119555)],
        'column_sums': (-2083.6745899471985, 0.0, 0.0, -2149.9663323218947, 973.7721539663438),
        'summary': (3.8065202308700186, 0.0, 0.1302134798516213, 3.6721608658524363, 0.0, 0.8818762098784301, 0.2522790785569865, 799.0),
        'nonzero_forces': 799,
    },
}


def _check(name: str, outs: list[tuple[float, ...]]) -> None:
    golden = GOLDEN[name]
    samples, summary = outs[:-1], outs[-1]
    np.testing.assert_allclose(samples[::50], golden["every_50th"], rtol=0, atol=1e-9)
    sums = [sum(o[j] for o in samples) for j in range(5)]
    np.testing.assert_allclose(sums, golden["column_sums"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(summary, golden["summary"], rtol=0, atol=1e-9)
    assert sum(1 for o in samples if any(o[:3])) == golden["nonzero_forces"]


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_the_per_sample_step_reproduces_the_golden_values(name):
    _check(name, scenario_outputs(name, batch=False))


@pytest.mark.parametrize("batch_size", [1, 4, 5, 64])
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_the_batch_driver_reproduces_the_golden_values(name, batch_size):
    _check(name, scenario_outputs(name, batch=True, batch_size=batch_size))


@pytest.mark.parametrize("settings", [PROGRESS_BAND, TIME_BAND], ids=["progress_band", "time_band"])
@pytest.mark.parametrize("axes", [(0,), (0, 1)])
def test_the_batch_driver_is_the_per_sample_step_under_the_band_law_with_a_width_in_time(axes, settings):
    """The band law with a width in time (PROGRESS_BAND, and TIME_BAND: its recentring of a
    patient held up too) reads the reference at the patient's progress (a stateful clock): both
    drivers give the same outputs, sample for sample."""
    SCENARIOS["default"] = (axes, settings, AssistLaw(), True)
    try:
        single = scenario_outputs("default", batch=False)
        for batch_size in (4, 64):
            batched = scenario_outputs("default", batch=True, batch_size=batch_size)
            assert batched[-1] == single[-1]  # the performance summary
            np.testing.assert_allclose(batched[:-1], single[:-1], rtol=0, atol=1e-12)
    finally:
        del SCENARIOS["default"]
