"""Wire formats: JSON, BSON and msgpack.

JSON carries arrays as nested lists and bytes as base64 strings; the declared types turn them
back into numpy arrays and bytes (nested lists cannot tell an empty array's shape: ``[]`` is
shape ``(0,)``). BSON and msgpack carry an array as a map
``{"__ndarray__": dtype, "shape": [...], "data": <little-endian bytes>}``, decoded here straight
into a numpy array. The internal queue messages use the msgpack form.

What comes in is strict: JSON without ``NaN``/``Infinity`` or numbers that overflow a
float64, integers within 64 bits (signed, or unsigned up to 2^64 - 1) in every format, no
BSON types beyond JSON's (ObjectId, dates, Decimal128, regexes ... are refused). What goes out
as JSON never fails on a number: a non-finite float (a result may hold one) is written as the
string ``"NaN"``, ``"Infinity"`` or ``"-Infinity"``; msgpack and BSON carry them natively.
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
import sys
import threading
import urllib.parse
from collections.abc import Callable
from typing import Any

import bson
import msgpack
import numpy as np
import orjson
from bson.codec_options import CodecOptions, TypeRegistry
from bson.int64 import Int64

from brass.errors import InputError, MalformedBody, NotAcceptable, UnsupportedFormat

__all__ = [
    "BSON",
    "FORMATS",
    "JSON",
    "MSGPACK",
    "decode",
    "encode",
    "format_for_accept",
    "format_for_content_type",
]

JSON = "application/json"
BSON = "application/bson"
MSGPACK = "application/msgpack"
#: Accepted for requests only (``curl -d`` sends it): a JSON body, or ``name=value`` pairs.
FORM = "application/x-www-form-urlencoded"
#: A web form with files (``curl -F``): decoded by the gateway against the method's spec.
MULTIPART = "multipart/form-data"
#: A ROS 2 message (``brass.ros``): calls only, decoded by the gateway against the spec.
ROS_CDR = "application/x-ros2-cdr"
FORMATS = (JSON, BSON, MSGPACK)
_ALIASES = {
    "application/json": JSON,
    "text/json": JSON,
    "application/bson": BSON,
    "application/msgpack": MSGPACK,
    "application/x-msgpack": MSGPACK,
    "application/vnd.msgpack": MSGPACK,
    FORM: FORM,
    MULTIPART: MULTIPART,
    ROS_CDR: ROS_CDR,
}
ARRAY_MARKER = "__ndarray__"
# Only plain numeric dtypes cross the wire: never object arrays.
_WIRE_DTYPES = {
    "bool",
    "int8",
    "int16",
    "int32",
    "int64",
    "uint8",
    "uint16",
    "uint32",
    "uint64",
    "float16",
    "float32",
    "float64",
    "complex64",
    "complex128",
}
#: Each wire dtype as sent (little-endian), by name.
_WIRE_LITTLE = {name: np.dtype(name).newbyteorder("<") for name in _WIRE_DTYPES}
#: A wire dtype's name by its ``dtype.str`` (a C attribute; ``dtype.name`` is slow Python),
#: for arrays already in the wire's byte order.
_WIRE_NAME_BY_STR = {dtype.str: name for name, dtype in _WIRE_LITTLE.items()}
_NATIVE_IS_LITTLE = sys.byteorder == "little"


def format_for_content_type(header: str | None) -> str:
    """The format of a request body; no header means JSON."""
    if not header:
        return JSON
    mime = header.split(";", 1)[0].strip().lower()
    if mime in _ALIASES:
        return _ALIASES[mime]
    raise UnsupportedFormat(
        f"unsupported Content-Type {mime!r}; use one of {', '.join(FORMATS)}",
        supported=list(FORMATS),
    )


def format_for_accept(header: str | None, default: str) -> str:
    """The response format the client prefers (``Accept`` with q-values); else ``default``."""
    if not header:
        return default
    choices: list[tuple[float, int, str]] = []
    for position, part in enumerate(header.split(",")):
        mime, *params = (p.strip().lower() for p in part.split(";"))
        quality = 1.0
        for param in params:
            if param.startswith("q="):
                try:
                    quality = float(param[2:])
                except ValueError:
                    quality = 0.0
        if quality <= 0:
            continue
        if mime in ("*/*", "application/*"):
            choices.append((quality, position, default))
        elif mime in _ALIASES and _ALIASES[mime] not in (FORM, MULTIPART):
            choices.append((quality, position, _ALIASES[mime]))
    if not choices:
        raise NotAcceptable(
            f"cannot answer in any of the accepted formats ({header}); use one of "
            + ", ".join(FORMATS),
            supported=list(FORMATS),
        )
    choices.sort(key=lambda c: (-c[0], c[1]))
    return choices[0][2]


def _array_to_map(array: np.ndarray) -> dict[str, Any]:
    name = _WIRE_NAME_BY_STR.get(array.dtype.str)
    if name is None:  # big-endian, or not a wire dtype at all
        name = array.dtype.name
        if name not in _WIRE_DTYPES:
            raise TypeError(f"cannot send an array of dtype {array.dtype}")
        array = array.astype(_WIRE_LITTLE[name])
    if not array.flags.c_contiguous:
        array = np.ascontiguousarray(array)
    # The array's own memory (msgpack and BSON copy it once, into the body).
    data = array.reshape(-1).data.cast("B") if array.size else b""
    return {ARRAY_MARKER: name, "shape": list(array.shape), "data": data}


def _map_to_array(obj: dict[str, Any]) -> np.ndarray:
    dtype_name, shape, data = obj.get(ARRAY_MARKER), obj.get("shape"), obj.get("data")
    dtype = _WIRE_LITTLE.get(dtype_name) if isinstance(dtype_name, str) else None
    if dtype is None or not isinstance(shape, list):
        raise MalformedBody(f"bad array: dtype {dtype_name!r}, shape {shape!r}")
    if not isinstance(data, (bytes, bytearray)):
        raise MalformedBody("bad array: 'data' must be binary")
    if not all(type(d) is int and d >= 0 for d in shape) or math.prod(
        shape
    ) * dtype.itemsize != len(data):
        raise MalformedBody(
            f"bad array: {len(data)} bytes do not fill shape {shape} of {dtype_name}"
        )
    # A copy: services may write into their inputs, and frombuffer views are read-only.
    wire = np.frombuffer(data, dtype=dtype).reshape(shape)
    return wire.copy() if _NATIVE_IS_LITTLE else wire.astype(dtype.newbyteorder("="))


def _plain(value: Any) -> Any:
    """numpy scalars to Python numbers (shared by every encoder's fallback)."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot encode a value of type {type(value).__name__}")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    return _plain(value)


def _binary_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return _array_to_map(value)
    if isinstance(value, (bytearray, memoryview)):
        return bytes(value)
    if isinstance(value, tuple):
        return list(value)
    return _plain(value)


def _msgpack_hook(obj: dict[Any, Any]) -> Any:
    return _map_to_array(obj) if ARRAY_MARKER in obj else obj


_MARKER_BYTES = ARRAY_MARKER.encode()
#: Bodies up to this size are searched for an array's marker before they are decoded.
_SEARCHED_BYTES = 1 << 16


def may_hold_arrays(data: bytes) -> bool:
    """Whether msgpack ``data`` may hold an array (``codecs``' map form): False only for a
    small message without the marker, which then needs no hook called for its every map."""
    return len(data) > _SEARCHED_BYTES or _MARKER_BYTES in data


#: What a BSON body may hold: JSON's types, binary, and 32/64-bit integers.
_BSON_PLAIN = (str, bool, int, float, bytes, type(None))


def _bson_arrays(value: Any, where: str = "") -> Any:
    if isinstance(value, dict):
        if ARRAY_MARKER in value:
            return _map_to_array(value)
        return {k: _bson_arrays(v, f"{where}.{k}" if where else k) for k, v in value.items()}
    if isinstance(value, list):
        return [_bson_arrays(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Int64):  # large integers come back as plain ints, as they went
        return int(value)
    if not isinstance(value, _BSON_PLAIN):
        raise MalformedBody(
            f"invalid BSON: {where or 'the body'} holds a {type(value).__name__}, which Brass "
            "does not take (send JSON types, binary or numbers)",
            field=where,
        )
    return value


_BSON_OPTIONS: CodecOptions[Any] = CodecOptions(
    type_registry=TypeRegistry(fallback_encoder=_binary_default)
)


_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def _orjson_default(value: Any) -> Any:
    """What orjson cannot write itself: bytes, and arrays it does not take (non-contiguous,
    float16, complex ...)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    return _json_default(value)


def _encode_json(obj: Any) -> bytes:
    """orjson (numpy arrays natively, ~10x faster on large results); the standard library
    where orjson would write a ``null`` that may stand for a non-finite float (orjson writes
    NaN as null: ours are ``"NaN"`` strings), or cannot encode at all (ints beyond 64 bits)."""
    try:
        out = orjson.dumps(obj, default=_orjson_default, option=_ORJSON_OPTIONS)
        if b"null" not in out:
            return out
    except (TypeError, orjson.JSONEncodeError):
        pass
    try:
        text = json.dumps(obj, default=_json_default, separators=(",", ":"), allow_nan=False)
    except ValueError:  # a non-finite float somewhere: written as a string (off the fast path)
        text = json.dumps(
            _finite(obj), default=_json_default, separators=(",", ":"), allow_nan=False
        )
    return text.encode()


_NON_FINITE = {"nan": "NaN", "inf": "Infinity", "-inf": "-Infinity"}


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float (in arrays too) as its JSON string."""
    if isinstance(value, float | np.floating):
        return _NON_FINITE.get(repr(float(value)), float(value))
    if isinstance(value, np.ndarray):
        return _finite(value.tolist())
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _encode_bson(obj: Any) -> bytes:
    if not isinstance(obj, dict):
        raise TypeError("a BSON document must be an object")
    return bson.encode(obj, codec_options=_BSON_OPTIONS)


class _ReusedPacker:
    """One ``msgpack.Packer`` kept for the process: ``msgpack.packb`` builds (and frees) a
    packer with its 256 KiB buffer for every message, a fifth of the time of packing a call's
    small result on our VM. A thread that finds it busy (another thread's, or a ``default``
    packing inside it) packs with a packer of its own, as before; a buffer grown past
    ``_KEPT_BYTES`` by a large message is let go with its packer."""

    _KEPT_BYTES = 1 << 20

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """A free lock and a new packer (in a forked child: see below)."""
        self._busy = threading.Lock()
        self._packer = self._new()

    @staticmethod
    def _new() -> msgpack.Packer:
        return msgpack.Packer(default=_binary_default, use_bin_type=True)

    def pack(self, obj: Any) -> bytes:
        if not self._busy.acquire(blocking=False):
            packed: bytes = self._new().pack(obj)
            return packed
        try:
            packed = self._packer.pack(obj)
            if len(packed) > self._KEPT_BYTES:
                self._packer = self._new()
            return packed
        finally:
            self._busy.release()


_PACKER = _ReusedPacker()
# A child forked while another thread packed would inherit the lock held: it starts afresh.
os.register_at_fork(after_in_child=_PACKER.reset)


def _encode_msgpack(obj: Any) -> bytes:
    return _PACKER.pack(obj)


_ENCODERS: dict[str, Callable[[Any], bytes]] = {
    JSON: _encode_json,
    BSON: _encode_bson,
    MSGPACK: _encode_msgpack,
}


def encode(obj: Any, fmt: str) -> bytes:
    """Encode ``obj`` (dicts, lists, numbers, strings, bytes, numpy arrays) in ``fmt``."""
    return _ENCODERS[fmt](obj)


_INT_MIN, _INT_MAX = -(2**63), 2**64 - 1


class _Refused:
    """Stands in for a number JSON cannot carry, until its place is known."""

    def __init__(self, why: str) -> None:
        self.why = why


#: A run of 19 digits or more that is an integer (not a float's long fraction, ``0.000123...``,
#: nor a float's integer part) may be beyond 64 bits, which orjson would read as a float
#: without a word; the standard parser refuses it, naming the field.
_DIGIT_RUN = re.compile(rb"\d{19}")
_SMALL_BODY = 4096
_DOT, _LOWER_E, _UPPER_E = ord("."), ord("e"), ord("E")


def _has_long_integer(data: bytes | str) -> bool:
    raw = data.encode() if isinstance(data, str) else data
    if len(raw) < _SMALL_BODY and not _DIGIT_RUN.search(raw):
        return False
    # Vectorised (a regex scan of a 2 MB body costs ~40 ms): the runs between non-digits.
    codes = np.frombuffer(raw, np.uint8)
    edges = np.concatenate(([-1], np.flatnonzero((codes < 48) | (codes > 57)), [len(codes)]))
    runs = np.flatnonzero(np.diff(edges) > 19)
    if not runs.size:
        return False
    padded = np.concatenate(([0], codes, [0]))
    before, after = padded[edges[runs] + 1], padded[edges[runs + 1] + 1]
    integer = (before != _DOT) & (after != _DOT) & (after != _LOWER_E) & (after != _UPPER_E)
    return bool(integer.any())


def _loads_json(data: bytes | str) -> Any:
    """orjson when it can say the same (it refuses NaN, Infinity, 1e400 and lone surrogates
    too); the standard parser for the rest and to name what is wrong, and where."""
    if not _has_long_integer(data):  # the standard parser refuses it, naming the field
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError:
            pass
    return _loads_json_strictly(data)


def _loads_json_strictly(data: bytes | str) -> Any:
    refused: list[_Refused] = []

    def constant(name: str) -> Any:
        refused.append(_Refused(f"{name} is not a JSON number (send a finite number)"))
        return refused[-1]

    def floating(text: str) -> Any:
        value = float(text)
        if value in (float("inf"), float("-inf")):
            refused.append(_Refused(f"the number {text[:40]} is too large for a float64"))
            return refused[-1]
        return value

    def integer(text: str) -> Any:
        value = int(text)
        if not _INT_MIN <= value <= _INT_MAX:
            shown = text if len(text) <= 40 else text[:40] + "..."
            refused.append(_Refused(f"the integer {shown} does not fit in 64 bits"))
            return refused[-1]
        return value

    value = json.loads(data, parse_constant=constant, parse_float=floating, parse_int=integer)
    if refused:
        where = find_path(value, lambda v: isinstance(v, _Refused)) or ""
        field = re.split(r"[.\[]", where, maxsplit=1)[0] if where else "body"
        at = f" (at {where})" if where and where != field else ""
        raise InputError(field, refused[0].why + at)
    return value


def find_path(value: Any, bad: Callable[[Any], bool], where: str = "") -> str | None:
    """Where in ``value`` (``a.b[2]``) the first item that is ``bad`` sits; None if none."""
    if bad(value):
        return where
    if isinstance(value, dict):
        for key, item in value.items():
            found = find_path(item, bad, f"{where}.{key}" if where else str(key))
            if found is not None:
                return found
    elif isinstance(value, list):
        for i, item in enumerate(value):
            found = find_path(item, bad, f"{where}[{i}]")
            if found is not None:
                return found
    return None


def decode(data: bytes, fmt: str) -> Any:
    """Decode a body; anything undecodable raises ``MalformedBody`` saying why."""
    try:
        if fmt == JSON:
            return _loads_json(data)
        if fmt == FORM:
            return _decode_form(data)
        if fmt == MSGPACK:
            hook = _msgpack_hook if may_hold_arrays(data) else None
            return msgpack.unpackb(data, object_hook=hook, raw=False, strict_map_key=False)
        if fmt == BSON:
            return _bson_arrays(bson.decode(data))
    except (MalformedBody, InputError):
        raise
    except Exception as exc:  # each library raises its own family of decode errors
        name = {JSON: "JSON", BSON: "BSON", MSGPACK: "msgpack", FORM: "form"}[fmt]
        raise MalformedBody(f"invalid {name}: {exc}") from None
    raise UnsupportedFormat(f"unknown format {fmt!r}")


def _decode_form(data: bytes) -> Any:
    if data.lstrip().startswith((b"{", b"[")):
        return _loads_json(data)
    decoded: dict[str, Any] = {}
    for key, value in urllib.parse.parse_qsl(
        data.decode(), keep_blank_values=True, strict_parsing=True
    ):
        try:
            decoded[key] = _loads_json(value)
        except (json.JSONDecodeError, InputError):
            decoded[key] = value
    return decoded
