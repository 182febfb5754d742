"""Model packages and the registry on a real directory."""

import json
from dataclasses import replace

import pytest

from learner.model_package import ModelPackage, PackageFormatError, PackageTampered, version_id_of
from learner.registry import ModelRegistry, RegistryError


def package(blob=b"model-bytes", task="door", **meta) -> ModelPackage:
    return ModelPackage(task=task, axes=(0,), stiffness_n_m=200.0, damping_n_s_m=5.0, model_blob=blob, metadata=meta)


def test_package_round_trip_and_content_address():
    pkg = package(trials=["a", "b"])
    blob = pkg.to_bytes()
    back = ModelPackage.from_bytes(blob)
    assert back == pkg
    assert back.version_id == pkg.version_id
    assert package(b"other").version_id != pkg.version_id


@pytest.mark.parametrize("mangle", [
    lambda b: b[:-3],
    lambda b: b[:10],
    lambda b: b"\x00garbage",
    lambda b: b[:-8] + bytes(8),
    lambda b: b"",
])
def test_package_rejects_corrupt_blobs(mangle):
    with pytest.raises(PackageFormatError):
        ModelPackage.from_bytes(mangle(package().to_bytes()))


def test_package_rejects_unknown_schema():
    import hashlib

    import msgpack

    body = msgpack.packb({"magic": "rehab-model-package", "schema": 99}, use_bin_type=True)
    blob = msgpack.packb({"body": body, "sha256": hashlib.sha256(body).digest()}, use_bin_type=True)
    with pytest.raises(PackageFormatError, match="schema 99"):
        ModelPackage.from_bytes(blob)


def test_registry_versions_promote_rollback(tmp_path):
    reg = ModelRegistry(tmp_path)
    v1 = reg.add(package(b"one"), {"n_components": 3})
    v2 = reg.add(package(b"two"), {"n_components": 4})
    assert (v1.version, v2.version) == (1, 2)
    assert reg.add(package(b"one")).version_id == v1.version_id  # idempotent
    assert reg.current("door") is None
    reg.promote("door", v1.version_id)
    reg.promote("door", v2.version_id)
    assert reg.current("door").version_id == v2.version_id
    assert reg.rollback("door").version_id == v1.version_id
    with pytest.raises(RegistryError, match="roll back"):
        reg.rollback("door")
    # A new registry over the same directory sees the same state (survives a restart).
    again = ModelRegistry(tmp_path)
    assert again.current("door").version_id == v1.version_id
    assert [v.version for v in again.list("door")] == [1, 2]
    assert ModelPackage.from_bytes(again.package_bytes("door", v2.version_id)).model_blob == b"two"


def test_half_written_version_is_not_listed_or_promotable(tmp_path):
    reg = ModelRegistry(tmp_path)
    v = reg.add(package(b"one"))
    (tmp_path / "versions" / "door" / f"{v.version_id}.json").unlink()  # crash before commit point
    assert reg.list("door") == []
    with pytest.raises(RegistryError):
        reg.promote("door", v.version_id)


def test_registry_detects_corruption_on_disk(tmp_path):
    reg = ModelRegistry(tmp_path)
    v = reg.add(package(b"one"))
    path = tmp_path / "versions" / "door" / f"{v.version_id}.pkg"
    path.write_bytes(path.read_bytes()[:-1] + b"X")
    with pytest.raises((RegistryError, PackageFormatError)):
        reg.package_bytes("door", v.version_id)


def test_registry_refuses_bad_names(tmp_path):
    reg = ModelRegistry(tmp_path)
    with pytest.raises(RegistryError):
        reg.list("../etc")
    with pytest.raises(RegistryError):
        reg.get("door", "not-hex")
    assert json.loads(json.dumps(reg.add(package()).as_dict()))["task"] == "door"


# -- the content address: what the version predicts, not when or from what it was made ----------

@pytest.fixture(scope="module")
def door_fits():
    """Two fits of the same door demonstrations at different times, and one of other data."""
    from learner.impedance_model import ImpedanceModel
    from learner.synthetic import door_demonstrations

    demos = door_demonstrations(n_trials=2, seed=0, stiffness_n_m=200.0, damping_n_s_m=5.0)
    first = ImpedanceModel(n_components=3).fit(demos, created_at="2026-01-01T00:00:00+00:00")
    again = ImpedanceModel(n_components=3).fit(demos, created_at="2026-03-04T05:06:07+00:00")
    other = ImpedanceModel(n_components=3).fit(
        door_demonstrations(n_trials=2, seed=1, stiffness_n_m=200.0, damping_n_s_m=5.0))
    return first, again, other


def test_two_identical_fits_are_one_version_and_other_data_another(tmp_path, door_fits):
    first, again, other = door_fits
    a = package(first.to_bytes(), created_at=1.0, trials=["t-1", "t-2"], fit_time_s=0.8)
    b = package(again.to_bytes(), created_at=2.0, trials=["t-1", "t-2"], fit_time_s=1.1)
    assert a.to_bytes() != b.to_bytes() and a.version_id == b.version_id
    assert package(other.to_bytes(), created_at=1.0).version_id != a.version_id
    assert replace(a, damping_n_s_m=6.0).version_id != a.version_id  # Ψ decides the assist's hand
    assert replace(a, axes=(1,)).version_id != a.version_id
    reg = ModelRegistry(tmp_path)
    v1 = reg.add(a, a.metadata)
    assert reg.add(b, b.metadata) == v1 and v1.metadata["created_at"] == 1.0  # the first record kept
    assert [v.version for v in reg.list("door")] == [1]
    back = ModelPackage.from_bytes(reg.package_bytes("door", v1.version_id))
    assert back == a and back.load_model().provenance_ == first.provenance_


def test_tampered_provenance_keeps_the_id_and_never_reaches_the_content(door_fits):
    """Provenance travels outside the hash (and so the signature): changing it is not detected,
    and is harmless, because what the id vouches for, ``content()``, holds none of it."""
    import msgpack

    pkg = package(door_fits[0].to_bytes(), created_at=1.0, trials=["t-1"])
    outer = msgpack.unpackb(pkg.to_bytes(), raw=False)
    outer["provenance"]["metadata"] = {"trials": ["forged"], "created_at": 0.0}
    outer["provenance"]["model"]["trial_ids"] = ["forged"]
    forged = msgpack.packb(outer, use_bin_type=True)
    loaded = ModelPackage.from_bytes(forged)
    assert version_id_of(forged) == pkg.version_id and loaded.metadata["trials"] == ["forged"]
    assert loaded.content() == pkg.content()
    assert loaded.content().metadata == {} and loaded.content().load_model().provenance_ == {}
    assert loaded.content().version_id == pkg.version_id
    outer["provenance"] = {"metadata": [], "model": None}
    with pytest.raises(PackageFormatError, match="provenance"):
        ModelPackage.from_bytes(msgpack.packb(outer, use_bin_type=True))


def test_a_changed_body_is_tampering(door_fits):
    import msgpack

    outer = msgpack.unpackb(package(door_fits[0].to_bytes()).to_bytes(), raw=False)
    body = msgpack.unpackb(outer["body"], raw=False)
    outer["body"] = msgpack.packb({**body, "damping_n_s_m": 0.0}, use_bin_type=True)
    with pytest.raises(PackageTampered):
        ModelPackage.from_bytes(msgpack.packb(outer, use_bin_type=True))


def test_a_schema_1_package_still_loads_under_its_old_id():
    import hashlib

    import msgpack

    body = msgpack.packb({"magic": "rehab-model-package", "schema": 1, "task": "door", "axes": [0],
                          "stiffness_n_m": 200.0, "damping_n_s_m": 5.0, "model": b"old model",
                          "metadata": {"created_at": 1.0}}, use_bin_type=True)  # fmt: skip
    blob = msgpack.packb({"body": body, "sha256": hashlib.sha256(body).digest()}, use_bin_type=True)
    pkg = ModelPackage.from_bytes(blob)
    assert version_id_of(blob) == hashlib.sha256(body).hexdigest()
    assert (pkg.model_blob, pkg.metadata) == (b"old model", {"created_at": 1.0})
