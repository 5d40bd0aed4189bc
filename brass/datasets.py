"""Where dataset versions live on disk: shared by the store, the orchestrator and workers.

Under ``<data_dir>/datasets/<ns>/<name>/``: ``draft/`` holds uploaded files, and
``versions/<N>/`` is the immutable tree of version N (hard links to content-addressed blobs in
``<data_dir>/blobs/``), with its manifest beside it as ``versions/<N>.json``.

A binding of a *writable* data resource (``mode="rw"``) names no version: the call works on the
newest one there is when it runs, and its changes become the next. Such a binding is written
``<ns>/<name>@rw`` in envelopes and queue names (``writable_ref``, ``split_binding``), and its
worker sees the dataset's whole ``versions/`` folder.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath

from brass.errors import InputError
from brass.names import check_name, parse_ref
from brass.protocol import WRITABLE_SUFFIX

__all__ = [
    "WRITABLE",
    "blob_dir",
    "clean_path",
    "dataset_dir",
    "draft_dir",
    "split_binding",
    "version_dir",
    "version_manifest",
    "versions_dir",
    "writable_ref",
]

#: What a writable binding carries where a version would be.
WRITABLE = WRITABLE_SUFFIX.lstrip("@")


def dataset_dir(data_dir: Path, name: str) -> Path:
    return Path(data_dir) / "datasets" / name


def draft_dir(data_dir: Path, name: str) -> Path:
    return dataset_dir(data_dir, name) / "draft"


def versions_dir(data_dir: Path, name: str) -> Path:
    return dataset_dir(data_dir, name) / "versions"


def version_dir(data_dir: Path, name: str, version: int) -> Path:
    return versions_dir(data_dir, name) / str(version)


def version_manifest(data_dir: Path, name: str, version: int) -> Path:
    return dataset_dir(data_dir, name) / "versions" / f"{version}.json"


def blob_dir(data_dir: Path) -> Path:
    return Path(data_dir) / "blobs"


def writable_ref(name: str) -> str:
    """The binding of a writable resource to dataset ``name``."""
    return name + WRITABLE_SUFFIX


def split_binding(ref: str, field: str) -> tuple[str, int | None]:
    """A bound ``name@version`` -> ``(name, version)``; a writable ``name@rw`` ->
    ``(name, None)``."""
    if ref.endswith(WRITABLE_SUFFIX):
        name = ref.removesuffix(WRITABLE_SUFFIX)
        check_name(name, field)
        return name, None
    name, version = parse_ref(ref, field)
    if version is None:
        raise InputError(field, f"binding {ref!r} must name a dataset version")
    return name, version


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
