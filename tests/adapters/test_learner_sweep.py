"""A learner SIGKILLed inside a write leaves the writer's temporary file (SIGKILL runs no
cleanup; the trial or version it was writing is never listed). The next learner removes them at
its start, and nothing else (issue 12: no half-written model version, no litter)."""

from __future__ import annotations

from learner.service import LearnerService
from tests.integration.conftest import door_package
from learner.model_package import version_id_of
from learner.registry import ModelRegistry
from learner.storage import atomic_write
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


def test_a_restarted_learner_removes_a_package_whose_metadata_was_never_written(tmp_path, caplog):
    """A learner killed between a version's two writes (package, then its metadata file, the
    commit point) leaves a whole package that is never listed: the next learner removes it,
    says so, and leaves every listed version (and anything not named like a package) alone."""
    registry = ModelRegistry(tmp_path / "models")
    kept = [registry.add(door_package(seed)) for seed in (0, 1)]
    registry.promote("door", kept[0].version_id)
    folder = tmp_path / "models" / "versions" / "door"
    blob = door_package(2).to_bytes()
    orphan = folder / f"{version_id_of(blob)}.pkg"
    atomic_write(orphan, blob)  # what add() had written when the kill came
    stranger = folder / "notes.pkg"
    stranger.write_bytes(b"not ours")
    assert [v.version_id for v in registry.list("door")] == [v.version_id for v in kept]
    session = NetworkSettings(mode="peer", connect=(), insecure=True).open_session()
    try:
        with caplog.at_level("WARNING", logger="rehab.learner"):
            LearnerService(session, Keys("rehab"), tmp_path, specs={}).close()
    finally:
        session.close()
    assert not orphan.exists() and stranger.exists()
    assert any(orphan.name in r.getMessage() and "metadata was never written" in r.getMessage()
               for r in caplog.records)
    assert [v.version_id for v in registry.list("door")] == [v.version_id for v in kept]
    assert registry.current("door").version_id == kept[0].version_id
    for v in kept:
        registry.package_bytes("door", v.version_id)  # still whole
    again = registry.add(door_package(2))  # the same fit added again is a new, whole version
    assert again.version_id == orphan.stem and again.version == 3
    registry.package_bytes("door", again.version_id)
