"""The model registry on a real directory (the packages it holds: tests/unit/test_model_package.py)."""

import json
from dataclasses import replace

import pytest

from learner.model_package import ModelPackage, PackageFormatError
from learner.registry import ModelRegistry, RegistryError
from tests.unit.test_model_package import door_fits, package  # noqa: F401 (a fixture)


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


