"""HTTP routes of the dataset store."""

from __future__ import annotations

import os
from typing import IO, Any

import tornado.web

from brass.errors import DatasetNotFound, InputError, PayloadTooLarge
from brass_server.handlers import BaseHandler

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
        body = self.decode_body(self.request.body)
        kind = body.get("kind", "binary") if isinstance(body, dict) else "binary"
        info, created = await self.gateway.datasets.create(name, str(kind))
        self.send({**info, "created": created}, 201 if created else 200)


def _version_arg(handler: BaseHandler) -> int | None:
    text = handler.get_query_argument("version", None)
    if text is None or text == "draft":
        return None
    if not text.isdigit() or int(text) < 1:
        raise InputError("version", f"a version is a positive integer or 'draft', not {text!r}")
    return int(text)


class FilesHandler(BaseHandler):
    async def get(self, name: str) -> None:
        files = await self.gateway.datasets.list_files(name, _version_arg(self))
        self.send({"name": name, "version": _version_arg(self), "files": files})


@tornado.web.stream_request_body
class FileHandler(BaseHandler):
    """``PUT`` uploads into the draft (streamed to disk); ``GET`` downloads."""

    _upload: IO[bytes] | None = None

    async def prepare(self) -> None:
        if self.request.method != "PUT":
            return
        limit = self.gateway.settings.max_upload_bytes
        length = self.request.headers.get("Content-Length")
        if length and length.isdigit() and int(length) > limit:
            raise PayloadTooLarge(f"the file is {length} bytes; the limit is {limit}")
        connection: Any = self.request.connection
        connection.set_max_body_size(limit)
        name = self.path_kwargs["name"]
        await self.gateway.datasets.info(name)  # 404 before reading a large body
        self._upload = self.gateway.datasets.new_upload(name)
        self._size = 0

    def data_received(self, chunk: bytes) -> None:
        if self._upload is not None:
            self._size += len(chunk)
            self._upload.write(chunk)

    def on_finish(self) -> None:
        self._discard()

    def on_connection_close(self) -> None:
        self._discard()

    def _discard(self) -> None:
        if self._upload is not None:
            self._upload.close()
            if os.path.exists(self._upload.name):
                os.unlink(self._upload.name)
            self._upload = None

    async def put(self, name: str, path: str) -> None:
        assert self._upload is not None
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


class VersionHandler(BaseHandler):
    async def get(self, name: str, version: str) -> None:
        info = await self.gateway.datasets.info(name)
        for described in info["versions"]:
            if described["version"] == int(version):
                files = await self.gateway.datasets.list_files(name, int(version))
                self.send({"name": name, **described, "files": files})
                return
        raise DatasetNotFound(f"dataset {name} has no version {version}", dataset=name)


def routes(gateway: Any) -> list[Any]:
    name = r"(?P<name>[^/@]+/[^/@]+)"
    kw = {"gateway": gateway}
    return [
        (r"/datasets/?", DatasetsHandler, kw),
        (rf"/datasets/{name}/?", DatasetHandler, kw),
        (rf"/datasets/{name}/files/?", FilesHandler, kw),
        (rf"/datasets/{name}/files/(?P<path>.+)", FileHandler, kw),
        (rf"/datasets/{name}/versions/?", VersionsHandler, kw),
        (rf"/datasets/{name}/versions/(?P<version>[0-9]+)", VersionHandler, kw),
    ]
