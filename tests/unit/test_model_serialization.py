"""Model blobs: round trip, content id, and rejection of corrupt, truncated, tampered or foreign blobs."""

import hashlib

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from learner import ImpedanceModel, ModelFormatError
from learner.bench import random_mixture
from learner.serialization import SCHEMA_VERSION, decode_model, join_provenance, split_provenance
from learner.synthetic import cake_demonstrations


@pytest.fixture(scope="module")
def fitted():
    demos = cake_demonstrations(n_trials=3, n_samples=200, seed=3)
    return demos, ImpedanceModel(k_range=(1, 4), random_state=1).fit(demos, created_at="2026-01-02T03:04:05+00:00")


def _envelope(blob):
    return msgpack.unpackb(blob, raw=False)


def _repack(envelope):
    return msgpack.packb(envelope, use_bin_type=True)


def test_round_trip_gives_identical_predictions_and_state(fitted):
    demos, model = fitted
    blob = model.to_bytes()
    loaded = ImpedanceModel.from_bytes(blob)
    assert loaded.model_id == model.model_id
    assert len(model.model_id) == 64 and int(model.model_id, 16) >= 0
    assert loaded.to_bytes() == blob
    assert loaded.get_params() == model.get_params()
    assert loaded.selection_scores_ == model.selection_scores_
    assert loaded.provenance_ == model.provenance_
    assert loaded.provenance_["created_at"] == "2026-01-02T03:04:05+00:00"
    for name in ("weights_", "means_", "covariances_"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name))
    h, t = demos[1].hand_position_m[::7], demos[1].elapsed_s[::7]
    for a, b in zip(model.predict(h, t), loaded.predict(h, t)):
        np.testing.assert_array_equal(a, b)
    for i in range(0, len(t), 5):
        for a, b in zip(model.predict_one(h[i], float(t[i])), loaded.predict_one(h[i], float(t[i]))):
            np.testing.assert_array_equal(a, b)


def test_model_id_is_the_sha256_of_the_payload(fitted):
    _, model = fitted
    envelope = _envelope(model.to_bytes())
    assert envelope["schema_version"] == SCHEMA_VERSION
    assert hashlib.sha256(envelope["payload"]).hexdigest() == model.model_id == envelope["sha256"]


def test_equal_content_gives_equal_bytes():
    rng = np.random.default_rng(0)
    mixture = random_mixture(3, 1, 1, rng)
    a = ImpedanceModel.from_mixture(*mixture, 1, time_range_s=(0.0, 1.0))
    b = ImpedanceModel.from_mixture(*mixture, 1, time_range_s=(0.0, 1.0))
    c = ImpedanceModel.from_mixture(*mixture, 1, time_range_s=(0.0, 2.0))
    assert a.to_bytes() == b.to_bytes() and a.model_id == b.model_id != c.model_id


def test_truncated_blobs_rejected(fitted):
    blob = fitted[1].to_bytes()
    for n in [0, 1, 2, 10, len(blob) // 2, len(blob) - 1]:
        with pytest.raises(ModelFormatError):
            ImpedanceModel.from_bytes(blob[:n])


def _same_model(a: ImpedanceModel, b: ImpedanceModel) -> bool:
    return a.model_id == b.model_id and a.get_params() == b.get_params() and all(
        np.array_equal(getattr(a, n), getattr(b, n)) for n in ("weights_", "means_", "covariances_"))


def test_flipped_bytes_rejected_unless_they_only_touch_the_provenance(fitted):
    """A flipped byte in the payload is always refused; one in the provenance (outside the hash)
    can load, but only ever as the very same model: same id, settings and arrays."""
    model = fitted[1]
    blob = model.to_bytes()
    payload = _envelope(blob)["payload"]
    start = blob.index(payload)
    for i in range(0, len(blob), max(1, len(blob) // 97)):
        bad = bytearray(blob)
        bad[i] ^= 0x5A
        if start <= i < start + len(payload):
            with pytest.raises(ModelFormatError):
                ImpedanceModel.from_bytes(bytes(bad))
            continue
        try:
            loaded = ImpedanceModel.from_bytes(bytes(bad))
        except ModelFormatError:
            continue
        assert _same_model(loaded, model) and loaded.provenance_ != model.provenance_


def test_tampered_payload_hash_mismatch(fitted):
    envelope = _envelope(fitted[1].to_bytes())
    payload = msgpack.unpackb(envelope["payload"], raw=False)
    payload["params"]["covariance_reg"] = 0.5
    envelope["payload"] = msgpack.packb(payload, use_bin_type=True)
    with pytest.raises(ModelFormatError, match="content hash mismatch"):
        ImpedanceModel.from_bytes(_repack(envelope))


def test_tampered_provenance_changes_neither_the_id_nor_a_prediction(fitted):
    demos, model = fitted
    envelope = _envelope(model.to_bytes())
    envelope["provenance"] = {**envelope["provenance"], "trial_ids": ["someone-else"], "created_at": "1970"}
    loaded = ImpedanceModel.from_bytes(_repack(envelope))
    assert loaded.provenance_["trial_ids"] == ["someone-else"]
    assert _same_model(loaded, model)
    h, t = demos[0].hand_position_m[::11], demos[0].elapsed_s[::11]
    for a, b in zip(model.predict(h, t), loaded.predict(h, t)):
        np.testing.assert_array_equal(a, b)


def test_identical_fits_share_an_id_whenever_they_ran_and_other_data_does_not():
    demos = cake_demonstrations(n_trials=3, n_samples=150, seed=5)
    first = ImpedanceModel(k_range=(1, 3)).fit(demos, created_at="2026-01-01T00:00:00+00:00")
    again = ImpedanceModel(k_range=(1, 3)).fit(demos, created_at="2026-06-30T23:59:59+00:00")
    assert first.provenance_["created_at"] != again.provenance_["created_at"]
    assert first.provenance_["fit_time_s"] != again.provenance_["fit_time_s"]
    assert first.model_id == again.model_id and first.to_bytes() != again.to_bytes()
    other = ImpedanceModel(k_range=(1, 3)).fit(cake_demonstrations(n_trials=3, n_samples=150, seed=6))
    assert other.model_id != first.model_id
    assert ImpedanceModel(k_range=(1, 3), covariance_reg=1e-4).fit(demos).model_id != first.model_id


def test_the_content_without_provenance_is_the_same_model(fitted):
    model = fitted[1]
    content, provenance = split_provenance(model.to_bytes())
    assert provenance == model.provenance_
    loaded = ImpedanceModel.from_bytes(content)
    assert _same_model(loaded, model) and loaded.provenance_ == {}
    assert join_provenance(content, provenance) == model.to_bytes()


def test_a_schema_1_blob_still_loads_under_its_old_id(fitted):
    """Schema 1 hashed the provenance with the payload: a stored v1 model keeps its id."""
    model = fitted[1]
    envelope = _envelope(model.to_bytes())
    payload = msgpack.unpackb(envelope["payload"], raw=False)
    payload = {k: v for k, v in sorted({**payload, "provenance": envelope["provenance"]}.items())}
    data = msgpack.packb(payload, use_bin_type=True)
    old_id = hashlib.sha256(data).hexdigest()
    old = _repack({"format": envelope["format"], "payload": data, "schema_version": 1, "sha256": old_id})
    loaded = ImpedanceModel.from_bytes(old)
    assert loaded.model_id == old_id != model.model_id and loaded.to_bytes() == old
    assert loaded.provenance_ == model.provenance_
    assert all(np.array_equal(getattr(loaded, n), getattr(model, n)) for n in ("weights_", "means_"))


def test_wrong_schema_version_and_format_rejected(fitted):
    envelope = _envelope(fitted[1].to_bytes())
    with pytest.raises(ModelFormatError, match="unsupported schema version 99"):
        ImpedanceModel.from_bytes(_repack({**envelope, "schema_version": 99}))
    with pytest.raises(ModelFormatError, match="provenance is a list"):
        ImpedanceModel.from_bytes(_repack({**envelope, "provenance": [1]}))
    with pytest.raises(ModelFormatError, match="format is 'something.else'"):
        ImpedanceModel.from_bytes(_repack({**envelope, "format": "something.else"}))
    with pytest.raises(ModelFormatError, match="not a model envelope"):
        ImpedanceModel.from_bytes(_repack({"hello": 1}))
    with pytest.raises(ModelFormatError, match="must be bytes"):
        ImpedanceModel.from_bytes("not bytes")


def _forge(blob, mutate):
    """Re-sign a payload after ``mutate``: the hash matches, so the content checks must catch it."""
    envelope = _envelope(blob)
    payload = msgpack.unpackb(envelope["payload"], raw=False)
    mutate(payload)
    data = msgpack.packb(payload, use_bin_type=True)
    return _repack({**envelope, "payload": data, "sha256": hashlib.sha256(data).hexdigest()})


def _drop_component(payload):
    weights = payload["arrays"]["weights"]
    weights["data"], weights["shape"] = weights["data"][:-8], [weights["shape"][0] - 1]


@pytest.mark.parametrize(
    "mutate, match",
    [
        (_drop_component, "invalid content"),
        (lambda p: p["arrays"]["means"].update(dtype="<f4"), "unsupported dtype"),
        (lambda p: p["arrays"]["means"].update(data=b"\x00" * 8), "needs .* bytes; got 8"),
        (lambda p: p["arrays"]["means"].update(shape="3x4"), "invalid shape"),
        (lambda p: p["state"].pop("p"), "invalid content"),
        (lambda p: p["params"].update(no_such_param=1), "invalid content"),
        (lambda p: p.update(provenance={}), "payload must have keys"),  # not hashed: not here
    ],
)
def test_consistently_hashed_but_invalid_content_rejected(fitted, mutate, match):
    with pytest.raises(ModelFormatError, match=match):
        ImpedanceModel.from_bytes(_forge(fitted[1].to_bytes(), mutate))


def test_model_format_error_is_a_value_error():
    assert issubclass(ModelFormatError, ValueError)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_raise_anything_but_model_format_error(data):
    with pytest.raises(ModelFormatError):
        decode_model(data)
