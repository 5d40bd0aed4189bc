"""Where dataset versions live on disk: shared by the store, the orchestrator and workers.

Under ``<data_dir>/datasets/<ns>/<name>/``: ``draft/`` holds uploaded files, and
``versions/<N>/`` is the immutable tree of version N (hard links to content-addressed blobs in
``<data_dir>/blobs/``), with its manifest beside it as ``versions/<N>.json``.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["blob_dir", "dataset_dir", "draft_dir", "version_dir", "version_manifest"]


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
