"""Spec derivation from a decorated class, and validation of calls against the parsed spec."""

from __future__ import annotations

import numpy as np
import pytest

from brass import (
    Float,
    Int,
    Pose,
    Service,
    String,
    data_resource,
    input,
    output,
    shutdown,
    startup,
)
from brass.errors import InputError, MalformedBody, MethodNotFound
from brass.service import shutdown_hooks, spec_of, startup_hooks
from brass.spec import ServiceSpec


@data_resource("robot", type="binary")
@data_resource("scene", mode="rw")
class Kinematics(Service):
    """Kinematics of a robot."""

    @startup
    def load(self):
        self.loaded = True

    @shutdown
    def unload(self):
        pass

    @input(String, "manipulator", doc="which arm")
    @input(Float[...], "joints")
    @input(Int, "iterations", default=10)
    @output(Pose, "pose")
    def forwardKinematics(self, **inputs):
        """Pose of the tip.

        More words."""
        return np.eye(4)

    @input(Float, "x")
    @output(Float, "double")
    @output(Float, "half")
    def split(self, x):
        return {"half": x / 2, "double": 2 * x}

    def helper(self):
        return "not a method of the service"


def test_spec_lists_methods_inputs_in_written_order_and_docs():
    spec = spec_of(Kinematics)
    assert spec["class"] == "Kinematics" and spec["doc"] == "Kinematics of a robot."
    assert set(spec["methods"]) == {"forwardKinematics", "split"}
    fk = spec["methods"]["forwardKinematics"]
    assert [i["name"] for i in fk["inputs"]] == ["manipulator", "joints", "iterations"]
    assert fk["inputs"][0]["doc"] == "which arm"
    assert fk["inputs"][2] == {**fk["inputs"][2], "required": False, "default": 10}
    assert fk["doc"] == "Pose of the tip.\n\nMore words."
    assert fk["outputs"][0]["schema"]["x-brass"] == {"kind": "pose"}
    assert [o["name"] for o in spec["methods"]["split"]["outputs"]] == ["double", "half"]
    assert spec["data_resources"] == [
        {"name": "robot", "type": "binary", "mode": "r"},
        {"name": "scene", "type": "binary", "mode": "rw"},
    ]
    assert startup_hooks(Kinematics) == ["load"] and shutdown_hooks(Kinematics) == ["unload"]


def test_decorators_only_attach_metadata():
    # Nothing was registered anywhere: the class is still a plain class, its methods callable.
    assert Kinematics().split(4) == {"half": 2, "double": 8}


def test_parsed_spec_validates_and_fills_defaults():
    method = ServiceSpec.parse(spec_of(Kinematics), "example/Kinematics", 1).method(
        "forwardKinematics"
    )
    values = method.validate_inputs({"manipulator": "arm", "joints": [0, 1]})
    assert values["iterations"] == 10 and values["joints"].dtype == np.float64
    with pytest.raises(InputError, match="joints: missing"):
        method.validate_inputs({"manipulator": "arm"})
    with pytest.raises(InputError) as info:
        method.validate_inputs({"manipulator": "arm", "joints": [], "jionts": []})
    assert info.value.field == "jionts" and "forwardKinematics takes" in info.value.message
    with pytest.raises(MalformedBody):
        method.validate_inputs([1, 2])


def test_unknown_method_lists_the_methods():
    spec = ServiceSpec.parse(spec_of(Kinematics), "example/Kinematics", 1)
    with pytest.raises(MethodNotFound, match="forwardKinematics, split"):
        spec.method("inverse")


def test_outputs_from_return_values():
    spec = ServiceSpec.parse(spec_of(Kinematics), "example/Kinematics", 1)
    assert spec.method("split").outputs_from_return((2.0, 0.5)) == {"double": 2.0, "half": 0.5}
    assert spec.method("split").outputs_from_return({"half": 1, "double": 4}) == {
        "double": 4.0,
        "half": 1.0,
    }
    with pytest.raises(InputError, match="output pose"):
        spec.method("forwardKinematics").outputs_from_return(np.zeros((3, 3)))


def test_declaration_mistakes_fail_at_import():
    with pytest.raises(TypeError, match="brass type"):
        input(int, "x")  # type: ignore[arg-type]
    with pytest.raises(InputError):
        input(Int, "x", default="three")
    with pytest.raises(TypeError, match="mode"):
        data_resource("robot", mode="w")
    with pytest.raises(TypeError, match="twice"):

        class Twice(Service):
            @input(Int, "x")
            @input(Int, "x")
            def f(self, x):
                pass
