"""Issue 12: the learner's disk full while recording or training — a clear error, no corrupt
file, everything stored before intact. A real (tiny) tmpfs as the learner's data directory, the
real LearnerService, stores and registry; skipped, saying why, where tmpfs cannot be mounted."""

from __future__ import annotations

import errno
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from learner.recording import TrialRecording
from learner.registry import ModelRegistry
from learner.service import LearnerService
from tests.integration.conftest import door_package
from wire.keys import Keys
from wire.network import NetworkSettings

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "learner-data"
    mount.mkdir()
    out = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)],
                         capture_output=True, text=True, timeout=30)
    if out.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({out.stderr.strip() or out.returncode}): needs root")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True, timeout=30)


def _fill(directory: Path) -> None:
    """Fill the file system of ``directory`` to the last byte."""
    try:
        with open(directory / "filler", "wb", buffering=0) as fh:
            while True:
                fh.write(b"\0" * 4096)
    except OSError as exc:
        assert exc.errno == errno.ENOSPC, exc


def _recording(uid: str, n: int) -> TrialRecording:
    rec = TrialRecording(uid, "door", "hd2-1", "s-1", {"trial_id": 1})
    z = np.zeros(3)
    for i in range(n):
        rec.add(i, i * 0.001, z + i * 1e-4, z, z, z + 1.0, z)
    return rec


def test_a_full_disk_refuses_the_recording_and_the_version_with_a_reason_and_keeps_the_rest(small_disk):
    session = NetworkSettings(mode="peer", connect=(), insecure=True).open_session()  # no endpoints
    learner = LearnerService(session, Keys("rehab", "hd2-1"), small_disk, specs={})
    try:
        first = _recording("hd2-1-1-100", 2000)
        learner.recorder.finish(first, SimpleNamespace(metrics={"completed": True}))
        assert learner.store.list() == ["hd2-1-1-100"]
        registry = ModelRegistry(small_disk / "models")
        v1 = registry.add(door_package(0))

        _fill(small_disk)
        second = _recording("hd2-1-2-200", 4000)
        learner.recorder.finish(second, SimpleNamespace(metrics={}))
        reason = learner.recorder.refusals["hd2-1-2-200"]
        assert "could not be stored" in reason and "No space left" in reason, reason
        with pytest.raises(OSError) as caught:
            registry.add(door_package(1))
        assert caught.value.errno == errno.ENOSPC

        # nothing half-written: no temporary files, the stored trial and version read back whole
        leftovers = [p for p in small_disk.rglob("*") if p.name.endswith(".tmp")]
        assert not leftovers, leftovers
        assert learner.store.list() == ["hd2-1-1-100"]
        assert learner.store.load("hd2-1-1-100").n_samples == 2000
        assert [v.version_id for v in registry.list("door")] == [v1.version_id]
        # and once there is room again, the learner stores the next trial
        (small_disk / "filler").unlink()
        learner.recorder.finish(_recording("hd2-1-3-300", 1000), SimpleNamespace(metrics={}))
        assert "hd2-1-3-300" in learner.store.list()
    finally:
        learner.close()
        session.close()
