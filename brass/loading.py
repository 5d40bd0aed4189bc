"""Finding a service class from a target such as ``services/echo/service.py:Echo``.

A target is ``FILE.py[:Class]`` or ``package.module[:Class]``. Without ``:Class`` the module
must define exactly one ``Service`` subclass. The registry stores the resolved form (a
directory to put on ``sys.path``, a module name and a class name), which workers load.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from brass.service import Service, spec_of

__all__ = ["IMAGE_SERVICE_DIR", "describe_target", "load_class", "resolve_target"]


def resolve_target(target: str) -> dict[str, Any]:
    """The start description of ``target``: kind, path, module, class and a code digest."""
    spec, _, class_name = target.partition(":")
    if spec.endswith(".py"):
        file = Path(spec).resolve()
        if not file.is_file():
            raise FileNotFoundError(f"no such service file: {spec}")
        start = {"kind": "module", "path": str(file.parent), "module": file.stem}
    else:
        start = {"kind": "module", "path": "", "module": spec}
    cls = load_class({**start, "class": class_name})
    start["class"] = cls.__name__
    source = inspect.getsourcefile(cls)
    start["digest"] = hashlib.sha256(Path(source).read_bytes()).hexdigest() if source else ""
    return start


#: Where a service's code lives inside its image.
IMAGE_SERVICE_DIR = "/opt/service"


def load_class(start: Mapping[str, Any]) -> type[Service]:
    """Import the service class a launch description names: ``module`` (code on this
    host's ``path``) or ``image`` (run inside the service's image, code in
    ``IMAGE_SERVICE_DIR``)."""
    kind = start.get("kind")
    if kind not in ("module", "image"):
        raise ValueError(f"cannot load a service of kind {kind!r} in this process")
    default = IMAGE_SERVICE_DIR if kind == "image" else ""
    path = str(start.get("path") or default)
    name = str(start["module"])
    if path:
        # First on the path, and not another folder's module of the same name imported
        # earlier in this process (every service folder has a service.py): one process may
        # load several services (tests, run_local).
        if path in sys.path:
            sys.path.remove(path)
        sys.path.insert(0, path)
        cached = sys.modules.get(name)
        origin = getattr(cached, "__file__", None)
        if cached is not None and (
            origin is None or not Path(origin).resolve().is_relative_to(Path(path).resolve())
        ):
            del sys.modules[name]
    module = importlib.import_module(name)
    class_name = str(start.get("class") or "")
    if class_name:
        cls = getattr(module, class_name, None)
        if not (isinstance(cls, type) and issubclass(cls, Service)):
            raise ValueError(f"{start['module']} has no Service subclass {class_name!r}")
        return cls
    found = [
        obj
        for obj in vars(module).values()
        if isinstance(obj, type)
        and issubclass(obj, Service)
        and obj is not Service
        and obj.__module__ == module.__name__
    ]
    if len(found) != 1:
        names = ", ".join(c.__name__ for c in found) or "none"
        raise ValueError(
            f"{start['module']} defines {len(found)} Service subclasses ({names}); "
            "name one as FILE.py:Class"
        )
    return found[0]


def describe_target(target: str) -> dict[str, Any]:
    """What ``brass images build`` reads from an image: the spec of its service class, and
    how to launch it from the image (``{"kind": "image", "module", "class", "path"}``)."""
    start = resolve_target(target)
    cls = load_class(start)
    launch = {"kind": "image", "module": start["module"], "class": cls.__name__}
    if start.get("path"):
        launch["path"] = start["path"]
    return {"spec": spec_of(cls), "launch": launch, "digest": start.get("digest", "")}
