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


#: Longest name of one folder or file in a dataset path, and of a whole path, in UTF-8 bytes
#: (what common file systems take).
MAX_PATH_PART_BYTES = 255
MAX_PATH_BYTES = 1024


def clean_path(path: str) -> str:
    """A file path inside a dataset, normalised to ``a/b/c`` (no leading slash, no ``..``, no
    control characters, names the file system can hold)."""
    shown = path if len(path) <= 80 else path[:80] + "..."
    if any(ord(c) < 32 or ord(c) == 127 for c in path):
        raise InputError("path", f"{shown!r} holds a control character (NUL, newline ...)")
    try:
        encoded = path.encode()
    except UnicodeEncodeError:
        raise InputError("path", f"{shown!r} is not valid Unicode") from None
    parts = [part for part in PurePosixPath("/" + path).parts[1:] if part not in ("", ".")]
    if not parts or ".." in parts or any(part.startswith(".brass") for part in parts):
        raise InputError("path", f"{shown!r} is not a valid file path in a dataset")
    if len(encoded) > MAX_PATH_BYTES or any(
        len(part.encode()) > MAX_PATH_PART_BYTES for part in parts
    ):
        raise InputError(
            "path",
            f"{shown!r} is too long: at most {MAX_PATH_PART_BYTES} bytes per name and "
            f"{MAX_PATH_BYTES} in all",
        )
    return "/".join(parts)
