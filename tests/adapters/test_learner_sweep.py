"""A learner SIGKILLed inside a write leaves the writer's temporary file (SIGKILL runs no
cleanup; the trial or version it was writing is never listed). The next learner removes them at
its start, and nothing else (issue 12: no half-written model version, no litter)."""

from __future__ import annotations

from learner.service import LearnerService
from tests.integration.conftest import door_package
from learner.registry import ModelRegistry
from wire.keys import Keys
from wire.network import NetworkSettings


def test_a_restarted_learner_removes_what_a_killed_write_left_and_keeps_the_rest(tmp_path):
    registry = ModelRegistry(tmp_path / "models")
    version = registry.add(door_package(0))
    registry.promote("door", version.version_id)
    folder = tmp_path / "models" / "versions" / "door"
    litter = [folder / f".{version.version_id}.pkg.k1ll3d.tmp", tmp_path / "trials" / ".hd2-1-3-5.npz.x.tmp",
              tmp_path / "models" / "current" / ".door.json.y.tmp"]  # fmt: skip
    for path in litter:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"half")
    session = NetworkSettings(mode="peer", connect=(), insecure=True).open_session()
    try:
        service = LearnerService(session, Keys("rehab"), tmp_path, specs={})
        service.close()
    finally:
        session.close()
    assert not [p for p in litter if p.exists()]
    assert [v.version_id for v in registry.list("door")] == [version.version_id]
    assert registry.current("door").version_id == version.version_id
    registry.package_bytes("door", version.version_id)  # still whole
