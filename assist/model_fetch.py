"""The assist's models: each task's current version fetched from the learner, verified (the
learner's signature and the content id: :mod:`assist.model_intake`), prepared and warmed, on the
service's worker thread — never on the hot path.

A model per task: :attr:`ModelFetcher.models` holds each task's last good model; a refused
version is counted by reason and the task keeps the one it had.
"""

from __future__ import annotations

import logging
from typing import Callable

from assist.controller import PreparedModel
from assist.model_intake import ModelRefused, check_announcement, check_blob
from rehab.lifecycle import settle_heap
from wire.keys import Keys
from wire.messages import DecodeCounters, ModelAnnouncement, ModelBlob
from wire.model_signing import ModelVerifier
from wire.rpc import PeerUnavailable, RemoteError, call

log = logging.getLogger("rehab.assist")

__all__ = ["ModelFetcher"]


class ModelFetcher:
    """Fetches, verifies and keeps each task's last good model (worker thread)."""

    def __init__(self, session, keys: Keys, verifier: ModelVerifier, timeout_s: float,
                 counters: DecodeCounters, stats: dict, on_accepted: Callable[[str], None]) -> None:  # fmt: skip
        """``counters``: the model decode counters (refusals are counted there by reason);
        ``stats``: the service's counters (``model_swaps``, ``models_rejected``);
        ``on_accepted(task)``: called once a good model of ``task`` is in :attr:`models`."""
        self._session, self._keys, self.verifier = session, keys, verifier
        self._timeout_s = timeout_s
        self.counters, self._stats = counters, stats
        self._on_accepted = on_accepted
        self.models: dict[str, PreparedModel] = {}  # task -> last good model
        self._refusals_logged: set[str] = set()  # reasons already logged (a flood logs once)

    def announcement(self, payload: bytes) -> ModelAnnouncement | None:
        """An announcement's payload decoded (None, counted, if it is not one)."""
        return self.counters.try_decode(payload, ModelAnnouncement)

    def fetch_current(self, task: str) -> None:
        """Ask the learner for the current model of ``task`` ('*': every task) and load it."""
        key = self._keys.all_current_models if task == "*" else self._keys.model_current(task)
        for reply in self._session.get(key, timeout=self._timeout_s):
            if reply.ok is not None:
                ann = self.announcement(reply.ok.payload.to_bytes())
                if ann is not None:
                    self.load(ann)

    def load(self, ann: ModelAnnouncement) -> None:
        """Verify, fetch, verify again and prepare an announced version; any refusal is counted
        by reason and the task keeps its last good model."""
        try:
            # Verified first, even for the version already held: a forged announcement is
            # counted, and never makes us fetch anything.
            key = check_announcement(ann, self.verifier, self._keys)
            current = self.models.get(ann.task)
            if current is not None and current.model_id == ann.model_id:
                return
            try:
                blob: ModelBlob = call(self._session, key, "get", {}, self._timeout_s, payload_type=ModelBlob)
            except (PeerUnavailable, RemoteError) as exc:
                raise ModelRefused("unavailable", str(exc)) from None
            package = check_blob(ann, blob, self.verifier)
            prepared = PreparedModel(package.load_model(), tuple(package.axes), package.stiffness_n_m,
                                     package.damping_n_s_m, version=ann.version, model_id=ann.model_id)
            # Warm the prediction path once so the first real cycle pays no first-call costs.
            zeros = [0.0] * len(prepared.axes)
            prepared.reference(zeros, 0.0, by_time=False)
            prepared.reference(zeros, 0.0, by_time=True)
        except ModelRefused as exc:
            self._refuse(ann, exc.reason, exc.detail)
            return
        except Exception as exc:  # noqa: BLE001 - whatever is wrong with a new model, keep the last good one
            # ValueError (model, axes), ZError, anything a corrupt model makes its decoder raise.
            self._refuse(ann, "bad_model", f"{type(exc).__name__}: {exc}")
            return
        self.accept(ann.task, prepared)

    def accept(self, task: str, prepared: PreparedModel) -> None:
        """Keep a verified model as ``task``'s last good one; a running trial of ``task`` swaps
        to it between two cycles, a trial of any other task never sees it."""
        self.models[task] = prepared  # stored before it is posted: the hot path reads it here
        self._stats["model_swaps"] += 1
        self._on_accepted(task)
        # The compiled model is meant to stay: out of the full GC passes (rehab.lifecycle). Its
        # predecessor's objects, if frozen, stay allocated — a model's few, once per promotion.
        settle_heap(f"model {prepared.version} of {task!r} installed")

    def _refuse(self, ann: ModelAnnouncement, reason: str, detail: str) -> None:
        """Count a refused version (``rejected.model.<reason>`` and ``models_rejected`` in the
        status); log each reason once, so a forger's flood cannot flood the log."""
        self.counters.reject(reason, detail)
        self._stats["models_rejected"] += 1
        level = logging.DEBUG if reason in self._refusals_logged else logging.WARNING
        self._refusals_logged.add(reason)
        log.log(level, "model %s v%s of %r refused (%s); keeping the last good one: %s (further '%s' "
                "refusals are counted in the status, not logged)", ann.model_id[:12], ann.version, ann.task,
                reason, detail, reason)  # fmt: skip
