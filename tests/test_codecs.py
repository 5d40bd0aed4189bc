"""Round trips of every type through every wire format (property-based)."""

from __future__ import annotations

import os

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from brass import (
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
    codecs,
)
from brass.errors import InputError, MalformedBody, UnsupportedFormat

FORMATS = [codecs.JSON, codecs.BSON, codecs.MSGPACK]
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
int64 = st.integers(min_value=-(2**63), max_value=2**63 - 1)
# BSON cannot carry a NUL in an object's keys (they are C strings).
keys = st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=5
)


def rotations() -> st.SearchStrategy[np.ndarray]:
    def build(q: list[float], t: list[float]) -> np.ndarray:
        w, x, y, z = np.array(q) / np.linalg.norm(q)
        pose = np.eye(4)
        pose[:3, :3] = [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
        pose[:3, 3] = t
        return pose

    unit = st.floats(-1, 1).filter(lambda v: abs(v) > 1e-3)
    return st.builds(
        build,
        st.lists(unit, min_size=4, max_size=4),
        st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3),
    )


def arrays(dtype: str, shape: st.SearchStrategy[tuple[int, ...]]) -> st.SearchStrategy[np.ndarray]:
    elements = finite if dtype.startswith("float") else st.integers(-(2**31), 2**31)
    return hnp.arrays(dtype, shape, elements=elements)


CASES = [
    (String, st.text()),
    (Int, int64),
    (Float, finite),
    (Bool, st.booleans()),
    (Bytes, st.binary()),
    (Float[...], arrays("float64", hnp.array_shapes(min_dims=0, max_dims=3, min_side=0))),
    (Float[3], arrays("float64", st.just((3,)))),
    (Int[...], arrays("int64", hnp.array_shapes(min_dims=1, max_dims=2))),
    (Pose, rotations()),
    (PointCloud, arrays("float64", st.tuples(st.integers(0, 20), st.just(3)))),
    (Polygon, arrays("float64", st.tuples(st.integers(3, 20), st.just(2)))),
    (Image, hnp.arrays("uint8", st.tuples(st.integers(1, 8), st.integers(1, 8), st.just(3)))),
    (List[Float], st.lists(finite, max_size=10)),
    (Optional[Float], st.none() | finite),
    (
        Value,
        st.recursive(
            st.none() | st.booleans() | int64 | finite | st.text(),
            lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=4),
            max_leaves=10,
        ),
    ),
    (
        Record("R", name=String, pose=Pose),
        st.fixed_dictionaries({"name": st.text(), "pose": rotations()}),
    ),
]


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b) and type(a) is type(b)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize(("kind", "values"), CASES, ids=[repr(c[0]) for c in CASES])
def test_round_trip(fmt, kind, values):
    @settings(max_examples=40, deadline=None)
    @given(values)
    def check(value):
        sent = kind.coerce(value, "x")
        received = kind.coerce(codecs.decode(codecs.encode({"x": sent}, fmt), fmt)["x"], "x")
        if fmt == codecs.JSON and isinstance(sent, np.ndarray) and sent.size == 0:
            # Nested lists cannot tell shape (0, 0) from (0,): documented in brass.codecs.
            assert received.size == 0
            return
        assert _equal(sent, received)

    check()


def test_binary_formats_carry_arrays_as_raw_little_endian_bytes():
    array = np.arange(6, dtype=">f8").reshape(2, 3)
    for fmt in (codecs.MSGPACK, codecs.BSON):
        decoded = codecs.decode(codecs.encode({"a": array}, fmt), fmt)["a"]
        assert isinstance(decoded, np.ndarray) and decoded.shape == (2, 3)
        assert np.array_equal(decoded, array) and decoded.flags.writeable
    raw = codecs.encode({"a": np.array([1.0])}, codecs.MSGPACK)
    assert np.float64(1.0).tobytes() in raw  # little-endian bytes, not a list of numbers


def test_the_kept_msgpack_packer_packs_as_a_fresh_one():
    import threading

    fresh = msgpack.Packer(default=codecs._binary_default, use_bin_type=True)
    value = {"a": 1, "b": [1.5, "x"], "c": np.arange(3)}
    assert codecs.encode(value, codecs.MSGPACK) == fresh.pack(value)
    with pytest.raises(TypeError):  # a value it cannot pack leaves nothing behind
        codecs.encode({"a": object()}, codecs.MSGPACK)
    assert codecs.encode(value, codecs.MSGPACK) == fresh.pack(value)
    big = {"data": b"\0" * (3 << 20)}  # past what it keeps: a new packer after it
    kept = codecs._PACKER._packer
    assert codecs.decode(codecs.encode(big, codecs.MSGPACK), codecs.MSGPACK) == big
    assert codecs._PACKER._packer is not kept
    with codecs._PACKER._busy:  # busy (another thread, or a packing inside it): one of its own
        assert codecs.encode(value, codecs.MSGPACK) == fresh.pack(value)
        pid = os.fork()  # a child forked meanwhile has its own, free
        if pid == 0:
            os._exit(0 if codecs._PACKER._busy.acquire(blocking=False) else 1)
        assert os.waitpid(pid, 0)[1] == 0
    # Threads at once: each gets its own value's bytes (the busy packer is not shared).
    wanted = {i: fresh.pack({"i": i, "pad": "x" * i}) for i in range(64)}
    wrong: list[int] = []

    def pack(i: int) -> None:
        for _ in range(200):
            if codecs.encode({"i": i, "pad": "x" * i}, codecs.MSGPACK) != wanted[i]:
                wrong.append(i)

    threads = [threading.Thread(target=pack, args=(i,)) for i in range(64)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert wrong == []


def test_bad_bodies_are_malformed_not_crashes():
    with pytest.raises(MalformedBody, match="invalid JSON"):
        codecs.decode(b"{", codecs.JSON)
    with pytest.raises(MalformedBody, match="invalid msgpack"):
        codecs.decode(b"\xc1", codecs.MSGPACK)
    with pytest.raises(MalformedBody, match="invalid BSON"):
        codecs.decode(b"\x05\x00", codecs.BSON)
    short = {"a": {"__ndarray__": "float64", "shape": [3], "data": b"\x00" * 8}}
    with pytest.raises(MalformedBody, match="do not fill"):
        codecs.decode(codecs.encode(short, codecs.MSGPACK), codecs.MSGPACK)
    evil = {"a": {"__ndarray__": "object", "shape": [1], "data": b"\x00" * 8}}
    with pytest.raises(MalformedBody, match="bad array"):
        codecs.decode(codecs.encode(evil, codecs.MSGPACK), codecs.MSGPACK)


def test_format_negotiation():
    assert codecs.format_for_content_type(None) == codecs.JSON
    assert codecs.format_for_content_type("application/msgpack; charset=x") == codecs.MSGPACK
    with pytest.raises(UnsupportedFormat):
        codecs.format_for_content_type("text/html")
    accept = "application/json;q=0.5, application/bson"
    assert codecs.format_for_accept(accept, codecs.JSON) == codecs.BSON
    assert codecs.format_for_accept("*/*", codecs.MSGPACK) == codecs.MSGPACK
    with pytest.raises(UnsupportedFormat):
        codecs.format_for_accept("text/html", codecs.JSON)


def test_curl_style_form_bodies():
    assert codecs.decode(b'{"value": 1}', codecs.FORM) == {"value": 1}
    assert codecs.decode(b"value=3&name=abc", codecs.FORM) == {"value": 3, "name": "abc"}


def test_json_fast_path_says_what_the_strict_parser_says():
    """orjson reads large bodies; it must agree with the standard parser on every value and
    never let through what the strict parser refuses (an integer beyond 64 bits it would read
    as a float, NaN, 1e400), however deep in a large body."""
    floats = np.random.default_rng(3).normal(size=(2000, 9)) * 10.0 ** np.arange(-6, 3)
    body = codecs.encode({"value": floats, "n": 2**64 - 1, "big": 1e300}, codecs.JSON)
    assert len(body) > 4096
    fast = codecs.decode(body, codecs.JSON)
    strict = codecs._loads_json_strictly(body)
    assert fast == strict and np.array_equal(np.asarray(fast["value"]), floats)
    padding = b'"pad": "' + b"x" * 5000 + b'", '
    for bad, reason in [
        (b"18446744073709551616", "does not fit in 64 bits"),
        (b"[1, -9223372036854775809]", "does not fit in 64 bits"),
        (b"NaN", "not a JSON number"),
        (b"1e400", "too large"),
    ]:
        with pytest.raises(InputError, match=reason) as info:
            codecs.decode(b"{" + padding + b'"deep": {"x": ' + bad + b"}}", codecs.JSON)
        assert info.value.field == "deep"
    # A float with a long fraction or integer part is a float, not a refused integer.
    assert codecs.decode(b'{"a": 0.0001234567890123456789}', codecs.JSON)["a"] > 0
    assert codecs.decode(b'{"a": 12345678901234567890123.5}', codecs.JSON)["a"] > 1e22
