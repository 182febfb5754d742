"""The model registry on the learner's disk: immutable versions, a current version per task.

Layout under ``root``::

    versions/<task>/<version_id>.pkg     the ModelPackage bytes (addressed by content, never rewritten)
    versions/<task>/<version_id>.json    metadata (version number, created-at, K, trials, ...)
    current/<task>.json                  {"history": [version_id, ...]} — the last is current

Every file is written to a temporary name, fsynced and renamed into place, so a crash leaves
either the old file or the new one, never half of one; a version is only listed once its
package and metadata are both in place, and only a listed version can be promoted (so a
half-written model is never announced). The current version is per task: a model describes how
the therapist performs the task, not the patient; per-patient assistance comes from the PID.
Promote appends to the history, roll back pops it, so roll-backs can go several steps.
"""

from __future__ import annotations

import json
import re
import threading
from dataclasses import dataclass
from pathlib import Path

from learner.model_package import ModelPackage, version_id_of
from learner.storage import atomic_write

__all__ = ["ModelRegistry", "ModelVersion", "RegistryError"]

_TASK_RE = re.compile(r"^[a-z][a-z0-9_-]{0,31}$")
_ID_RE = re.compile(r"^[0-9a-f]{64}$")


class RegistryError(Exception):
    """A registry operation is refused (unknown task/version, nothing to roll back to...)."""


@dataclass(frozen=True)
class ModelVersion:
    """A stored version's metadata (what lists and announcements show)."""

    task: str
    version_id: str
    version: int
    size_bytes: int
    metadata: dict

    def as_dict(self) -> dict:
        return {
            "task": self.task,
            "version_id": self.version_id,
            "version": self.version,
            "size_bytes": self.size_bytes,
            **self.metadata,
        }


class ModelRegistry:
    """Content-addressed model versions per task with promote / roll back (thread-safe)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._lock = threading.Lock()
        (self.root / "versions").mkdir(parents=True, exist_ok=True)
        (self.root / "current").mkdir(parents=True, exist_ok=True)

    @staticmethod
    def _check_task(task: str) -> str:
        if not isinstance(task, str) or not _TASK_RE.match(task):
            raise RegistryError(f"invalid task name {task!r}")
        return task

    @staticmethod
    def _check_id(version_id: str) -> str:
        if not isinstance(version_id, str) or not _ID_RE.match(version_id):
            raise RegistryError(f"invalid version id {version_id!r} (expected 64 hex digits)")
        return version_id

    def _dir(self, task: str) -> Path:
        return self.root / "versions" / self._check_task(task)

    def add(self, package: ModelPackage, metadata: dict | None = None) -> ModelVersion:
        """Store a package as a new immutable version. One with a stored version's content id (an
        identical fit, whatever its provenance) is that version: its first record is kept."""
        blob = package.to_bytes()
        version_id = version_id_of(blob)
        task = self._check_task(package.task)
        with self._lock:
            existing = self._read_meta(task, version_id)
            if existing is not None:
                return existing
            number = len(self.list(task)) + 1
            meta = {"version": number, "size_bytes": len(blob), **(metadata or {})}
            atomic_write(self._dir(task) / f"{version_id}.pkg", blob)
            # The metadata file is the commit point: a version without it is not listed.
            atomic_write(self._dir(task) / f"{version_id}.json", json.dumps(meta, sort_keys=True).encode())
            return self._read_meta(task, version_id)  # type: ignore[return-value]

    def _read_meta(self, task: str, version_id: str) -> ModelVersion | None:
        meta_path = self._dir(task) / f"{version_id}.json"
        pkg_path = self._dir(task) / f"{version_id}.pkg"
        if not (meta_path.exists() and pkg_path.exists()):
            return None
        meta = json.loads(meta_path.read_text())
        number = int(meta.pop("version"))
        size = int(meta.pop("size_bytes"))
        return ModelVersion(task, version_id, number, size, meta)

    def list(self, task: str) -> list[ModelVersion]:
        """All complete versions of a task, oldest first."""
        folder = self._dir(task)
        if not folder.exists():
            return []
        found = [self._read_meta(task, p.stem) for p in folder.glob("*.json") if _ID_RE.match(p.stem)]
        return sorted((v for v in found if v is not None), key=lambda v: v.version)

    def get(self, task: str, version_id: str) -> ModelVersion:
        meta = self._read_meta(self._check_task(task), self._check_id(version_id))
        if meta is None:
            raise RegistryError(f"no version {version_id} of task {task!r}")
        return meta

    def package_bytes(self, task: str, version_id: str) -> bytes:
        """The stored package bytes, verified against their id."""
        self.get(task, version_id)
        blob = (self._dir(task) / f"{version_id}.pkg").read_bytes()
        if version_id_of(blob) != version_id:
            raise RegistryError(f"version {version_id} of {task!r} is corrupt on disk")
        return blob

    def _history(self, task: str) -> list[str]:
        path = self.root / "current" / f"{self._check_task(task)}.json"
        if not path.exists():
            return []
        return list(json.loads(path.read_text()).get("history", []))

    def _write_history(self, task: str, history: list[str]) -> None:
        path = self.root / "current" / f"{task}.json"
        atomic_write(path, json.dumps({"history": history}).encode())

    def current(self, task: str) -> ModelVersion | None:
        history = self._history(task)
        return self.get(task, history[-1]) if history else None

    def promote(self, task: str, version_id: str) -> ModelVersion:
        """Make a stored version current for its task."""
        with self._lock:
            version = self.get(task, version_id)
            history = self._history(task)
            if not history or history[-1] != version_id:
                history.append(version_id)
                self._write_history(task, history)
            return version

    def rollback(self, task: str) -> ModelVersion:
        """Return to the version that was current before the present one."""
        with self._lock:
            history = self._history(task)
            if len(history) < 2:
                raise RegistryError(f"task {task!r} has no earlier version to roll back to")
            history.pop()
            self._write_history(task, history)
            return self.get(task, history[-1])

    def sweep_orphans(self) -> list[Path]:
        """Remove the packages whose metadata file was never written (a learner killed between
        the two writes of :meth:`add`) and return them. Such a package was never listed, so
        never promoted nor announced, and nothing names it: left, it would stay for good. A
        listed version has both files and is never touched. Only for a registry whose one
        writer is starting: a live writer's package would go before its metadata came."""
        removed = []
        with self._lock:
            for folder in sorted(p for p in (self.root / "versions").iterdir() if p.is_dir()):
                for pkg in sorted(folder.glob("*.pkg")):
                    if not _ID_RE.match(pkg.stem) or (folder / f"{pkg.stem}.json").exists():
                        continue
                    try:
                        pkg.unlink()
                    except FileNotFoundError:
                        continue
                    removed.append(pkg)
        return removed

    def tasks(self) -> list[str]:
        return sorted(p.name for p in (self.root / "versions").iterdir() if p.is_dir())
