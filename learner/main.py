"""`rehab learner`: run the learner service (recording, training, model registry) until stopped."""

from __future__ import annotations

import argparse
import os
import sys
import logging
from pathlib import Path
from typing import Mapping

from rehab.lifecycle import stop_event
from wire.keys import Keys
from wire.errors import InvalidSettingsError
from wire.network import NetworkSettings, add_network_arguments


def default_training_specs() -> dict:
    """One TrainingSpec per task of the catalogue (``wire.tasks``): its axes and eq. 2's Γ, Ψ.

    Γ, Ψ are the nominal therapist values the paper pre-selects; the same values travel inside
    every model package so the assist estimates the patient's hand exactly as the fit did.
    """
    from learner.training import TrainingSpec
    from wire.tasks import HAND_DAMPING_N_S_M, HAND_STIFFNESS_N_M, TASKS

    return {name: TrainingSpec(task=name, axes=spec.axes, stiffness_n_m=HAND_STIFFNESS_N_M,
                               damping_n_s_m=HAND_DAMPING_N_S_M) for name, spec in TASKS.items()}  # fmt: skip


#: Variables that override this job's own flags (a settings file's value yields to them).
ENV_VARS = {"model_signing_key": "REHAB_MODEL_SIGNING_KEY"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default="learner-data", type=Path,
                        help="directory for recorded trials and model versions (default ./learner-data)")
    parser.add_argument("--instance", default="learner-1", help="instance name (liveliness, status)")
    parser.add_argument("--model-signing-key", default=None, type=Path, metavar="PEM",
                        help="Ed25519 key every model announcement is signed with (env REHAB_MODEL_SIGNING_KEY; "
                             "default DATA/model-signing.key, made on first start)")
    parser.add_argument("--log-level", default="INFO")
    add_network_arguments(parser)


def model_signing_key(args: argparse.Namespace, env: Mapping[str, str] | None = None):
    """The learner's signing key: ``--model-signing-key``, else ``REHAB_MODEL_SIGNING_KEY``, else
    the one kept in the data directory (made on first start; its .pub is logged, for the assists)."""
    from wire.model_signing import fingerprint, read_signing_key, signing_key_in

    env = os.environ if env is None else env
    path = args.model_signing_key or env.get("REHAB_MODEL_SIGNING_KEY")
    if path:
        return read_signing_key(path)
    key, pub_path, created = signing_key_in(args.data)
    logging.log(logging.WARNING if created else logging.INFO,
                "model-signing key %s %s in the data directory: every assist needs %s (--model-verify-key)",
                fingerprint(key), "made" if created else "kept", pub_path)  # fmt: skip
    return key


def run(args: argparse.Namespace) -> int:
    from learner.service import LearnerService

    logging.basicConfig(level=args.log_level, format="%(asctime)s learner %(levelname)s %(message)s")
    try:
        network = NetworkSettings.from_args(args).require_secure()
        signing_key = model_signing_key(args)
    except InvalidSettingsError as exc:
        print(f"rehab learner: {exc}", file=sys.stderr)
        return 2
    stop = stop_event()
    with network.open_session() as session:
        service = LearnerService(session, Keys(network.prefix), args.data, default_training_specs(),
                                 instance=args.instance, signing_key=signing_key)
        logging.info("learner up: data in %s, prefix %s", args.data, network.prefix)
        try:
            stop.wait()
        finally:
            service.close()
    return 0
