"""HTTP routes of the dataset store."""

from __future__ import annotations

import os
from typing import IO, Any

from brass.errors import Conflict, DatasetNotFound, InputError
from brass.names import is_digits
from brass_server.gateway import Gateway
from brass_server.handlers import BaseHandler
from brass_server.middleware import Route, namespace_in_name

_READ_CHUNK = 1 << 20


class DatasetsHandler(BaseHandler):
    async def get(self) -> None:
        store = self.gateway.datasets
        self.send({"datasets": [await store.info(n) for n in await store.names()]})


class DatasetHandler(BaseHandler):
    async def get(self, name: str) -> None:
        self.send(await self.gateway.datasets.info(name))

    async def post(self, name: str) -> None:
        """Create a dataset: ``{"kind": "binary"}`` (the default)."""
        body = self.decode_body(self.body)
        kind = body.get("kind", "binary") if isinstance(body, dict) else "binary"
        info, created = await self.gateway.datasets.create(name, str(kind))
        self.send({**info, "created": created}, 201 if created else 200)


def _version_arg(handler: BaseHandler) -> int | None:
    text = handler.get_query_argument("version", None)
    if text is None or text == "draft":
        return None
    if not is_digits(text) or int(text) < 1:
        raise InputError("version", f"a version is a positive integer or 'draft', not {text!r}")
    return int(text)


def _no_version(handler: BaseHandler, method: str) -> None:
    """Writes go to the draft; a published version never changes."""
    if _version_arg(handler) is not None:
        raise Conflict(
            f"version {_version_arg(handler)} of a dataset is published and never changes; "
            f"{method} writes to the draft (leave out ?version), then publish a new version",
            field="version",
        )


class FilesHandler(BaseHandler):
    async def get(self, name: str) -> None:
        files = await self.gateway.datasets.list_files(name, _version_arg(self))
        self.send({"name": name, "version": _version_arg(self), "files": files})


class FileHandler(BaseHandler):
    """``PUT`` uploads into the draft (streamed to disk); ``GET`` downloads."""

    negotiated = False

    _upload: IO[bytes] | None = None

    async def prepare(self) -> None:
        await super().prepare()  # the middleware chain: keys and the size limit
        if self.refused is not None:
            return
        if self.request.method in ("PUT", "DELETE"):
            _no_version(self, self.request.method)
        if self.request.method != "PUT":
            return
        name = self.path_kwargs["name"]
        await self.gateway.datasets.info(name)  # 404 before reading a large body
        self._upload = self.gateway.datasets.new_upload(name)

    def data_received(self, chunk: bytes) -> None:
        if self._upload is None:
            return
        self._size += len(chunk)
        if self._size > self.body_limit_bytes:
            self.body_too_large = True
        elif not self.body_too_large:
            self._upload.write(chunk)

    def on_finish(self) -> None:
        self._discard()
        super().on_finish()

    def on_connection_close(self) -> None:
        self._discard()
        super().on_connection_close()

    def _discard(self) -> None:
        if self._upload is not None:
            self._upload.close()
            if os.path.exists(self._upload.name):
                os.unlink(self._upload.name)
            self._upload = None

    async def put(self, name: str, path: str) -> None:
        assert self._upload is not None
        self.check_body_size()
        upload, self._upload = self._upload, None
        try:
            stored = await self.gateway.datasets.commit_upload(name, path, upload)
        finally:
            if os.path.exists(upload.name):
                os.unlink(upload.name)
        self.send({"name": name, **stored}, 201)

    async def get(self, name: str, path: str) -> None:
        full = await self.gateway.datasets.file_path(name, path, _version_arg(self))
        self.set_header("Content-Type", "application/octet-stream")
        self.set_header("Content-Length", str(full.stat().st_size))
        with full.open("rb") as f:
            while chunk := f.read(_READ_CHUNK):
                self.write(chunk)
                await self.flush()
        self.finish()

    async def delete(self, name: str, path: str) -> None:
        await self.gateway.datasets.delete_file(name, path)
        self.send({"name": name, "path": "/" + path.lstrip("/"), "deleted": True})


class VersionsHandler(BaseHandler):
    async def get(self, name: str) -> None:
        info = await self.gateway.datasets.info(name)
        self.send({"name": name, "versions": info["versions"]})

    async def post(self, name: str) -> None:
        described = await self.gateway.datasets.create_version(name)
        self.send(described, 201 if described["created"] else 200)


class ForkHandler(BaseHandler):
    async def post(self, name: str) -> None:
        """Fork: ``{"from": "ns/name[@v]"}`` becomes the new dataset ``name``'s version 1."""
        body = self.decode_body(self.body)
        source = body.get("from") if isinstance(body, dict) else None
        if not isinstance(source, str):
            raise InputError("from", "the dataset to fork, as 'ns/name' or 'ns/name@version'")
        self.send(await self.gateway.datasets.fork(name, source), 201)


class DiffHandler(BaseHandler):
    async def get(self, name: str) -> None:
        """``?from=V&to=W``: files added, removed and changed between two versions; each a
        version of this dataset or another's ``ns/name@v`` (``to``: the newest if left out)."""
        old = self.get_query_argument("from", None)
        if old is None:
            raise InputError("from", "the version to compare from, as a number or ns/name@v")
        new = self.get_query_argument("to", None)
        self.send(await self.gateway.datasets.diff(_ref(name, old), _ref(name, new)))


def _ref(name: str, version: str | None) -> str:
    """A version of ``name`` (``3``), the newest (None), or another dataset's ``ns/name@v``."""
    if version is None:
        return name
    return f"{name}@{version}" if is_digits(version) else version


class VersionHandler(BaseHandler):
    async def get(self, name: str, version: str) -> None:
        info = await self.gateway.datasets.info(name)
        for described in info["versions"]:
            if described["version"] == int(version):
                files = await self.gateway.datasets.list_files(name, int(version))
                self.send({"name": name, **described, "files": files})
                return
        raise DatasetNotFound(f"dataset {name} has no version {version}", dataset=name)


def routes(gateway: Gateway) -> list[Any]:
    name = r"(?P<name>[^/@]+/[^/@]+)"
    write = {"POST": "datasets:write", "PUT": "datasets:write", "DELETE": "datasets:write"}

    def kw(route: str, **needs: Any) -> dict[str, Any]:
        return {"gateway": gateway, "route": Route(route, namespace=namespace_in_name, **needs)}

    upload_limit = gateway.settings.max_upload_bytes
    return [
        (r"/datasets/?", DatasetsHandler, kw("datasets")),
        (rf"/datasets/{name}/?", DatasetHandler, kw("dataset", scopes=write)),
        (rf"/datasets/{name}/files/?", FilesHandler, kw("dataset_files")),
        (
            rf"/datasets/{name}/files/(?P<path>.+)",
            FileHandler,
            kw("dataset_file", scopes=write, max_body_bytes=upload_limit),
        ),
        (rf"/datasets/{name}/versions/?", VersionsHandler, kw("dataset_versions", scopes=write)),
        (rf"/datasets/{name}/versions/(?P<version>[0-9]+)", VersionHandler, kw("dataset_version")),
        (
            rf"/datasets/{name}/fork",
            ForkHandler,
            kw("dataset_fork", scopes={"POST": "datasets:write"}),
        ),
        (rf"/datasets/{name}/diff", DiffHandler, kw("dataset_diff")),
    ]
