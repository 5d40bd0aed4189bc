"""The dataset store: files on disk, metadata in Redis.

Files are uploaded into a dataset's draft. ``create_version`` snapshots the draft: each file is
stored once as a content-addressed, read-only blob, version N is a tree of hard links to the
blobs with a manifest beside it, and Redis records the version. A snapshot identical to the
newest version returns that version instead of making a new one. Versions never change.

A call that writes a writable resource gets its changes committed by ``commit_call``: the next
version, made from the call's base version and its changes, with the call in its summary.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path, PurePosixPath
from typing import IO, Any

import redis.asyncio as aioredis

from brass import protocol as p
from brass.core import (
    DATASET_HEAD_FIELDS,
    DatasetEntry,
    bound_version,
    dataset_head,
    decode_dataset_hash,
    diff_manifests,
    now_ms,
)
from brass.datasets import (
    blob_dir,
    clean_path,
    dataset_dir,
    draft_dir,
    version_dir,
    version_manifest,
    versions_dir,
    writable_ref,
)
from brass.errors import Conflict, DatasetNotFound, FileNotFound, Forbidden, InputError
from brass.keys import Principal
from brass.names import check_name, parse_ref
from brass.service import RESOURCE_KINDS
from brass.spec import ServiceSpec

__all__ = ["DatasetStore"]

_CHUNK = 1 << 20


def _sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


class DatasetStore:
    def __init__(self, data_dir: Path, redis: aioredis.Redis) -> None:
        self.data_dir = Path(data_dir)
        self.redis: Any = redis  # redis-py's reply types are unions of every shape
        self._version_script = redis.register_script(p.DATASET_VERSION_SCRIPT)
        self._commit_script = redis.register_script(p.DATASET_COMMIT_SCRIPT)
        self._keep_writer = redis.register_script(p.KEEP_WRITER_SCRIPT)
        self._locks: dict[str, asyncio.Lock] = {}
        # Calls resolve bindings from the newest version of each dataset, without Redis;
        # dropped on announcements.
        self._latest: dict[str, int | None] = {}

    def forget(self, name: str | None = None) -> None:
        """Drop what is cached about ``name`` (about every dataset if None)."""
        if name is None:
            self._latest.clear()
        else:
            self._latest.pop(name, None)

    async def _entry(self, name: str) -> DatasetEntry:
        """The whole dataset hash, version summaries and all (to describe it)."""
        check_name(name, "dataset")
        return decode_dataset_hash(name, await self.redis.hgetall(p.dataset_key(name)))

    async def _newest(self, name: str, refresh: bool = False) -> int | None:
        """The dataset's newest version (None: none yet), cached for calls."""
        if refresh or name not in self._latest:
            check_name(name, "dataset")
            values = await self.redis.hmget(p.dataset_key(name), DATASET_HEAD_FIELDS)
            self._latest[name] = dataset_head(name, values)
        return self._latest[name]

    async def _announce(self, name: str) -> None:
        self.forget(name)
        await self.redis.publish(p.REGISTRY_CHANNEL, p.announcement("dataset", name))

    # --- metadata -----------------------------------------------------------------------

    async def create(self, name: str, kind: str = "binary") -> tuple[dict[str, Any], bool]:
        check_name(name, "name")
        if kind not in RESOURCE_KINDS:
            raise InputError("kind", f"must be one of {', '.join(RESOURCE_KINDS)}, not {kind!r}")
        created = await self.redis.hsetnx(p.dataset_key(name), "kind", kind)
        if created:
            await self.redis.hset(p.dataset_key(name), "created_ms", now_ms())
            await self.redis.sadd(p.DATASETS_KEY, name)
            draft_dir(self.data_dir, name).mkdir(parents=True, exist_ok=True)
        info = await self.info(name)
        if info["kind"] != kind:
            raise Conflict(f"dataset {name} exists with kind {info['kind']!r}", dataset=name)
        return info, bool(created)

    async def info(self, name: str) -> dict[str, Any]:
        return (await self._entry(name)).describe()

    async def names(self) -> list[str]:
        return sorted(n.decode() for n in await self.redis.smembers(p.DATASETS_KEY))

    async def resolve(self, ref: str, field: str) -> str:
        """``robots/PR2`` or ``robots/PR2@3`` -> the ``name@version`` a call binds."""
        name, version = parse_ref(ref, field)
        latest = await self._newest(name)
        if version is not None and version > (latest or 0):
            # A version made a moment ago may not have reached this cache yet.
            latest = await self._newest(name, refresh=True)
        return bound_version(name, latest, version)

    async def resolve_bindings(
        self,
        spec: ServiceSpec,
        given: Mapping[str, str],
        principal: Principal,
        field_of: Callable[[str], str] = str,
    ) -> dict[str, str]:
        """A call's bindings (resource -> ``ns/name[@v]``) as its envelope carries them: a
        read-only resource's bound to a version (the newest where none is named), a
        writable one's to its dataset (``name@rw``), if the caller may write it."""
        if not given:  # most calls: nothing to resolve
            return {}
        modes = {r["name"]: r.get("mode", "r") for r in spec.data_resources}
        bound: dict[str, str] = {}
        writers: dict[str, str] = {}
        for resource, ref in given.items():
            field = field_of(resource)
            if modes.get(resource) != "rw":
                bound[resource] = await self.resolve(ref, field)
                continue
            name, version = parse_ref(ref, field)
            if version is not None:
                raise InputError(
                    field,
                    f"{resource!r} is writable: it works on the newest version of {name} and "
                    f"its changes become the next; bind {name}, without @{version}",
                )
            if not (principal.can("datasets:write") and principal.owns(name.partition("/")[0])):
                raise Forbidden(
                    f"{resource!r} writes to {name}: that needs a key with the scope "
                    f"'datasets:write' that owns the namespace {name.partition('/')[0]!r}",
                    field=field,
                    dataset=name,
                )
            if name in writers:
                raise InputError(
                    field, f"{name} is bound to the writable {writers[name]!r} already"
                )
            await self._newest(name)  # it must exist (a first version it may make itself)
            writers[name] = resource
            bound[resource] = writable_ref(name)
        return bound

    # --- files ----------------------------------------------------------------------------

    def _root(self, name: str, version: int | None) -> Path:
        return (
            draft_dir(self.data_dir, name)
            if version is None
            else version_dir(self.data_dir, name, version)
        )

    async def _require_version(self, name: str, version: int | None) -> None:
        info = await self.info(name)
        if version is not None and version not in {v["version"] for v in info["versions"]}:
            raise DatasetNotFound(f"dataset {name} has no version {version}", dataset=name)

    def new_upload(self, name: str) -> IO[bytes]:
        """A temporary file in the draft's folder, to stream an upload into."""
        folder = draft_dir(self.data_dir, name)
        folder.mkdir(parents=True, exist_ok=True)
        return tempfile.NamedTemporaryFile(dir=folder, prefix=".brass-upload-", delete=False)

    async def commit_upload(self, name: str, path: str, upload: IO[bytes]) -> dict[str, Any]:
        """Move a finished upload to ``path`` in the draft (atomically replacing any file)."""
        await self.info(name)
        draft = draft_dir(self.data_dir, name)
        target = draft / clean_path(path)
        upload.close()
        if target.is_dir():
            os.unlink(upload.name)
            raise Conflict(f"{path!r} is a folder in dataset {name}", path=path)
        for parent in target.relative_to(draft).parents:
            if parent.parts and (draft / parent).is_file():
                os.unlink(upload.name)
                raise Conflict(
                    f"{'/' + parent.as_posix()!r} is a file in dataset {name}: it cannot "
                    f"hold {path!r}",
                    path=path,
                )
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(upload.name, target)
        return {"path": "/" + clean_path(path), "bytes": target.stat().st_size}

    async def file_path(self, name: str, path: str, version: int | None) -> Path:
        await self._require_version(name, version)
        full = self._root(name, version) / clean_path(path)
        if not full.is_file():  # also a path "under" a file (ENOTDIR)
            where = "the draft" if version is None else f"version {version}"
            raise FileNotFound(f"dataset {name} has no file {path!r} in {where}", path=path)
        return full

    async def delete_file(self, name: str, path: str) -> None:
        full = await self.file_path(name, path, None)
        full.unlink()

    async def list_files(self, name: str, version: int | None) -> list[dict[str, Any]]:
        await self._require_version(name, version)
        if version is not None:
            manifest = json.loads(version_manifest(self.data_dir, name, version).read_text())
            return [{"path": "/" + k, **v} for k, v in sorted(manifest["files"].items())]
        root = self._root(name, None)
        return await asyncio.to_thread(_walk, root)

    # --- fork and diff ---------------------------------------------------------------------

    async def _version_of(self, ref: str, field: str) -> tuple[str, int]:
        """``ns/name[@v]`` -> the dataset and the version it means (the newest if none)."""
        name, version = parse_ref(ref, field)
        bound = bound_version(name, await self._newest(name, refresh=True), version)
        return name, int(bound.rpartition("@")[2])

    def _manifest(self, name: str, version: int) -> dict[str, dict[str, Any]]:
        files: dict[str, dict[str, Any]] = json.loads(
            version_manifest(self.data_dir, name, version).read_text()
        )["files"]
        return files

    async def fork(self, name: str, source: str) -> dict[str, Any]:
        """A new dataset ``name`` whose version 1 is ``source`` (``ns/name[@v]``): its files
        shared (hard links to the same blobs), its origin recorded (``forked_from``)."""
        check_name(name, "name")
        origin, version = await self._version_of(source, "from")
        kind = (await self._entry(origin)).kind
        key = p.dataset_key(name)
        if not await self.redis.hsetnx(key, "kind", kind):
            raise Conflict(
                f"dataset {name} exists already: fork into a new name", dataset=name, field="name"
            )
        forked_from = f"{origin}@{version}"
        try:
            await self.redis.hset(key, mapping={"created_ms": now_ms(), "forked_from": forked_from})
            await self.redis.sadd(p.DATASETS_KEY, name)
            await asyncio.to_thread(self._link_into_draft, origin, version, name)
            self.forget(name)
            described = await self.create_version(name)
        except BaseException:  # no half-made fork left behind
            await self.redis.delete(key)
            await self.redis.srem(p.DATASETS_KEY, name)
            shutil.rmtree(dataset_dir(self.data_dir, name), ignore_errors=True)
            self.forget(name)
            raise
        return {**described, "forked_from": forked_from}

    def _link_into_draft(self, origin: str, version: int, name: str) -> None:
        draft = draft_dir(self.data_dir, name)
        draft.mkdir(parents=True, exist_ok=True)
        source = version_dir(self.data_dir, origin, version)
        for relative in self._manifest(origin, version):
            target = draft / relative
            target.parent.mkdir(parents=True, exist_ok=True)
            os.link(source / relative, target)

    async def diff(self, old: str, new: str) -> dict[str, Any]:
        """Files added, removed and changed from version ``old`` to ``new`` (each
        ``ns/name[@v]``: two versions of one dataset, or a fork and its origin)."""
        old_name, old_version = await self._version_of(old, "from")
        new_name, new_version = await self._version_of(new, "to")
        listing = await asyncio.to_thread(
            lambda: (self._manifest(old_name, old_version), self._manifest(new_name, new_version))
        )
        return {
            "from": f"{old_name}@{old_version}",
            "to": f"{new_name}@{new_version}",
            **diff_manifests(*listing),
        }

    # --- versions -------------------------------------------------------------------------

    async def create_version(self, name: str) -> dict[str, Any]:
        """Snapshot the draft as the next immutable version (or return an identical one)."""
        await self.info(name)
        lock = self._locks.setdefault(name, asyncio.Lock())
        async with lock:
            staging, manifest = await asyncio.to_thread(self._snapshot, name)
            summary = {
                "files": len(manifest["files"]),
                "bytes": sum(f["bytes"] for f in manifest["files"].values()),
                "digest": manifest["digest"],
                "created_ms": now_ms(),
            }
            version, created = await self._version_script(
                keys=[p.dataset_key(name)], args=[json.dumps(summary), manifest["digest"]]
            )
            version, created = int(version), bool(created)
            if created:
                await asyncio.to_thread(self._publish, name, version, staging, manifest)
                await self._announce(name)
            else:
                await asyncio.to_thread(shutil.rmtree, staging)
        info = await self.info(name)
        described = next(v for v in info["versions"] if v["version"] == version)
        return {"name": name, **described, "created": created}

    async def commit_call(self, request: p.CommitRequest) -> tuple[int, bool]:
        """Make a call's changes to a writable resource the dataset's next version (see
        ``protocol.DATASET_COMMIT_SCRIPT``); returns ``(version, created)``. ``Conflict``
        if the call no longer holds the writer lock or the dataset moved past its base."""
        name = request.dataset
        # (No look at the dataset's versions first: the script adds one only on top of
        # ``base`` as the newest, and ``_apply`` reads the base's files from disk.)
        staging, manifest = await asyncio.to_thread(self._apply, request)
        summary = {
            "files": len(manifest["files"]),
            "bytes": sum(f["bytes"] for f in manifest["files"].values()),
            "digest": manifest["digest"],
            "created_ms": now_ms(),
            "base": request.base,
            **request.meta,
            "call": request.call_id,
        }
        try:
            version, outcome = await self._commit_script(
                keys=[
                    p.dataset_key(name),
                    p.writer_lock_key(name),
                    p.committed_key(name, request.call_id),
                ],
                args=[
                    request.call_id,
                    request.base,
                    json.dumps(summary),
                    manifest["digest"],
                    p.COMMITTED_TTL_S,
                ],
            )
            version = int(version)
            if version and int(outcome) == 1:
                await asyncio.to_thread(self._publish, name, version, staging, manifest)
                await self._announce(name)
        finally:
            if staging.exists():
                await asyncio.to_thread(shutil.rmtree, staging)
        if version:  # made now, or before (a redelivered call): the files are in place
            await self._keep_writer(keys=[p.writer_lock_key(name)], args=[request.call_id, 0])
            return version, int(outcome) == 1
        if outcome == b"lock":
            raise Conflict(
                f"the call lost its hold on dataset {name} (its worker stopped renewing the "
                "writer lock): its changes were not committed",
                dataset=name,
            )
        latest = int(await self.redis.hget(p.dataset_key(name), "latest") or 0)
        raise Conflict(
            f"dataset {name} moved from version {request.base} to {latest} while the call "
            "ran (a version was published outside calls): its changes were not committed; "
            "call again",
            dataset=name,
        )

    def _apply(self, request: p.CommitRequest) -> tuple[Path, dict[str, Any]]:
        """A staging tree of version ``base`` with the call's changes, and its manifest."""
        name, base = request.dataset, request.base
        put = {clean_path(path): data for path, data in request.put.items()}
        gone = {clean_path(path) for path in request.delete}
        kept = {
            relative: described
            for relative, described in (self._manifest(name, base) if base else {}).items()
            if relative not in put and relative not in gone
        }
        paths = kept.keys() | put.keys()
        for relative in paths:  # a file where a folder must be: refused, as in uploads
            for parent in PurePosixPath(relative).parents:
                if str(parent) in paths:
                    raise Conflict(
                        f"{'/' + str(parent)!r} is a file in dataset {name}: it cannot hold "
                        f"{'/' + relative!r}",
                        dataset=name,
                        path="/" + relative,
                    )
        staging = self._staging(name)
        try:
            source = version_dir(self.data_dir, name, base)
            for relative in kept:
                self._place(staging, relative, source / relative)
            files = dict(kept)
            for relative, data in put.items():
                digest = self._keep(
                    hashlib.sha256(data).hexdigest(),
                    lambda partial, d=data: partial.write_bytes(d),
                )
                self._place(staging, relative, self._blob_path(digest))
                files[relative] = {"sha256": digest, "bytes": len(data)}
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        return staging, self._manifest_of(files)

    def _staging(self, name: str) -> Path:
        versions = versions_dir(self.data_dir, name)
        versions.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(dir=versions, prefix=".staging-"))

    def _blob_path(self, digest: str) -> Path:
        return blob_dir(self.data_dir) / digest[:2] / digest

    def _keep(self, digest: str, write: Any) -> str:
        """Store content once, read-only, under its SHA-256 ``digest``: ``write(partial)``
        writes it where no blob has it yet. Returns the digest."""
        blob = self._blob_path(digest)
        if not blob.exists():
            blob.parent.mkdir(parents=True, exist_ok=True)
            partial = blob.with_suffix(f".partial-{os.getpid()}")
            write(partial)
            partial.chmod(stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH)
            os.replace(partial, blob)
        return digest

    @staticmethod
    def _place(staging: Path, relative: str, blob: Path) -> None:
        target = staging / relative
        target.parent.mkdir(parents=True, exist_ok=True)
        os.link(blob, target)

    @staticmethod
    def _manifest_of(files: dict[str, dict[str, Any]]) -> dict[str, Any]:
        listing = json.dumps(files, sort_keys=True).encode()
        return {"files": files, "digest": hashlib.sha256(listing).hexdigest()}

    def _snapshot(self, name: str) -> tuple[Path, dict[str, Any]]:
        staging = self._staging(name)
        files: dict[str, dict[str, Any]] = {}
        draft = draft_dir(self.data_dir, name)
        for source in sorted(draft.rglob("*")):
            relative = source.relative_to(draft).as_posix()
            if not source.is_file() or source.name.startswith(".brass-upload-"):
                continue
            digest = self._keep(
                _sha256_file(source), lambda partial, s=source: shutil.copyfile(s, partial)
            )
            blob = self._blob_path(digest)
            self._place(staging, relative, blob)
            files[relative] = {"sha256": digest, "bytes": blob.stat().st_size}
        return staging, self._manifest_of(files)

    def _publish(self, name: str, version: int, staging: Path, manifest: dict[str, Any]) -> None:
        final = version_dir(self.data_dir, name, version)
        version_manifest(self.data_dir, name, version).write_text(json.dumps(manifest, indent=1))
        for folder in [staging, *(d for d in staging.rglob("*") if d.is_dir())]:
            folder.chmod(0o555)
        os.replace(staging, final)


def _walk(root: Path) -> list[dict[str, Any]]:
    if not root.is_dir():
        return []
    return [
        {"path": "/" + f.relative_to(root).as_posix(), "bytes": f.stat().st_size}
        for f in sorted(root.rglob("*"))
        if f.is_file() and not f.name.startswith(".brass-upload-")
    ]
