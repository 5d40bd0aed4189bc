"""Brass: robotics and automation algorithms as web services.

Service authors import the decorators and types from here (``from brass import *``); end users
call ``brass.connect(url, **bindings)`` and ``brass.connect_to_dataset(name)``.
"""

from __future__ import annotations

from typing import Any

from brass import errors
from brass.errors import BrassError
from brass.service import (
    DataResource,
    Service,
    data_resource,
    input,
    output,
    shutdown,
    startup,
)
from brass.types import (
    Array,
    Bool,
    Bytes,
    Float,
    Image,
    Int,
    List,
    Optional,
    PointCloud,
    Polygon,
    Pose,
    Record,
    String,
    Value,
)

__all__ = [
    "Array",
    "Bool",
    "BrassError",
    "Bytes",
    "DataResource",
    "Float",
    "Image",
    "Int",
    "List",
    "Optional",
    "PointCloud",
    "Polygon",
    "Pose",
    "Record",
    "Service",
    "String",
    "Value",
    "connect",
    "connect_async",
    "connect_to_dataset",
    "data_resource",
    "errors",
    "input",
    "output",
    "pipeline",
    "shutdown",
    "startup",
]

__version__ = "0.1.0"

_CLIENT_NAMES = ("connect", "connect_async", "connect_to_dataset", "pipeline")


def __getattr__(name: str) -> Any:
    # The client lives in brass_client, which depends on brass: re-export it lazily so that
    # importing brass (as every service does) stays light and free of import cycles.
    if name in _CLIENT_NAMES:
        import brass_client

        return getattr(brass_client, name)
    raise AttributeError(f"module 'brass' has no attribute {name!r}")
