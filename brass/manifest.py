"""A service folder's manifest, ``service.toml``: what the folder is loaded as.

    [service]
    name = "example/Kinematics"   # namespace/Name (required)
    class = "Kinematics"          # the Service subclass (default: the only one in the file)
    file = "service.py"           # default

    [bindings]                    # default datasets of data resources (a call may rebind)
    robot = "robots/PR2"

    [scaling]                     # worker limits set when it is first loaded (brass scale)
    min = 1
    max = 8

    [build]                       # image build arguments (brass images build)
    args = { PIP_INDEX_URL = "https://pypi.org/simple" }

``brass up`` loads every folder of ``services/`` (and of ``--services DIR``) that has one;
``brass load FOLDER`` and ``brass_load_service NAME`` read it too. Errors name the file and the
key, and unknown keys are errors (a misspelt key silently ignored would be worse).
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from brass.errors import InputError
from brass.names import check_name, parse_ref

__all__ = ["MANIFEST", "Manifest", "ManifestError", "find_manifests"]

MANIFEST = "service.toml"

_SECTIONS = {
    "service": {"name", "class", "file"},
    "bindings": None,  # any data resource names
    "scaling": {"min", "max", "target"},
    "build": {"args"},
}


class ManifestError(InputError):
    """A manifest that cannot be used; ``field`` is ``file: section.key``."""


@dataclass(frozen=True)
class Manifest:
    folder: Path
    name: str
    file: str = "service.py"
    class_name: str = ""
    bindings: Mapping[str, str] = field(default_factory=dict)
    scaling: Mapping[str, int] = field(default_factory=dict)
    build_args: Mapping[str, str] = field(default_factory=dict)

    @property
    def path(self) -> Path:
        return self.folder / MANIFEST

    @property
    def target(self) -> str:
        """``FILE.py[:Class]``, as ``brass load`` takes it."""
        file = self.folder / self.file
        return f"{file}:{self.class_name}" if self.class_name else str(file)

    @classmethod
    def read(cls, folder: Path) -> Manifest:
        """The manifest of ``folder`` (a service folder, or its ``service.toml``)."""
        path = folder if folder.name == MANIFEST else folder / MANIFEST
        try:
            raw = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ManifestError(str(path), "no such file (brass new NAME makes one)") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ManifestError(str(path), f"not valid TOML: {exc}") from None
        return cls.parse(raw, path)

    @classmethod
    def parse(cls, raw: Mapping[str, Any], path: Path) -> Manifest:
        def fail(key: str, reason: str) -> ManifestError:
            return ManifestError(f"{path.name}: {key}", f"{reason} (in {path})")

        for section, value in raw.items():
            if section not in _SECTIONS:
                raise fail(section, f"unknown section; sections are {', '.join(_SECTIONS)}")
            if not isinstance(value, dict):
                raise fail(section, "must be a table, as [section]")
            allowed = _SECTIONS[section]
            for key in value:
                if allowed is not None and key not in allowed:
                    raise fail(f"{section}.{key}", f"unknown key; {section} has {sorted(allowed)}")
        service = raw.get("service")
        if not isinstance(service, dict) or "name" not in service:
            raise fail("service.name", 'required: the service\'s name, as "example/Stats"')
        for key, value in service.items():
            if not isinstance(value, str):
                raise fail(f"service.{key}", "must be a string")
        try:
            name = check_name(service["name"])
        except InputError as exc:
            raise fail("service.name", exc.reason) from None
        file = service.get("file", "service.py")
        if not file.endswith(".py") or Path(file).is_absolute() or ".." in Path(file).parts:
            raise fail("service.file", "a .py file inside the service's folder")
        bindings = dict(raw.get("bindings", {}))
        for resource, ref in bindings.items():
            if not isinstance(ref, str):
                raise fail(f"bindings.{resource}", 'must be a dataset name, as "robots/PR2"')
            try:
                parse_ref(ref, f"bindings.{resource}")
            except InputError as exc:
                raise fail(f"bindings.{resource}", exc.reason) from None
        scaling = dict(raw.get("scaling", {}))
        for key, value in scaling.items():
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise fail(f"scaling.{key}", "must be a whole number, 0 or more")
        args = raw.get("build", {}).get("args", {})
        if not isinstance(args, dict) or not all(isinstance(v, str) for v in args.values()):
            raise fail("build.args", 'must be a table of strings, as { NAME = "value" }')
        return cls(
            folder=path.parent,
            name=name,
            file=file,
            class_name=service.get("class", ""),
            bindings=bindings,
            scaling=scaling,
            build_args=dict(args),
        )

    def apply_bindings(self, spec: dict[str, Any]) -> dict[str, Any]:
        """``spec`` with this manifest's bindings as its data resources' defaults."""
        resources = {r["name"]: dict(r) for r in spec.get("data_resources", [])}
        for resource, ref in self.bindings.items():
            if resource not in resources:
                has = ", ".join(resources) or "none"
                raise ManifestError(
                    f"{MANIFEST}: bindings.{resource}",
                    f"the service has no data resource {resource!r} (it has {has})",
                )
            resources[resource]["default"] = ref
        return {**spec, "data_resources": list(resources.values())}


def find_manifests(folder: Path) -> list[Path]:
    """Service folders in ``folder``: itself if it has a manifest, else its subfolders that
    have one, sorted."""
    if (folder / MANIFEST).is_file():
        return [folder]
    return sorted(p.parent for p in folder.glob(f"*/{MANIFEST}"))
