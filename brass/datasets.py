"""Where dataset versions live on disk: shared by the store, the orchestrator and workers.

Under ``<data_dir>/datasets/<ns>/<name>/``: ``draft/`` holds uploaded files, and
``versions/<N>/`` is the immutable tree of version N (hard links to content-addressed blobs in
``<data_dir>/blobs/``), with its manifest beside it as ``versions/<N>.json``.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

from brass.errors import InputError

__all__ = ["blob_dir", "clean_path", "dataset_dir", "draft_dir", "version_dir", "version_manifest"]


def dataset_dir(data_dir: Path, name: str) -> Path:
    return Path(data_dir) / "datasets" / name


def draft_dir(data_dir: Path, name: str) -> Path:
    return dataset_dir(data_dir, name) / "draft"


def version_dir(data_dir: Path, name: str, version: int) -> Path:
    return dataset_dir(data_dir, name) / "versions" / str(version)


def version_manifest(data_dir: Path, name: str, version: int) -> Path:
    return dataset_dir(data_dir, name) / "versions" / f"{version}.json"


def blob_dir(data_dir: Path) -> Path:
    return Path(data_dir) / "blobs"


def clean_path(path: str) -> str:
    """A file path inside a dataset, normalised to ``a/b/c`` (no leading slash, no ``..``)."""
    parts = [part for part in PurePosixPath("/" + path).parts[1:] if part not in ("", ".")]
    if not parts or ".." in parts or any(part.startswith(".brass") for part in parts):
        raise InputError("path", f"{path!r} is not a valid file path in a dataset")
    return "/".join(parts)
