"""What a service author writes: a ``Service`` subclass and its decorators.

The decorators only attach metadata to the functions and the class; nothing connects or
registers at import. ``spec_of(cls)`` reads that metadata into the spec the gateway serves.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, TypeVar

from brass.codecs import JSON, decode, encode
from brass.context import current_call
from brass.errors import FileNotFound, InputError
from brass.names import parse_ref
from brass.types import Type

__all__ = [
    "MISSING",
    "DataResource",
    "Service",
    "data_resource",
    "input",
    "output",
    "shutdown",
    "spec_of",
    "startup",
]

F = TypeVar("F", bound=Callable[..., Any])
C = TypeVar("C", bound=type)

_METHOD_ATTR = "__brass_method__"
_HOOK_ATTR = "__brass_hook__"
_RESOURCES_ATTR = "__brass_data_resources__"
RESOURCE_KINDS = ("binary",)
RESOURCE_MODES = ("r", "rw")


class _Missing:
    def __repr__(self) -> str:
        return "MISSING"


MISSING: Any = _Missing()


@dataclass
class _InputMeta:
    name: str
    type: Type
    doc: str | None
    default: Any


@dataclass
class _OutputMeta:
    name: str
    type: Type
    doc: str | None


@dataclass
class _MethodMeta:
    inputs: list[_InputMeta] = field(default_factory=list)
    outputs: list[_OutputMeta] = field(default_factory=list)


def _meta(fn: Callable[..., Any]) -> _MethodMeta:
    meta = getattr(fn, _METHOD_ATTR, None)
    if meta is None:
        meta = _MethodMeta()
        setattr(fn, _METHOD_ATTR, meta)
    return meta


def _check_name(name: Any, what: str) -> None:
    if not isinstance(name, str) or not name.isidentifier() or name.startswith("_"):
        raise TypeError(f"{what} names are identifiers not starting with '_', not {name!r}")


def input(
    type: Type, name: str, doc: str | None = None, default: Any = MISSING
) -> Callable[[F], F]:
    """Declare an input of a method. Write inputs top to bottom in the order callers pass them.

    ``default`` makes the input optional; it is checked against ``type`` here, at import.
    """
    if not isinstance(type, Type):
        raise TypeError(f"@input({name!r}): the type must be a brass type, not {type!r}")
    _check_name(name, "input")
    if default is not MISSING and default is not None:
        type.coerce(default, name)

    def decorate(fn: F) -> F:
        meta = _meta(fn)
        if any(i.name == name for i in meta.inputs):
            raise TypeError(f"{fn.__name__}: input {name!r} declared twice")
        # Decorators apply bottom up: inserting at the front keeps the order as written.
        meta.inputs.insert(0, _InputMeta(name, type, doc, default))
        return fn

    return decorate


def output(type: Type, name: str, doc: str | None = None) -> Callable[[F], F]:
    """Declare an output. One output: return the value. Several: return a dict or a tuple."""
    if not isinstance(type, Type):
        raise TypeError(f"@output({name!r}): the type must be a brass type, not {type!r}")
    _check_name(name, "output")

    def decorate(fn: F) -> F:
        meta = _meta(fn)
        if any(o.name == name for o in meta.outputs):
            raise TypeError(f"{fn.__name__}: output {name!r} declared twice")
        meta.outputs.insert(0, _OutputMeta(name, type, doc))
        return fn

    return decorate


def data_resource(
    name: str, type: str = "binary", mode: str = "r", default: str | None = None
) -> Callable[[C], C]:
    """Declare a data resource of the class: a dataset bound per call (``?robot=robots/PR2``),
    or ``default`` (a dataset name, as ``"robots/PR2"``) where a call binds none.

    ``mode="rw"``: writable. A call sees the dataset's newest version through a private copy
    (``brass_worker.writes.WorkingCopy``: ``get_file_path_for``, ``remove``, ``list``), and
    what it wrote becomes the next version if it succeeds; calls writing one dataset run one
    at a time. The binding names no version, and needs a caller who may write the dataset."""
    _check_name(name, "data resource")
    if type not in RESOURCE_KINDS:
        raise TypeError(f"data resource {name!r}: type must be one of {RESOURCE_KINDS}")
    if mode not in RESOURCE_MODES:
        raise TypeError(f"data resource {name!r}: mode must be 'r' or 'rw', not {mode!r}")
    if default is not None:
        parse_ref(default, f"data resource {name!r} default")

    def decorate(cls: C) -> C:
        own = dict(cls.__dict__.get(_RESOURCES_ATTR, {}))
        if name in own:
            raise TypeError(f"{cls.__name__}: data resource {name!r} declared twice")
        declared = {"name": name, "type": type, "mode": mode}
        if default is not None:
            declared["default"] = default
        own = {name: declared, **own}
        setattr(cls, _RESOURCES_ATTR, own)
        return cls

    return decorate


def startup(fn: F) -> F:
    """Run once when a worker starts, after data resources are bound."""
    setattr(fn, _HOOK_ATTR, "startup")
    return fn


def shutdown(fn: F) -> F:
    """Run once when a worker stops."""
    setattr(fn, _HOOK_ATTR, "shutdown")
    return fn


class DataResource:
    """A dataset version bound to a data resource, seen as a directory of files (read-only;
    a writable resource is a ``WorkingCopy`` of one, see ``data_resource``)."""

    def __init__(self, name: str, root: str | Path, mode: str = "r", dataset: str = "") -> None:
        self.name = name
        self.root = Path(root)
        self.mode = mode
        self.dataset = dataset

    def get_file_path_for(self, path: str) -> str:
        """The real file path of ``path`` (``'/model'``) inside the dataset."""
        parts = PurePosixPath("/" + path.lstrip("/")).parts[1:]
        if not parts or any(p in ("..", ".") for p in parts):
            raise InputError(self.name, f"bad dataset path {path!r}")
        full = self.root.joinpath(*parts)
        if self.mode == "r" and not full.exists():
            raise FileNotFound(
                f"dataset {self.dataset or self.name} has no file {path!r}", path=path
            )
        if self.mode == "rw":  # about to be written, perhaps in a new folder
            full.parent.mkdir(parents=True, exist_ok=True)
        return str(full)

    def remove(self, path: str) -> None:
        """Delete ``path`` (a file) from a writable resource."""
        if self.mode != "rw":
            raise InputError(self.name, "is read-only: nothing can be removed from it")
        Path(self.get_file_path_for(path)).unlink(missing_ok=True)

    def list(self) -> list[str]:
        """Every file in the dataset, as ``/``-rooted paths."""
        return sorted(
            "/" + p.relative_to(self.root).as_posix() for p in self.root.rglob("*") if p.is_file()
        )

    def __repr__(self) -> str:
        return f"<DataResource {self.name}={self.dataset} at {self.root}>"


class Service:
    """Base class of every Brass service.

    Services keep no mutable state between calls: anything set up in ``@startup`` must be
    read-only afterwards, so that any number of replicas can serve one queue.
    """

    data_resources: Mapping[str, DataResource]

    #: ``namespace/Name@version`` of the service this instance serves, set by the worker
    #: (None outside one): ``brass.connect(self.service_ref)`` reaches its own replicas, for
    #: fanning work out.
    service_ref: str | None = None

    def __init__(self, data_resources: Mapping[str, DataResource] | None = None) -> None:
        self.data_resources = dict(data_resources or {})

    def progress(self, fraction: float, message: str | None = None) -> None:
        """Report progress of the running call (0..1); ``GET /calls/{id}`` shows it for
        asynchronous calls. Outside a call, and for synchronous calls, it does nothing."""
        call = current_call()
        if call is not None and call.report is not None:
            call.report(min(max(float(fraction), 0.0), 1.0), message)


def _hooks(cls: type, kind: str) -> list[str]:
    names = []
    for klass in reversed(cls.__mro__):
        for name, attr in vars(klass).items():
            if getattr(attr, _HOOK_ATTR, None) == kind and name not in names:
                names.append(name)
    return names


def startup_hooks(cls: type) -> list[str]:
    return _hooks(cls, "startup")


def shutdown_hooks(cls: type) -> list[str]:
    return _hooks(cls, "shutdown")


def _jsonable_default(value: Any) -> Any:
    return decode(encode(value, JSON), JSON)


def spec_of(cls: type) -> dict[str, Any]:
    """The spec of a service class: what the gateway serves and validates calls against."""
    if not (isinstance(cls, type) and issubclass(cls, Service)):
        raise TypeError(f"{cls!r} is not a Service subclass")
    methods: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        for name, attr in vars(klass).items():
            meta = getattr(attr, _METHOD_ATTR, None)
            if meta is None or name.startswith("_"):
                continue
            methods[name] = {
                "doc": inspect.cleandoc(attr.__doc__ or ""),
                "inputs": [
                    {
                        "name": i.name,
                        "schema": i.type.schema(),
                        "doc": i.doc or "",
                        "required": i.default is MISSING,
                        **(
                            {}
                            if i.default is MISSING
                            else {"default": _jsonable_default(i.default)}
                        ),
                    }
                    for i in meta.inputs
                ],
                "outputs": [
                    {"name": o.name, "schema": o.type.schema(), "doc": o.doc or ""}
                    for o in meta.outputs
                ],
            }
    resources: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        resources.update(klass.__dict__.get(_RESOURCES_ATTR, {}))
    return {
        "class": cls.__name__,
        "doc": inspect.cleandoc(cls.__doc__ or ""),
        "data_resources": list(resources.values()),
        "methods": methods,
    }
