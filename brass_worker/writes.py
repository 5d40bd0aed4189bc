"""Writable data resources: one call's working copy, and committing it as a new version.

A call that binds a writable resource (``mode="rw"``, bound as ``name@rw``) runs like this:

1. The worker takes the dataset's writer lock (``protocol.TAKE_WRITER_SCRIPT``), waiting for
   another call that holds it, so writers to one dataset run one after another and each
   starts from the version the one before made: no update is lost. A thread of the process
   (``LockKeeper``) renews the lock while the call runs.
2. The service sees a ``WorkingCopy``: reads find the newest version's files (copied into a
   private folder when first asked for, so a call pays only for the files it touches), writes
   land in that folder.
3. If the call succeeds, what it put and deleted goes to ``protocol.COMMITS_STREAM`` and a
   gateway makes it the next version (``DatasetStore.commit_call``; a worker cannot write
   the store); the worker waits for the outcome, and the call's result names the version.
   If the call fails, its changes are dropped.

A redelivered call commits once: the commit script remembers the version each call made.
"""

from __future__ import annotations

import builtins
import hashlib
import json
import logging
import os
import shutil
import stat
import tempfile
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from brass import core
from brass import protocol as p
from brass.datasets import clean_path
from brass.errors import BrassError, DeadlineExceeded, ServiceError, error_from_dict
from brass.service import DataResource

__all__ = ["MAX_COMMIT_BYTES", "LockKeeper", "WorkingCopy", "Writes"]

log = logging.getLogger("brass.worker")

#: The most one call may put into one writable resource (it travels through Valkey).
MAX_COMMIT_BYTES = 64 << 20
#: Waiting for the writer lock: from the first pause to the last, doubling.
_LOCK_PAUSE_FIRST_S = 0.005
_LOCK_PAUSE_LAST_S = 0.1
#: Each wait for a commit's outcome (seconds; within any client's socket timeout).
_OUTCOME_POLL_S = 2


class WorkingCopy(DataResource):
    """A writable resource for one call: version ``base`` of its dataset (0: none yet) as
    seen through a private folder (``root``). ``get_file_path_for`` gives a path there to
    read or write (a file of the base version is copied in when first asked for); ``remove``
    deletes a file; ``list`` shows the files as the call left them. Use these, not ``root``
    directly: files of the base version not asked for are not in ``root``."""

    def __init__(self, name: str, versions: Path, base: int, dataset: str) -> None:
        super().__init__(name, tempfile.mkdtemp(prefix="brass-write-"), "rw", dataset)
        self.base = base
        self._source = versions / str(base)
        self.manifest: dict[str, dict[str, Any]] = (
            json.loads((versions / f"{base}.json").read_text())["files"] if base else {}
        )
        self.deleted: set[str] = set()

    def _relative(self, path: str) -> str:
        try:
            return clean_path(path)
        except BrassError as exc:
            raise ServiceError(f"{self.name}: {exc.message}", resource=self.name) from None

    def get_file_path_for(self, path: str) -> str:
        relative = self._relative(path)
        full = self.root / relative
        if relative in self.deleted:
            self.deleted.discard(relative)  # about to be written again
        elif relative in self.manifest and not full.exists():
            full.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(self._source / relative, full)
        else:
            full.parent.mkdir(parents=True, exist_ok=True)
        return str(full)

    def remove(self, path: str) -> None:
        """Delete ``path`` (a file) from the dataset."""
        relative = self._relative(path)
        (self.root / relative).unlink(missing_ok=True)
        if relative in self.manifest:
            self.deleted.add(relative)

    def list(self) -> list[str]:
        written = {Path(f).relative_to(self.root).as_posix() for f in self._files()}
        return sorted("/" + f for f in (self.manifest.keys() - self.deleted) | written)

    def _files(self) -> builtins.list[str]:
        found = []
        for folder, _, names in os.walk(self.root):
            found += [os.path.join(folder, n) for n in names]
        return found

    def changes(self) -> tuple[dict[str, bytes], builtins.list[str]]:
        """What the call put (path -> content; files copied in and left unchanged are not)
        and deleted."""
        put: dict[str, bytes] = {}
        total = 0
        for full in self._files():
            relative = Path(full).relative_to(self.root).as_posix()
            mode = os.lstat(full).st_mode
            if not stat.S_ISREG(mode):
                raise ServiceError(
                    f"{self.name}: {'/' + relative!r} is not a regular file (a writable "
                    "resource holds files only, no links)",
                    resource=self.name,
                )
            data = Path(full).read_bytes()
            known = self.manifest.get(relative)
            if known and known["sha256"] == hashlib.sha256(data).hexdigest():
                continue
            total += len(data)
            if total > MAX_COMMIT_BYTES:
                raise ServiceError(
                    f"{self.name}: the call wrote more than {MAX_COMMIT_BYTES >> 20} MiB to "
                    f"{self.dataset}, the most one call may commit",
                    resource=self.name,
                )
            put[relative] = data
        return put, sorted(self.deleted - put.keys())

    def discard(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)


class LockKeeper:
    """Renews the writer locks this process holds, from one thread that lives as long as the
    process (a thread per call cost more than the rest of its writes' bookkeeping)."""

    def __init__(self, redis: Any) -> None:
        self.redis = redis
        self.take = redis.register_script(p.TAKE_WRITER_SCRIPT)
        self._keep = redis.register_script(p.KEEP_WRITER_SCRIPT)
        self._held: dict[str, str] = {}  # dataset -> call id
        self._guard = threading.Lock()
        self._thread: threading.Thread | None = None

    def hold(self, dataset: str, call_id: str) -> None:
        with self._guard:
            self._held[dataset] = call_id
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, daemon=True, name="brass-locks")
                self._thread.start()

    def forget(self, dataset: str) -> None:
        with self._guard:
            self._held.pop(dataset, None)

    def release(self, dataset: str, call_id: str) -> None:
        self.forget(dataset)
        try:
            self._keep(keys=[p.writer_lock_key(dataset)], args=[call_id, 0])
        except Exception as exc:  # it expires by itself
            log.warning("releasing the writer lock of %s: %s", dataset, exc)

    def _run(self) -> None:
        while True:
            time.sleep(p.WRITER_LOCK_MS / 3000)
            with self._guard:
                held = list(self._held.items())
            for dataset, call_id in held:
                try:
                    self._keep(keys=[p.writer_lock_key(dataset)], args=[call_id, p.WRITER_LOCK_MS])
                except Exception as exc:  # Valkey away: the commit will say if it was lost
                    log.warning("renewing the writer lock of %s: %s", dataset, exc)


class Writes:
    """The writable bindings of one call: locks, working copies, commits."""

    def __init__(
        self,
        keeper: LockKeeper,
        worker_id: str,
        call_id: str,
        mounts: Mapping[str, Mapping[str, str]],
        meta: dict[str, Any],
    ) -> None:
        self.keeper = keeper
        self.redis = keeper.redis
        self.worker_id = worker_id
        self.call_id = call_id
        #: resource -> (dataset, its ``versions/`` folder)
        self.targets = {
            resource: (m["dataset"], Path(m["path"]))
            for resource, m in mounts.items()
            if m.get("mode") == "rw"
        }
        self.meta = meta
        self.copies: dict[str, WorkingCopy] = {}
        self._held: list[str] = []
        self.deadline_ms = 0

    def begin(self, deadline_ms: int) -> dict[str, WorkingCopy]:
        """Take every writer lock (in name order: two calls writing the same two datasets
        cannot wait on each other) and open a working copy of each dataset's newest
        version. ``DeadlineExceeded`` if a lock stays taken until the deadline."""
        self.deadline_ms = deadline_ms
        for resource, (dataset, versions) in sorted(self.targets.items(), key=lambda t: t[1][0]):
            latest = self._lock(resource, dataset, deadline_ms)
            self.copies[resource] = WorkingCopy(resource, versions, latest, dataset)
        return self.copies

    def _lock(self, resource: str, dataset: str, deadline_ms: int) -> int:
        """Take ``dataset``'s writer lock; returns its newest version then."""
        pause = _LOCK_PAUSE_FIRST_S
        keys = [p.writer_lock_key(dataset)]
        while not self.keeper.take(keys=keys, args=[self.call_id, p.WRITER_LOCK_MS]):
            if core.now_ms() + pause * 1000 >= deadline_ms:
                raise DeadlineExceeded(
                    f"{resource!r}: another call kept writing {dataset} until this call's deadline",
                    resource=resource,
                    dataset=dataset,
                )
            time.sleep(pause)
            pause = min(pause * 2, _LOCK_PAUSE_LAST_S)
        self._held.append(dataset)
        self.keeper.hold(dataset, self.call_id)
        return int(self.redis.hget(p.dataset_key(dataset), "latest") or 0)

    def commit(self) -> dict[str, str]:
        """Send each working copy's changes to be committed and wait for the versions they
        became: resource -> ``name@version`` (unchanged copies: their base, if any)."""
        versions = {}
        for resource, copy in self.copies.items():
            put, delete = copy.changes()
            if not put and not delete:
                if copy.base:
                    versions[resource] = f"{copy.dataset}@{copy.base}"
                continue
            version = self._commit(resource, copy, put, delete)
            self._held.remove(copy.dataset)  # released by the gateway, the files in place
            self.keeper.forget(copy.dataset)
            versions[resource] = f"{copy.dataset}@{version}"
        return versions

    def _commit(
        self, resource: str, copy: WorkingCopy, put: dict[str, bytes], delete: builtins.list[str]
    ) -> int:
        # Not past the call's deadline: its supervisor stops it then, and a commit applied
        # after that would be the work of a call its caller was told failed.
        deadline_ms = min(core.now_ms() + int(p.COMMIT_WAIT_S * 1000), self.deadline_ms)
        wait_s = max(0.0, (deadline_ms - core.now_ms()) / 1000)
        request = p.CommitRequest(
            call_id=self.call_id,
            resource=resource,
            dataset=copy.dataset,
            base=copy.base,
            put=put,
            delete=delete,
            deadline_ms=deadline_ms,
            worker=self.worker_id,
            meta=self.meta,
        )
        reply_key = p.commit_reply_key(self.call_id)
        self.redis.xadd(
            p.COMMITS_STREAM,
            {p.ENTRY_FIELD: request.pack()},
            maxlen=p.COMMITS_MAXLEN,
            approximate=True,
        )
        # In short waits: the client's socket timeout (redis-py's default 5 s) is shorter
        # than a commit another gateway claims from a dead one may take.
        until = time.monotonic() + wait_s + 5
        while (popped := self.redis.blpop([reply_key], timeout=_OUTCOME_POLL_S)) is None:
            if time.monotonic() > until:
                break
        if popped is None:
            raise ServiceError(
                f"{resource!r}: no gateway confirmed the commit to {copy.dataset} within "
                f"{wait_s:.0f} s (is one running?); look for call {self.call_id} in the "
                "dataset's versions before calling again",
                resource=resource,
                dataset=copy.dataset,
            )
        outcome = p.CommitOutcome.unpack(popped[1])
        if not outcome.ok:
            raise error_from_dict(outcome.error or {})
        return outcome.version

    def end(self) -> None:
        """Release the locks still held (a failed or unchanged call's), drop the copies."""
        for dataset in self._held:
            self.keeper.release(dataset, self.call_id)
        self._held.clear()
        for copy in self.copies.values():
            copy.discard()
