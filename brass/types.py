"""Data types for service inputs and outputs.

Each type does three things: ``coerce`` checks and converts a decoded value (JSON lists become
numpy arrays of the declared dtype and shape), ``schema`` gives its JSON Schema, and
``descriptor`` gives a compact form from which ``from_descriptor`` rebuilds an equal type. The
gateway validates calls from the descriptors in a service's spec, so it never imports
service code.

Floats (scalars and arrays) must be finite: NaN and infinity are rejected with the field named.
"""

from __future__ import annotations

import base64
import binascii
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from brass.errors import InputError

__all__ = [
    "Array",
    "Bool",
    "Bytes",
    "Float",
    "Image",
    "Int",
    "List",
    "Optional",
    "PointCloud",
    "Polygon",
    "Pose",
    "Record",
    "String",
    "Type",
    "Value",
    "from_descriptor",
    "from_schema",
]

Shape = tuple[int | None, ...] | None


def _describe(value: Any) -> str:
    """A short description of what was given, for error messages."""
    if isinstance(value, np.ndarray):
        return f"an array of {value.dtype} with shape {tuple(value.shape)}"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"a boolean ({str(value).lower()})"
    if isinstance(value, str):
        text = value if len(value) <= 40 else value[:37] + "..."
        return f"a string ({text!r})"
    if isinstance(value, (int, float)):
        return f"a number ({value!r})"
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"{len(value)} bytes"
    if isinstance(value, Mapping):
        return "an object"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)} items"
    return type(value).__name__


def _element_kinds(array: np.ndarray) -> str:
    names = {
        "U": "strings",
        "S": "bytes",
        "O": "mixed values",
        "b": "booleans",
        "c": "complex numbers",
    }
    return f"elements that are {names.get(array.dtype.kind, str(array.dtype))}"


class Type:
    """Base of all Brass types."""

    kind: str = ""

    def coerce(self, value: Any, field: str) -> Any:
        raise NotImplementedError

    def schema(self) -> dict[str, Any]:
        return {**self._json_schema(), "x-brass": self.descriptor()}

    def _json_schema(self) -> dict[str, Any]:
        raise NotImplementedError

    def descriptor(self) -> dict[str, Any]:
        return {"kind": self.kind}

    def fail(self, field: str, value: Any) -> InputError:
        return InputError(
            field,
            f"expected {self.expected()}, got {_describe(value)}",
            expected=self.expected(),
            got=_describe(value),
        )

    def expected(self) -> str:
        return self.kind

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Type) and self.descriptor() == other.descriptor()

    def __hash__(self) -> int:
        return hash(repr(self.descriptor()))

    def __repr__(self) -> str:
        return f"<brass type {self.expected()}>"


class _String(Type):
    kind = "string"

    def coerce(self, value: Any, field: str) -> str:
        if not isinstance(value, str):
            raise self.fail(field, value)
        return value

    def _json_schema(self) -> dict[str, Any]:
        return {"type": "string"}

    def expected(self) -> str:
        return "a string"


class _Bool(Type):
    kind = "bool"

    def coerce(self, value: Any, field: str) -> bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        raise self.fail(field, value)

    def _json_schema(self) -> dict[str, Any]:
        return {"type": "boolean"}

    def expected(self) -> str:
        return "a boolean"


class _Bytes(Type):
    """Raw bytes: binary in BSON and msgpack, a base64 string in JSON."""

    kind = "bytes"

    def coerce(self, value: Any, field: str) -> bytes:
        if isinstance(value, (bytes, bytearray, memoryview)):
            return bytes(value)
        if isinstance(value, str):
            try:
                return base64.b64decode(value, validate=True)
            except (binascii.Error, ValueError):
                raise InputError(
                    field, "expected base64-encoded bytes, got a string that is not base64"
                ) from None
        raise self.fail(field, value)

    def _json_schema(self) -> dict[str, Any]:
        return {"type": "string", "contentEncoding": "base64"}

    def expected(self) -> str:
        return "bytes (base64 in JSON)"


class _Scalar(Type):
    """``Float`` and ``Int``: a number, or ``Float[shape]`` for an array of them."""

    dtype: str = ""

    def __getitem__(self, shape: Any) -> Array:
        return Array(self.dtype, _parse_shape(shape))


class _Float(_Scalar):
    kind = "float"
    dtype = "float64"

    def coerce(self, value: Any, field: str) -> float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(
            value, (int, float, np.integer, np.floating)
        ):
            raise self.fail(field, value)
        number = float(value)
        if not math.isfinite(number):
            raise InputError(field, f"expected a finite number, got {number}")
        return number

    def _json_schema(self) -> dict[str, Any]:
        return {"type": "number"}

    def expected(self) -> str:
        return "a number"


class _Int(_Scalar):
    kind = "int"
    dtype = "int64"

    def coerce(self, value: Any, field: str) -> int:
        if isinstance(value, (bool, np.bool_)):
            raise self.fail(field, value)
        if isinstance(value, (int, np.integer)):
            return int(value)
        if isinstance(value, (float, np.floating)) and float(value).is_integer():
            return int(value)
        raise self.fail(field, value)

    def _json_schema(self) -> dict[str, Any]:
        return {"type": "integer"}

    def expected(self) -> str:
        return "an integer"


def _parse_shape(shape: Any) -> Shape:
    if shape is Ellipsis:
        return None
    if not isinstance(shape, tuple):
        shape = (shape,)
    dims: list[int | None] = []
    for dim in shape:
        if dim is None or dim is Ellipsis:
            dims.append(None)
        elif isinstance(dim, int) and dim >= 0:
            dims.append(dim)
        else:
            raise TypeError(f"array dimensions are non-negative ints or None, not {dim!r}")
    return tuple(dims)


def _shape_text(shape: Shape) -> str:
    if shape is None:
        return "any shape"
    free = iter("NMKLPQRS")  # dimensions of any size, each its own letter
    dims = ", ".join(next(free, "*") if d is None else str(d) for d in shape)
    return f"shape ({dims}{',' if len(shape) == 1 else ''})"


_NUMERIC_KINDS = {
    "float64": "biuf",
    "float32": "biuf",
    "int64": "biuf",
    "int32": "biuf",
    "uint8": "biuf",
}


class Array(Type):
    """An n-dimensional array of one dtype; ``shape`` None means any shape, a None dim any size."""

    kind = "array"

    def __init__(self, dtype: str, shape: Shape = None) -> None:
        self._target = np.dtype(dtype)
        self.dtype = self._target.name
        self.shape = shape

    def descriptor(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "dtype": self.dtype,
            "shape": None if self.shape is None else list(self.shape),
        }

    def expected(self) -> str:
        return f"an array of {self.dtype} with {_shape_text(self.shape)}"

    def coerce(self, value: Any, field: str) -> np.ndarray:
        target = self._target
        if isinstance(value, np.ndarray):
            array = value
        elif isinstance(value, (list, tuple, int, float, np.number)) and not isinstance(
            value, bool
        ):
            try:
                array = np.asarray(value)
            except ValueError:
                raise InputError(
                    field,
                    f"expected {self.expected()}, got nested lists of uneven lengths",
                    expected=self.expected(),
                ) from None
        else:
            raise self.fail(field, value)
        if array.size == 0 and self.shape is not None and not isinstance(value, np.ndarray):
            # JSON's [] has no shape of its own: take the declared one, with no rows.
            empty = tuple(0 if dim is None else dim for dim in self.shape)
            if 0 in empty:
                array = np.zeros(empty, dtype=np.dtype(self.dtype))
        allowed = _NUMERIC_KINDS.get(self.dtype, target.kind)
        if array.dtype.kind == "b" and target.kind != "b":
            allowed = allowed.replace("b", "")
        if array.size and array.dtype.kind not in allowed:
            raise InputError(
                field,
                f"expected {self.expected()}, got {_element_kinds(array)}",
                expected=self.expected(),
                got=_describe(array),
            )
        if (
            target.kind in "iu"
            and array.dtype.kind == "f"
            and not (np.isfinite(array).all() and (array == np.round(array)).all())
        ):
            raise InputError(field, f"expected {self.expected()}, got non-integer numbers")
        self._check_shape(array, field)
        array = np.ascontiguousarray(array, dtype=target)
        if target.kind == "f" and not np.isfinite(array).all():
            raise InputError(field, "expected finite numbers, got NaN or infinity")
        return array

    def _check_shape(self, array: np.ndarray, field: str) -> None:
        if self.shape is None:
            return
        ok = array.ndim == len(self.shape) and all(
            want is None or want == got for want, got in zip(self.shape, array.shape, strict=True)
        )
        if not ok:
            raise InputError(
                field,
                f"expected {self.expected()}, got shape {tuple(array.shape)}",
                expected=self.expected(),
                got=_describe(array),
            )

    def _json_schema(self) -> dict[str, Any]:
        number = {"type": "integer" if self.dtype.startswith("int") else "number"}
        if self.shape is None:
            return {"type": "array", "description": f"array of {self.dtype}, any shape"}
        schema: dict[str, Any] = number
        for dim in reversed(self.shape):
            schema = {"type": "array", "items": schema}
            if dim is not None:
                schema.update(minItems=dim, maxItems=dim)
        return schema


class _Pose(Array):
    """A 4x4 homogeneous rigid transform (rotation orthonormal with det +1, last row 0 0 0 1)."""

    kind = "pose"
    tolerance = 1e-4

    def __init__(self) -> None:
        super().__init__("float64", (4, 4))

    def descriptor(self) -> dict[str, Any]:
        return {"kind": self.kind}

    def expected(self) -> str:
        return "a 4x4 rigid transform"

    def coerce(self, value: Any, field: str) -> np.ndarray:
        array = super().coerce(value, field)
        # Sixteen numbers: plain Python floats check them faster than numpy's small-array calls.
        rows = array.tolist()
        if max(abs(a - b) for a, b in zip(rows[3], (0.0, 0.0, 0.0, 1.0), strict=True)) > (
            self.tolerance
        ):
            raise InputError(field, "not a rigid transform: the last row must be [0, 0, 0, 1]")
        columns = [[rows[i][j] for i in range(3)] for j in range(3)]
        error = max(
            abs(sum(a * b for a, b in zip(columns[i], columns[j], strict=True)) - (i == j))
            for i in range(3)
            for j in range(i, 3)
        )
        (a, b, c), (d, e, f), (g, h, i) = (row[:3] for row in rows[:3])
        determinant = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        if error > self.tolerance or determinant < 0:
            raise InputError(
                field,
                "not a rigid transform: the upper-left 3x3 block must be a rotation "
                f"(orthonormal with determinant +1; orthonormality error {error:.2g})",
            )
        return array


class _Image(Array):
    """An 8-bit image: HxW (grey) or HxWxC with C in 1, 3, 4."""

    kind = "image"

    def __init__(self) -> None:
        super().__init__("uint8", None)

    def descriptor(self) -> dict[str, Any]:
        return {"kind": self.kind}

    def expected(self) -> str:
        return "an image (uint8 array, HxW or HxWxC with C in 1, 3, 4)"

    def coerce(self, value: Any, field: str) -> np.ndarray:
        try:
            array = value if isinstance(value, np.ndarray) else np.asarray(value)
        except ValueError:
            raise self.fail(field, value) from None
        in_range = array.dtype.kind in "iu" and (
            not array.size or (array.min() >= 0 and array.max() <= 255)
        )
        good_shape = array.ndim == 2 or (array.ndim == 3 and array.shape[2] in (1, 3, 4))
        if isinstance(value, (str, bytes, bool)) or not (in_range and good_shape):
            raise self.fail(field, value)
        return np.ascontiguousarray(array, dtype=np.uint8)

    def _json_schema(self) -> dict[str, Any]:
        return {"type": "array", "description": "uint8 image, HxW or HxWxC"}


class _PointCloud(Array):
    kind = "pointcloud"

    def __init__(self) -> None:
        super().__init__("float64", (None, 3))

    def descriptor(self) -> dict[str, Any]:
        return {"kind": self.kind}

    def expected(self) -> str:
        return "a point cloud (Nx3 array of numbers)"


class _Polygon(Array):
    kind = "polygon"

    def __init__(self) -> None:
        super().__init__("float64", (None, 2))

    def descriptor(self) -> dict[str, Any]:
        return {"kind": self.kind}

    def expected(self) -> str:
        return "a polygon (Nx2 array of vertices, N >= 3)"

    def coerce(self, value: Any, field: str) -> np.ndarray:
        array = super().coerce(value, field)
        if len(array) < 3:
            raise InputError(field, f"a polygon needs at least 3 vertices, got {len(array)}")
        return array


class ListOf(Type):
    """A list whose items all have one type."""

    kind = "list"

    def __init__(self, items: Type) -> None:
        self.items = _as_type(items)

    def descriptor(self) -> dict[str, Any]:
        return {"kind": self.kind, "items": self.items.descriptor()}

    def expected(self) -> str:
        return f"a list of {self.items.expected()}"

    def coerce(self, value: Any, field: str) -> list[Any]:
        if isinstance(value, np.ndarray) and value.ndim >= 1:
            value = list(value)
        if not isinstance(value, (list, tuple)):
            raise self.fail(field, value)
        return [self.items.coerce(item, f"{field}[{i}]") for i, item in enumerate(value)]

    def _json_schema(self) -> dict[str, Any]:
        items = self.items.schema()
        items.pop("x-brass", None)
        return {"type": "array", "items": items}


class _ListFactory:
    """``List[T]``: a list of values of type T."""

    def __getitem__(self, items: Type) -> ListOf:
        return ListOf(items)

    def __call__(self, items: Type) -> ListOf:
        return ListOf(items)


class OptionalOf(Type):
    """A value of the inner type, or null."""

    kind = "optional"

    def __init__(self, inner: Type) -> None:
        self.inner = _as_type(inner)

    def descriptor(self) -> dict[str, Any]:
        return {"kind": self.kind, "of": self.inner.descriptor()}

    def expected(self) -> str:
        return f"{self.inner.expected()} or null"

    def coerce(self, value: Any, field: str) -> Any:
        return None if value is None else self.inner.coerce(value, field)

    def _json_schema(self) -> dict[str, Any]:
        inner = self.inner.schema()
        inner.pop("x-brass", None)
        return {"anyOf": [inner, {"type": "null"}]}


class _OptionalFactory:
    def __getitem__(self, inner: Type) -> OptionalOf:
        return OptionalOf(inner)

    def __call__(self, inner: Type) -> OptionalOf:
        return OptionalOf(inner)


class Record(Type):
    """An object with named fields. Fields typed ``Optional[T]`` may be left out.

    >>> Obstacle = Record("Obstacle", type=String, pose=Pose, radius=Optional[Float])
    """

    kind = "record"

    def __init__(self, name: str | None = None, /, **fields: Type) -> None:
        if not fields:
            raise TypeError("a Record needs at least one field")
        self.name = name
        self.fields = {key: _as_type(t) for key, t in fields.items()}

    def descriptor(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "name": self.name,
            "fields": {key: t.descriptor() for key, t in self.fields.items()},
        }

    def expected(self) -> str:
        return f"an object with fields {', '.join(self.fields)}"

    def coerce(self, value: Any, field: str) -> dict[str, Any]:
        if not isinstance(value, Mapping):
            raise self.fail(field, value)
        prefix = f"{field}." if field else ""
        unknown = [key for key in value if key not in self.fields]
        if unknown:
            raise InputError(
                f"{prefix}{unknown[0]}",
                f"unknown field; the fields are {', '.join(self.fields)}",
            )
        result: dict[str, Any] = {}
        for key, kind in self.fields.items():
            if key in value:
                result[key] = kind.coerce(value[key], f"{prefix}{key}")
            elif isinstance(kind, OptionalOf):
                result[key] = None
            else:
                raise InputError(f"{prefix}{key}", f"missing; expected {kind.expected()}")
        return result

    def _json_schema(self) -> dict[str, Any]:
        properties = {}
        for key, kind in self.fields.items():
            sub = kind.schema()
            sub.pop("x-brass", None)
            properties[key] = sub
        schema: dict[str, Any] = {
            "type": "object",
            "properties": properties,
            "required": [k for k, t in self.fields.items() if not isinstance(t, OptionalOf)],
            "additionalProperties": False,
        }
        if self.name:
            schema["title"] = self.name
        return schema


class _Value(Type):
    """Any value the wire formats carry (use sparingly: it documents nothing)."""

    kind = "any"

    def coerce(self, value: Any, field: str) -> Any:
        return value

    def _json_schema(self) -> dict[str, Any]:
        return {}

    def expected(self) -> str:
        return "any value"


String = _String()
Bool = _Bool()
Bytes = _Bytes()
Float = _Float()
Int = _Int()
Pose = _Pose()
Image = _Image()
PointCloud = _PointCloud()
Polygon = _Polygon()
List = _ListFactory()
Optional = _OptionalFactory()
Value = _Value()

_SINGLETONS: dict[str, Type] = {
    t.kind: t for t in (String, Bool, Bytes, Float, Int, Pose, Image, PointCloud, Polygon, Value)
}


def _as_type(value: Any) -> Type:
    if not isinstance(value, Type):
        raise TypeError(f"expected a brass type (String, Float[...], ...), got {value!r}")
    return value


def from_descriptor(descriptor: Mapping[str, Any]) -> Type:
    """Rebuild a type from ``Type.descriptor()``."""
    kind = descriptor.get("kind")
    if kind in _SINGLETONS:
        return _SINGLETONS[str(kind)]
    if kind == "array":
        shape = descriptor.get("shape")
        return Array(str(descriptor["dtype"]), None if shape is None else tuple(shape))
    if kind == "list":
        return ListOf(from_descriptor(descriptor["items"]))
    if kind == "optional":
        return OptionalOf(from_descriptor(descriptor["of"]))
    if kind == "record":
        fields = {k: from_descriptor(v) for k, v in descriptor["fields"].items()}
        return Record(descriptor.get("name"), **fields)
    raise ValueError(f"unknown brass type kind {kind!r}")


def from_schema(schema: Mapping[str, Any]) -> Type:
    """Rebuild a type from its JSON Schema (``Type.schema()``), using its ``x-brass`` key."""
    if "x-brass" not in schema:
        raise ValueError("not a brass type schema: no 'x-brass' descriptor")
    return from_descriptor(schema["x-brass"])
