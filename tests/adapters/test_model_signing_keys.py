"""The model-signing key files ``rehab pki`` and the learner make, and the services' flags that
name them, on a real directory (what is signed and verified: tests/unit/test_model_signing.py)."""

from __future__ import annotations

import stat

import pytest

from rehab.cli import main as rehab_main
from tests.unit.test_model_signing import ID, _refused
from wire import pki
from wire.errors import InvalidSettingsError
from wire.model_signing import (
    MODEL_SIGNING_KEY, MODEL_VERIFY_KEY, PREVIOUS_VERIFY_KEY, ModelVerifier, fingerprint, make_signing_key,
    read_signing_key, read_verify_keys, sign_model, signing_key_in,
)  # fmt: skip


# -- key files ------------------------------------------------------------------------------
def test_a_key_pair_in_a_directory_private_0600_public_readable(tmp_path):
    key_path, pub_path = make_signing_key(tmp_path)
    assert key_path.name == MODEL_SIGNING_KEY and pub_path.name == MODEL_VERIFY_KEY
    assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
    key, (pub,) = read_signing_key(key_path), read_verify_keys([pub_path])
    ModelVerifier([pub]).verify("door", ID, 1, sign_model(key, "door", ID, 1))
    assert b"PRIVATE" not in pub_path.read_bytes()


def test_a_pair_is_never_replaced_silently_and_rotation_keeps_the_old_public_key(tmp_path):
    key_path, pub_path = make_signing_key(tmp_path)
    old_key, old_pub = read_signing_key(key_path), pub_path.read_bytes()
    with pytest.raises(pki.PkiError, match="already holds a model-signing key"):
        make_signing_key(tmp_path)
    make_signing_key(tmp_path, rotate=True)
    assert (tmp_path / PREVIOUS_VERIFY_KEY).read_bytes() == old_pub
    new_key = read_signing_key(key_path)
    assert fingerprint(new_key) != fingerprint(old_key)
    (new_pub,) = read_verify_keys([pub_path])
    assert _refused(ModelVerifier([new_pub]), "door", ID, 1, sign_model(old_key, "door", ID, 1)) == "bad_signature"


def test_key_files_that_are_missing_or_of_the_wrong_kind_are_setting_errors(tmp_path):
    key_path, pub_path = make_signing_key(tmp_path)
    with pytest.raises(InvalidSettingsError, match="cannot be read"):
        read_signing_key(tmp_path / "absent.key")
    with pytest.raises(InvalidSettingsError, match="as a public key"):
        read_verify_keys([key_path])  # a private key given where the public one belongs
    with pytest.raises(InvalidSettingsError, match="cannot be read"):
        read_signing_key(pub_path)
    pki.make_ca(tmp_path / "ca")
    with pytest.raises(InvalidSettingsError, match="not Ed25519"):
        read_signing_key(tmp_path / "ca" / pki.CA_KEY)  # an EC key


def test_the_learner_makes_its_key_once_and_reuses_it(tmp_path):
    key, pub_path, created = signing_key_in(tmp_path / "data")
    assert created and pub_path == tmp_path / "data" / MODEL_VERIFY_KEY
    again, _, created_again = signing_key_in(tmp_path / "data")
    assert not created_again and fingerprint(again) == fingerprint(key)
    pub_path.unlink()  # a lost .pub is rewritten from the .key
    signing_key_in(tmp_path / "data")
    assert fingerprint(read_verify_keys([pub_path])[0]) == fingerprint(key)


def test_throwaway_pki_and_rehab_pki_make_a_pair_and_hand_each_role_its_half(tmp_path, capsys):
    p = pki.throwaway_pki(tmp_path / "run", ["learner", "assist-hd2-1", "gateway-hd2-1"])
    assert p.model_signing_key.is_file() and p.model_verify_key.is_file()
    assert p.args("learner")[-2:] == ["--model-signing-key", str(p.model_signing_key)]
    assert p.args("assist-hd2-1")[-2:] == ["--model-verify-key", str(p.model_verify_key)]
    assert p.env("learner")["REHAB_MODEL_SIGNING_KEY"] == str(p.model_signing_key)
    assert p.env("assist-hd2-1")["REHAB_MODEL_VERIFY_KEY"] == str(p.model_verify_key)
    assert "REHAB_MODEL_SIGNING_KEY" not in p.env("assist-hd2-1")
    gateway = p.env("gateway-hd2-1")
    assert not {"REHAB_MODEL_SIGNING_KEY", "REHAB_MODEL_VERIFY_KEY"} & set(gateway)
    assert "--model-verify-key" not in p.args("gateway-hd2-1")

    clinic = tmp_path / "clinic"
    assert rehab_main(["pki", "init", "--dir", str(clinic)]) == 0
    first = read_signing_key(clinic / MODEL_SIGNING_KEY)
    assert fingerprint(first) in capsys.readouterr().out
    assert rehab_main(["pki", "model-key", "--dir", str(clinic)]) == 2  # exists: refused
    assert rehab_main(["pki", "model-key", "--dir", str(clinic), "--rotate"]) == 0
    assert fingerprint(read_signing_key(clinic / MODEL_SIGNING_KEY)) != fingerprint(first)
    assert (clinic / PREVIOUS_VERIFY_KEY).is_file()


# -- the services' flags (rehab learner / rehab assist) ------------------------------------------
def _args(module, argv):
    import argparse

    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return parser.parse_args(argv)


def test_the_learner_signs_with_the_flag_else_the_env_else_a_key_of_its_own(tmp_path, caplog):
    from learner import main as learner_main

    clinic = pki.throwaway_pki(tmp_path / "pki", ["learner"])
    other_key, _ = make_signing_key(tmp_path / "other")
    data = tmp_path / "data"
    flag = _args(learner_main, ["--data", str(data), "--model-signing-key", str(clinic.model_signing_key)])
    env = {"REHAB_MODEL_SIGNING_KEY": str(other_key)}
    clinic_fp = fingerprint(read_signing_key(clinic.model_signing_key))
    assert fingerprint(learner_main.model_signing_key(flag, env)) == clinic_fp
    plain = _args(learner_main, ["--data", str(data)])
    assert fingerprint(learner_main.model_signing_key(plain, env)) == fingerprint(read_signing_key(other_key))
    assert not (data / MODEL_SIGNING_KEY).exists()
    with caplog.at_level("WARNING"):
        own = learner_main.model_signing_key(plain, {})
    assert (data / MODEL_SIGNING_KEY).is_file() and str(data / MODEL_VERIFY_KEY) in caplog.text
    assert fingerprint(learner_main.model_signing_key(plain, {})) == fingerprint(own)
    with pytest.raises(InvalidSettingsError):
        learner_main.model_signing_key(_args(learner_main, ["--model-signing-key", str(tmp_path / "none")]), {})


def test_the_assist_verifies_with_the_flags_else_the_env_and_needs_a_key_on_the_secure_bus(tmp_path):
    from assist import main as assist_main
    from wire.network import NetworkSettings

    clinic = pki.throwaway_pki(tmp_path / "pki", ["assist-hd2-1"])
    _, old_pub = make_signing_key(tmp_path / "old")
    secure = NetworkSettings(connect=("tls/127.0.0.1:7447",), tls=clinic.tls("assist-hd2-1"))
    plain = NetworkSettings()
    both = _args(assist_main, ["--model-verify-key", str(clinic.model_verify_key), "--model-verify-key", str(old_pub)])
    assert len(assist_main.model_verifier(both, secure, {}).keys) == 2
    env = {"REHAB_MODEL_VERIFY_KEY": f"{clinic.model_verify_key},{old_pub}"}
    assert len(assist_main.model_verifier(_args(assist_main, []), secure, env).keys) == 2
    assert len(assist_main.model_verifier(both, secure, env).keys) == 2  # flags win, not added to
    with pytest.raises(InvalidSettingsError, match="no model verify key"):
        assist_main.model_verifier(_args(assist_main, []), secure, {})
    assert not assist_main.model_verifier(_args(assist_main, []), plain, {}).verifies
    with pytest.raises(InvalidSettingsError, match="as a public key"):
        assist_main.model_verifier(_args(assist_main, ["--model-verify-key", str(clinic.model_signing_key)]),
                                   secure, {})  # fmt: skip
