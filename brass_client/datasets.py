"""The dataset client: ``brass.connect_to_dataset('robots/PR2')``."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any, Literal

from brass.datasets import clean_path
from brass.errors import DatasetNotFound
from brass.names import check_name
from brass_client.transport import HTTPTransport

__all__ = ["DatasetClient"]

#: A dataset version as the client names it: a number, ``"latest"`` or ``"draft"``.
Version = int | Literal["latest", "draft"]


class DatasetClient:
    """Files of one dataset: upload into its draft, snapshot versions, download, list, fork
    into a new dataset, diff two versions."""

    def __init__(self, name: str, transport: HTTPTransport) -> None:
        self.name = check_name(name, "dataset")
        self._http = transport
        self._base = f"/datasets/{self.name}"

    def create(self, kind: str = "binary") -> dict[str, Any]:
        """Create the dataset if it does not exist (idempotent)."""
        return self._http.request("POST", self._base, json={"kind": kind})

    def info(self) -> dict[str, Any]:
        return self._http.get(self._base)

    def put(self, path: str, data: bytes | str | Path | IO[bytes]) -> dict[str, Any]:
        """Upload ``data`` (bytes, an open binary file, or a local file path) to ``path``."""
        url = f"{self._base}/files/{clean_path(path)}"
        if isinstance(data, (str, Path)):
            with open(data, "rb") as f:
                return self._http.request("PUT", url, content=f)
        if isinstance(data, (bytes, bytearray)):
            return self._http.request("PUT", url, content=bytes(data))
        return self._http.request("PUT", url, content=data.read())

    def get(self, path: str, version: Version = "latest") -> bytes:
        """The bytes of ``path`` in the newest version (``version``: a number, or
        ``"draft"`` for what is uploaded but not yet published)."""
        params = self._version_params(version)
        return self._http.get_bytes(f"{self._base}/files/{clean_path(path)}", **params)

    def list(self, version: Version = "latest") -> list[dict[str, Any]]:
        """Files of the newest version (or of ``version``, or ``"draft"``):
        ``[{"path": "/model", "bytes": ...}]``."""
        return self._http.get(f"{self._base}/files", **self._version_params(version))["files"]

    def _version_params(self, version: Version) -> dict[str, str]:
        if version == "latest":
            latest = self.info()["latest"]
            if not latest:
                raise DatasetNotFound(
                    f"dataset {self.name} has no version yet: read the draft with "
                    "version='draft', or publish one (create_version)",
                    dataset=self.name,
                )
            version = latest
        if version != "draft" and not (isinstance(version, int) and version >= 1):
            raise ValueError(f"version must be a number, 'latest' or 'draft', not {version!r}")
        return {"version": str(version)}

    def delete(self, path: str) -> None:
        self._http.request("DELETE", f"{self._base}/files/{clean_path(path)}")

    def create_version(self) -> dict[str, Any]:
        """Snapshot the draft as a new immutable version (an unchanged draft returns the
        newest version, with ``created: False``)."""
        return self._http.request("POST", f"{self._base}/versions")

    def fork(self, into: str, version: int | None = None) -> DatasetClient:
        """A new dataset ``into`` (another namespace, say) whose version 1 is this dataset's
        newest version (or ``version``); files are shared, not copied. Returns its client."""
        source = self.name if version is None else f"{self.name}@{int(version)}"
        target = DatasetClient(into, self._http)
        self._http.request("POST", f"{target._base}/fork", json={"from": source})
        return target

    def diff(self, old: int | str, new: int | str | None = None) -> dict[str, Any]:
        """Files added, removed and changed from version ``old`` to ``new`` (the newest if
        None). Either may be another dataset's ``"ns/name@v"``: a fork against its origin.
        ``{"from", "to", "added", "removed", "changed", "unchanged"}``."""
        params = {"from": str(old)} | ({} if new is None else {"to": str(new)})
        return self._http.get(f"{self._base}/diff", **params)

    def publish(self, files: Mapping[str, bytes | str | Path], if_missing: bool = False) -> str:
        """Create the dataset, upload ``files`` (dataset path -> bytes or local file) and
        snapshot a version; with ``if_missing``, do nothing if it already has a version.
        Returns a one-line account, for recipes to print."""
        if if_missing:
            try:
                if self.info()["latest"]:
                    return f"{self.name}: exists"
            except DatasetNotFound:
                pass
        self.create()
        for path, source in files.items():
            self.put(path, source)
        version = self.create_version()
        state = "created" if version["created"] else "unchanged"
        return f"{self.name}@{version['version']}: {state}, {version['files']} files"

    def __repr__(self) -> str:
        return f"<brass dataset {self.name} at {self._http.base_url}>"
