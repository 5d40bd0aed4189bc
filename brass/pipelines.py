"""Pipelines, sans-IO: what a ``POST /pipelines`` body means, checked before anything runs.

A pipeline is steps, each a call of a service's method whose inputs are literal values
(``inputs``) or references (``from``) to the pipeline's own inputs (``inputs.NAME``) or to an
earlier step's output (``STEP.OUTPUT``). A step with ``each: "STEP.OUTPUT"`` is applied to
every element of that list or array (``from`` may then name ``each``, the element). The
answer is the ``outputs`` asked for (``STEP.OUTPUT``), by default every output of the last
step::

    {"inputs": {"joints": [...]},
     "steps": [
       {"name": "fk", "service": "example/Kinematics", "method": "forwardKinematics",
        "bindings": {"robot": "robots/PR2"}, "inputs": {"manipulator": "rightarm"},
        "from": {"joints": "inputs.joints"}},
       {"name": "ik", "service": "example/Kinematics", "method": "inverseKinematics",
        "bindings": {"robot": "robots/PR2"}, "inputs": {"manipulator": "rightarm"},
        "from": {"pose": "fk.pose"}}],
     "outputs": ["ik.joints"]}

``parse`` checks the shape of the body and ``check`` every reference against the methods'
specs: an output feeds an input only if its type fits (``fits``). Errors name the field, as
``steps.ik.from.pose``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from brass.errors import InputError
from brass.names import parse_ref
from brass.spec import MethodSpec
from brass.types import Array, ListOf, OptionalOf, Type

__all__ = ["MAX_FAN_OUT", "MAX_STEPS", "Pipeline", "Ref", "Step", "check", "fits", "parse"]

MAX_STEPS = 32
#: The most elements a fan-out step is applied to.
MAX_FAN_OUT = 1000
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}")
_RESERVED = {"inputs", "each"}


@dataclass(frozen=True)
class Ref:
    """Where an input's value comes from: ``source`` is ``"inputs"``, ``"each"`` or a step."""

    source: str
    name: str = ""

    def __str__(self) -> str:
        return self.source if self.source == "each" else f"{self.source}.{self.name}"


@dataclass(frozen=True)
class Step:
    name: str
    service: str
    method: str
    bindings: Mapping[str, str]
    literals: Mapping[str, Any]
    refs: Mapping[str, Ref]
    each: Ref | None = None


@dataclass(frozen=True)
class Pipeline:
    inputs: Mapping[str, Any]
    steps: tuple[Step, ...]
    outputs: tuple[Ref, ...]

    def step(self, name: str) -> Step:
        return next(s for s in self.steps if s.name == name)


def parse(body: Any) -> Pipeline:
    """The pipeline a request body describes; ``InputError`` naming the field otherwise."""
    if not isinstance(body, Mapping):
        raise InputError("pipeline", "the body must be an object with 'steps'")
    unknown = set(body) - {"inputs", "steps", "outputs"}
    if unknown:
        raise InputError(sorted(unknown)[0], "unknown; a pipeline has inputs, steps, outputs")
    inputs = body.get("inputs", {})
    if not isinstance(inputs, Mapping):
        raise InputError("inputs", "must be an object of the pipeline's inputs by name")
    raw_steps = body.get("steps")
    if not isinstance(raw_steps, list) or not raw_steps:
        raise InputError("steps", "must be a non-empty list of steps")
    if len(raw_steps) > MAX_STEPS:
        raise InputError("steps", f"at most {MAX_STEPS} steps, not {len(raw_steps)}")
    steps: list[Step] = []
    for index, raw in enumerate(raw_steps):
        steps.append(_step(raw, index, {s.name for s in steps}, inputs))
    earlier = {s.name for s in steps}
    outputs = body.get("outputs")
    if outputs is None:
        refs: tuple[Ref, ...] = ()
    elif isinstance(outputs, list) and all(isinstance(o, str) for o in outputs) and outputs:
        refs = tuple(_ref(o, "outputs", earlier, inputs, each=False) for o in outputs)
    else:
        raise InputError("outputs", "must be a non-empty list of 'STEP.OUTPUT'")
    return Pipeline(dict(inputs), tuple(steps), refs)


def _step(raw: Any, index: int, earlier: set[str], inputs: Mapping[str, Any]) -> Step:
    where = f"steps[{index}]"
    if not isinstance(raw, Mapping):
        raise InputError(where, "must be an object: name, service, method, ...")
    name = raw.get("name")
    if not isinstance(name, str) or not _NAME.fullmatch(name) or name in _RESERVED:
        raise InputError(f"{where}.name", "a name of letters, digits and _ (not inputs or each)")
    if name in earlier:
        raise InputError(f"{where}.name", f"another step is named {name!r}")
    where = f"steps.{name}"
    unknown = set(raw) - {"name", "service", "method", "bindings", "inputs", "from", "each"}
    if unknown:
        raise InputError(f"{where}.{sorted(unknown)[0]}", "unknown field of a step")
    service, method = raw.get("service"), raw.get("method")
    if not isinstance(service, str):
        raise InputError(f"{where}.service", "the service to call, as ns/Name[@version]")
    parse_ref(service, f"{where}.service")
    if not isinstance(method, str) or not method:
        raise InputError(f"{where}.method", "the method to call")
    bindings = raw.get("bindings", {})
    if not isinstance(bindings, Mapping) or not all(isinstance(v, str) for v in bindings.values()):
        raise InputError(f"{where}.bindings", "an object of data resource -> dataset")
    literals = raw.get("inputs", {})
    if not isinstance(literals, Mapping):
        raise InputError(f"{where}.inputs", "an object of input values by name")
    each = None
    if raw.get("each") is not None:
        if not isinstance(raw["each"], str):
            raise InputError(f"{where}.each", "the list to apply the step to, as STEP.OUTPUT")
        each = _ref(raw["each"], f"{where}.each", earlier, inputs, each=False)
    froms = raw.get("from", {})
    if not isinstance(froms, Mapping) or not all(isinstance(v, str) for v in froms.values()):
        raise InputError(f"{where}.from", "an object of input -> 'STEP.OUTPUT' or 'inputs.NAME'")
    refs = {
        key: _ref(text, f"{where}.from.{key}", earlier, inputs, each=each is not None)
        for key, text in froms.items()
    }
    both = set(refs) & set(literals)
    if both:
        raise InputError(f"{where}.from.{sorted(both)[0]}", "given in inputs too")
    return Step(name, service, method, dict(bindings), dict(literals), refs, each)


def _ref(text: str, field: str, earlier: set[str], inputs: Mapping[str, Any], each: bool) -> Ref:
    if text == "each":
        if not each:
            raise InputError(field, "'each' is the element of a step with 'each'")
        return Ref("each")
    source, dot, name = text.partition(".")
    if not dot or not name:
        raise InputError(field, f"{text!r}: a reference is STEP.OUTPUT or inputs.NAME")
    if source == "inputs":
        if name not in inputs:
            raise InputError(field, f"the pipeline has no input {name!r}")
    elif source not in earlier:
        raise InputError(field, f"{source!r} is no earlier step")
    return Ref(source, name)


def check(pipeline: Pipeline, methods: Mapping[str, MethodSpec]) -> None:
    """Every reference against the specs (``methods``: step name -> its method's spec):
    outputs that exist, inputs that exist, types that fit, nothing required left out, and
    literal inputs valid."""
    for step in pipeline.steps:
        method = methods[step.name]
        where = f"steps.{step.name}"
        takes = {i.name: i for i in method.inputs}
        element: Type | None = None
        if step.each is not None:
            element = _element(_output(step.each, methods, f"{where}.each"), f"{where}.each")
        for key, value in step.literals.items():
            if key not in takes:
                raise InputError(f"{where}.inputs.{key}", _unknown_input(method))
            takes[key].type.coerce(value, f"{where}.inputs.{key}")
        for key, ref in step.refs.items():
            if key not in takes:
                raise InputError(f"{where}.from.{key}", _unknown_input(method))
            if ref.source == "inputs":
                takes[key].type.coerce(pipeline.inputs[ref.name], f"{where}.from.{key}")
                continue
            source = element if ref.source == "each" else _output(ref, methods, where)
            assert source is not None
            if not fits(source, takes[key].type):
                raise InputError(
                    f"{where}.from.{key}",
                    f"{ref} is {source.expected()}; {key} takes {takes[key].type.expected()}",
                )
        given = set(step.literals) | set(step.refs)
        missing = [i.name for i in method.inputs if i.required and i.name not in given]
        if missing:
            raise InputError(f"{where}.inputs.{missing[0]}", "required, and given by nothing")
    for ref in pipeline.outputs:
        _output(ref, methods, "outputs")


def _unknown_input(method: MethodSpec) -> str:
    names = ", ".join(i.name for i in method.inputs) or "no inputs"
    return f"unknown input; {method.name} takes {names}"


def _output(ref: Ref, methods: Mapping[str, MethodSpec], field: str) -> Type:
    if ref.source == "inputs":
        raise InputError(field, "name a step's output here, not a pipeline input")
    method = methods[ref.source]
    for output in method.outputs:
        if output.name == ref.name:
            return output.type
    names = ", ".join(o.name for o in method.outputs) or "none"
    raise InputError(field, f"{ref.source} ({method.name}) has no output {ref.name!r} ({names})")


def _element(kind: Type, field: str) -> Type:
    """The type of one element of a list or array output (what ``each`` is)."""
    if isinstance(kind, ListOf):
        return kind.items
    if isinstance(kind, Array) and kind.shape is not None and len(kind.shape) >= 1:
        return Array(kind.dtype, tuple(kind.shape[1:]) or None)
    if getattr(kind, "kind", "") == "any":  # Value: the run decides
        return kind
    raise InputError(field, f"{kind.expected()} is not a list to apply a step to")


def fits(source: Type, target: Type) -> bool:
    """Whether every value of type ``source`` is a valid ``target`` (``Value`` fits anything
    and takes anything; what only the values decide is checked when the step runs)."""
    while isinstance(target, OptionalOf):
        target = target.inner
    while isinstance(source, OptionalOf):
        source = source.inner
    kinds = getattr(source, "kind", ""), getattr(target, "kind", "")
    if "any" in kinds:  # Value
        return True
    if isinstance(source, Array) and isinstance(target, Array):
        numeric = {"float64", "float32", "int64", "int32", "uint8"}
        same = source.dtype == target.dtype or (
            target.dtype.startswith("float") and source.dtype in numeric
        )
        if target.kind in ("pose", "image") and source.kind != target.kind:
            same = same and source.kind == "array"  # the values decide (a 4x4 may be rigid)
        return same and _shapes_fit(source.shape, target.shape)
    if isinstance(source, ListOf) and isinstance(target, ListOf):
        return fits(source.items, target.items)
    if kinds == ("int", "float"):
        return True
    return kinds[0] == kinds[1] and source.descriptor() == target.descriptor()


def _shapes_fit(source: Any, target: Any) -> bool:
    if source is None or target is None:
        return True
    return len(source) == len(target) and all(
        a is None or b is None or a == b for a, b in zip(source, target, strict=True)
    )
