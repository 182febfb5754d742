"""The offline law study's command line (rehab.law_study): what it passes on, without physics."""

import pytest

from rehab import law_study


def test_overrides_keep_each_setting_s_type():
    out = law_study._overrides(["lag_tolerance_s=0.5", "adaptive=false", "coupling=gains"])
    assert out == {"lag_tolerance_s": 0.5, "adaptive": False, "coupling": "gains"}
    with pytest.raises(SystemExit, match="not an AdaptivePidSettings override"):
        law_study._overrides(["no_such_setting=1"])


def test_options_and_overrides_may_come_in_any_order(monkeypatch):
    seen = {}
    monkeypatch.setattr(law_study, "seed_sweep", lambda *a, **kw: seen.setdefault("sweep", a) and {})
    monkeypatch.setattr(law_study, "_print_sweep", lambda result: None)
    monkeypatch.setattr(law_study, "experiment", lambda *a, **kw: seen.setdefault("experiment", a) and {})
    monkeypatch.setattr(law_study, "_print", lambda result: None)
    law_study.main(["cake", "--full", "recentre_per_s=1.5", "--seeds", "4", "--components", "2"])
    task, settings, n_seeds, full, components = seen["sweep"]
    assert (task, settings.recentre_per_s, n_seeds, full, components) == ("cake", 1.5, 4, True, 2)
    law_study.main(["door", "lag_tolerance_s=0.5"])
    task, settings, full, components = seen["experiment"]
    assert (task, settings.lag_tolerance_s, full, components) == ("door", 0.5, False, None)


def test_law_names_the_settings_the_overrides_apply_to(monkeypatch):
    from assist.adaptive_pid import CLOCK_BAND, AdaptivePidSettings

    seen = {}
    monkeypatch.setattr(law_study, "experiment", lambda *a, **kw: seen.setdefault("experiment", a) and {})
    monkeypatch.setattr(law_study, "_print", lambda result: None)
    law_study.main(["cake", "--law", "clock_band", "recentre_per_s=1.0"])
    assert seen.pop("experiment")[1] == AdaptivePidSettings(**{**CLOCK_BAND.__dict__, "recentre_per_s": 1.0})
    law_study.main(["cake"])
    assert seen.pop("experiment")[1] == AdaptivePidSettings()


def test_outages_imply_the_gateway_path_and_reach_the_study(monkeypatch):
    from rehab.hand_path import NO_LOSS, LinkLoss

    seen = {}
    monkeypatch.setattr(law_study, "seed_sweep", lambda *a, **kw: seen.setdefault("sweep", kw) and {})
    monkeypatch.setattr(law_study, "_print_sweep", lambda result: None)
    law_study.main(["cake", "--seeds", "5", "--outages-per-s", "10", "--outage-ms", "15", "30", "--loss-seed", "2"])
    assert seen.pop("sweep")["loss"] == LinkLoss(10.0, (15.0, 30.0), 2)
    law_study.main(["cake", "--seeds", "5", "--gateway"])
    assert seen.pop("sweep")["loss"] == NO_LOSS
    law_study.main(["cake", "--seeds", "5"])
    assert seen.pop("sweep")["loss"] is None  # the direct path, as before
