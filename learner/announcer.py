"""Models on the wire: promoting a version, announcing each task's current one, serving versions.

A version is announced (``ModelAnnouncement`` on ``{p}/models/{task}/current``) when it is
promoted or rolled back to, and answered to late joiners' queries of the same key; its bytes
are served as a ``ModelBlob`` on ``{p}/models/{task}/versions/{id}``. Both are signed when sent,
with the key held now (a rotated key re-signs every version); without a key they go out
unsigned, which a verifying assist refuses.
"""

from __future__ import annotations

import threading
import time

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from learner.model_package import ModelPackage
from learner.registry import ModelRegistry, ModelVersion, RegistryError
from wire import qos
from wire.keys import Keys
from wire.messages import ModelAnnouncement, ModelBlob, encode
from wire.model_signing import sign_model

__all__ = ["CONTENT_TYPE", "ModelAnnouncer"]

CONTENT_TYPE = "application/x-rehab-model-package+msgpack"


class ModelAnnouncer:
    """The registry's current versions, as the bus sees them."""

    def __init__(self, session, keys: Keys, registry: ModelRegistry, tasks,
                 signing_key: Ed25519PrivateKey | None = None) -> None:  # fmt: skip
        """``tasks``: the task names this learner answers ``current`` queries for by name."""
        self.session, self.keys, self.registry, self.tasks = session, keys, registry, tasks
        self.signing_key = signing_key
        self._seq = 0
        self._publishers = {}  # task -> its announcement publisher, declared on first use
        self._lock = threading.Lock()  # one change of a task's current version at a time

    def promote(self, task: str, version_id: str) -> ModelVersion:
        """Make ``version_id`` ``task``'s current version and announce it (RegistryError if unknown)."""
        # Verify the stored bytes load as a model before announcing: never announce a bad one.
        ModelPackage.from_bytes(self.registry.package_bytes(task, version_id)).load_model()
        with self._lock:
            version = self.registry.promote(task, version_id)
        self.announce(version)
        return version

    def rollback(self, task: str) -> ModelVersion:
        """Make ``task``'s previous current version current again and announce it."""
        with self._lock:
            version = self.registry.rollback(task)
        self.announce(version)
        return version

    def announce(self, version: ModelVersion) -> None:
        pub = self._publishers.get(version.task)
        if pub is None:
            pub = self.session.declare_publisher(self.keys.model_current(version.task), **qos.MODELS.kwargs())
            self._publishers[version.task] = pub
        pub.put(encode(self.announcement(version)))

    def announcement(self, version: ModelVersion) -> ModelAnnouncement:
        self._seq += 1
        return ModelAnnouncement(
            seq=self._seq, stamp_ns=time.time_ns(), task=version.task, model_id=version.version_id,
            version=version.version, size_bytes=version.size_bytes,
            n_components=int(version.metadata.get("n_components", 0)),
            created_at=float(version.metadata.get("created_at", 0.0)),
            key=self.keys.model_version(version.task, version.version_id), signature=self._signature(version))

    def _signature(self, version: ModelVersion) -> bytes:
        if self.signing_key is None:
            return b""
        return sign_model(self.signing_key, version.task, version.version_id, version.version)

    # -- queryables ----------------------------------------------------------------------------
    def on_current_query(self, query) -> None:
        """``{p}/models/{task}/current`` (``*`` for every task): each current announcement."""
        task = str(query.key_expr).split("/")[-2]
        if task == "*":
            tasks = self.registry.tasks()
        elif task in self.tasks:
            tasks = [task]
        else:
            return
        for name in tasks:
            current = self.registry.current(name)
            if current is not None:
                query.reply(self.keys.model_current(name), encode(self.announcement(current)))

    def on_version_query(self, query) -> None:
        """``{p}/models/{task}/versions/{id}``: the version's ModelBlob, or no reply if not ours."""
        parts = str(query.key_expr).split("/")
        task, version_id = parts[-3], parts[-1]
        try:
            version = self.registry.get(task, version_id)
            body = self.registry.package_bytes(task, version_id)
        except RegistryError:
            return  # not ours / unknown: no reply, the caller times out or asks elsewhere
        blob = ModelBlob(seq=version.version, stamp_ns=time.time_ns(), task=task, model_id=version_id,
                         version=version.version, content_type=CONTENT_TYPE, body=body,
                         signature=self._signature(version))  # fmt: skip
        query.reply(self.keys.model_version(task, version_id), encode(blob))
