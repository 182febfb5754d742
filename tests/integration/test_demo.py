"""The main job end to end: `rehab demo --quick` on the real topology (separate processes, a real
router, real HTTP), and the paper's claims checked on the report it writes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(900)]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    proc = subprocess.run([sys.executable, "-m", "rehab.cli", "demo", "--quick", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    if proc.returncode != 0:
        logs = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-1500:]}"
                         for p in sorted((out / "logs").glob("*.log")))
        pytest.fail(f"rehab demo --quick failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}\n{logs}")
    return json.loads((out / "report.json").read_text()), out, proc.stdout


def test_report_shape(report):
    body, out, stdout = report
    assert set(body["tasks"]) == {"door", "cake"}
    for task in body["tasks"].values():
        assert task["model_version"] and task["n_components"] >= 1
        for trial in task["trials"]:
            for key in ("person", "assist", "completed", "force_rmse_n", "in_band_fraction",
                        "mean_assist_n", "peak_assist_n", "patient_share"):
                assert key in trial, key
        for entry in task["impairment_sweep"]:
            assert {"impairment", "completed", "mean_assist_n", "patient_share"} <= set(entry)
        for figure in task["figures"]:
            assert (out / figure).stat().st_size > 10_000
    assert (out / "summary.md").read_text().count("| patient-1 |") >= 2
    assert "=== summary ===" in stdout
    # the default path is the clinic's: mTLS on every link and the router's access control
    # (the device links are an option: --device-links)
    assert body["bus"] == {"secure": True, "transport": "tls", "access_control": True,
                           "ca": str(out / "pki"), "device_links": False}


@pytest.mark.parametrize("task", ["door", "cake"])
@pytest.mark.parametrize("claim", ["patients_fail_unassisted", "patients_complete_assisted",
                                   "assistance_larger_outside_band", "healthy_receives_little_assistance",
                                   "assistance_grows_with_impairment"])
def test_the_papers_claims_hold(report, task, claim):
    body, _, _ = report
    claims = body["tasks"][task]["claims"]
    assert claims[claim]["holds"], json.dumps(claims[claim], indent=1)


def test_assist_continuity_is_reported_for_every_assisted_trial(report):
    """Dropouts and watchdog trips depend on the host's load (measured, not asserted: see
    ``rehab bench loop``); what must hold is that every assisted trial reports them."""
    body, _, _ = report
    for task in body["tasks"].values():
        claim = task["claims"]["assistance_never_drops_out"]
        assert isinstance(claim["holds"], bool)
        for trial in task["trials"]:
            if trial["assist"]:
                assert isinstance(trial["watchdog_dropouts"], int), trial
                assert isinstance(trial["watchdog_trips"], int), trial


def test_fixed_gain_comparison_is_reported(report):
    body, _, _ = report
    for task in body["tasks"].values():
        comparison = task["claims"].get("adaptive_leaves_patient_larger_share_than_fixed")
        assert comparison is not None and comparison["by_patient"], task.get("notes")


def test_a_run_folder_holding_an_earlier_run_is_refused_before_anything_starts(tmp_path):
    """Re-running into the same --out once started every service, then failed on the existing
    admin token and wrote a report over the earlier one."""
    out = tmp_path / "earlier"
    out.mkdir()
    (out / "report.json").write_text('{"earlier": true}')
    proc = subprocess.run([sys.executable, "-m", "rehab.cli", "demo", "--quick", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "not empty" in proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]
    assert json.loads((out / "report.json").read_text()) == {"earlier": True}
