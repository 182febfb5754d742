"""Model packages (learner.model_package): the bytes, their content address and what
tampering looks like, in memory (the registry on a real directory: tests/adapters/test_model_registry.py)."""

import pytest

from learner.model_package import ModelPackage, PackageFormatError, PackageTampered, version_id_of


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
