"""The types: coercion, errors naming the field, JSON Schema, and rebuilding from schemas."""

from __future__ import annotations

import numpy as np
import pytest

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
)
from brass.errors import InputError
from brass.types import Array, from_schema

ALL_TYPES = [
    String,
    Int,
    Float,
    Bool,
    Bytes,
    Float[...],
    Float[3],
    Float[4, 4],
    Int[...],
    Float[None, 3],
    Pose,
    Image,
    PointCloud,
    Polygon,
    List[Float],
    List[Float[3]],
    Optional[String],
    Record("Obstacle", kind=String, pose=Pose, radius=Optional[Float]),
]


@pytest.mark.parametrize("kind", ALL_TYPES, ids=repr)
def test_schema_rebuilds_an_equal_type(kind):
    schema = kind.schema()
    assert "x-brass" in schema
    assert from_schema(schema) == kind


def test_arrays_coerce_lists_to_the_declared_dtype_and_shape():
    joints = Float[...].coerce([1, 2, 3], "joints")
    assert joints.dtype == np.float64 and joints.shape == (3,)
    assert Float[4, 4].coerce(np.eye(4, dtype=np.float32), "m").dtype == np.float64
    assert Int[...].coerce([1.0, 2.0], "n").dtype == np.int64
    assert Float[None, 3].coerce([[1, 2, 3], [4, 5, 6]], "p").shape == (2, 3)


@pytest.mark.parametrize(
    ("kind", "value", "words"),
    [
        (Float[3], [1, 2], "shape (2,)"),
        (Float[4, 4], [[1, 2], [3, 4]], "shape (4, 4)"),
        (Float[...], [1, "a"], "strings"),
        (Float[...], [[1], [2, 3]], "uneven"),
        (Float[...], [1, float("nan")], "finite"),
        (Float, float("inf"), "finite"),
        (Float, "1.0", "a string"),
        (Float, True, "a boolean"),
        (Int, 1.5, "an integer"),
        (Int[...], [1.5], "non-integer"),
        (String, 3, "a number"),
        (Bool, 1, "a boolean"),
        (Bytes, "not base64!", "base64"),
        (Polygon, [[0, 0], [1, 1]], "at least 3"),
        (PointCloud, [[0, 0]], "shape (1, 2)"),
        (Image, [[300]], "image"),
        (List[Float], 3, "a list"),
    ],
)
def test_bad_values_name_the_field_and_say_why(kind, value, words):
    with pytest.raises(InputError) as info:
        kind.coerce(value, "x")
    assert info.value.field == "x"
    assert words in info.value.message


def test_pose_must_be_a_rigid_transform():
    assert np.array_equal(Pose.coerce(np.eye(4).tolist(), "pose"), np.eye(4))
    skewed = np.eye(4)
    skewed[0, 1] = 0.5
    with pytest.raises(InputError, match="rotation"):
        Pose.coerce(skewed, "pose")
    mirrored = np.diag([-1.0, 1, 1, 1])
    with pytest.raises(InputError, match="determinant"):
        Pose.coerce(mirrored, "pose")
    bottom = np.eye(4)
    bottom[3, 0] = 1
    with pytest.raises(InputError, match="last row"):
        Pose.coerce(bottom, "pose")


def test_records_check_fields_by_path():
    obstacle = Record("Obstacle", kind=String, size=Float[3], radius=Optional[Float])
    value = obstacle.coerce({"kind": "box", "size": [1, 2, 3]}, "obstacles[0]")
    assert value["radius"] is None and value["size"].dtype == np.float64
    with pytest.raises(InputError) as info:
        List[obstacle].coerce([{"kind": "box", "size": [1, 2, 3]}, {"kind": "box"}], "obstacles")
    assert info.value.field == "obstacles[1].size"
    with pytest.raises(InputError) as info:
        obstacle.coerce({"kind": "box", "size": [1, 2, 3], "colour": "red"}, "o")
    assert info.value.field == "o.colour"


def test_bytes_accept_base64_from_json():
    assert Bytes.coerce("aGVsbG8=", "b") == b"hello"
    assert Bytes.coerce(b"\x00\x01", "b") == b"\x00\x01"


def test_array_dimensions_must_be_valid():
    with pytest.raises(TypeError):
        Float[-1]
    assert Array("uint8", (2,)).coerce([1, 2], "a").dtype == np.uint8
