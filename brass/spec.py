"""A service's spec, parsed: what the gateway, the worker and the client check calls against.

The spec is plain JSON (``brass.service.spec_of``); ``ServiceSpec.parse`` rebuilds the types
from it, so no side needs the service's code to validate a call.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from brass.errors import InputError, MalformedBody, MethodNotFound
from brass.types import Type, from_schema

__all__ = ["InputSpec", "MethodSpec", "OutputSpec", "ServiceSpec"]

_NO_DEFAULT = object()


@dataclass(frozen=True)
class InputSpec:
    name: str
    type: Type
    doc: str
    required: bool
    default: Any = None


@dataclass(frozen=True)
class OutputSpec:
    name: str
    type: Type
    doc: str


@dataclass(frozen=True)
class MethodSpec:
    name: str
    doc: str
    inputs: tuple[InputSpec, ...]
    outputs: tuple[OutputSpec, ...]
    #: The inputs' names (derived: checked against on every call).
    input_names: frozenset[str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "input_names", frozenset(i.name for i in self.inputs))

    def validate_inputs(self, raw: Any) -> dict[str, Any]:
        """Check and coerce a decoded body of inputs by name; errors name the field."""
        # ``type(...) is dict`` first: a decoded body is one, and ``isinstance`` against the
        # ``Mapping`` ABC costs a call into ``abc`` (twice a call, in a worker on our VM).
        if type(raw) is not dict and not isinstance(raw, Mapping):
            raise MalformedBody("the body must be an object of inputs by name")
        known = self.input_names
        for key in raw:
            if key not in known:
                names = ", ".join(i.name for i in self.inputs) or "no inputs"
                raise InputError(str(key), f"unknown input; {self.name} takes {names}")
        values: dict[str, Any] = {}
        for spec in self.inputs:
            if spec.name in raw:
                values[spec.name] = spec.type.coerce(raw[spec.name], spec.name)
            elif spec.required:
                raise InputError(
                    spec.name,
                    f"missing; expected {spec.type.expected()}",
                    expected=spec.type.expected(),
                )
            else:
                default = spec.default
                values[spec.name] = (
                    None if default is None else spec.type.coerce(default, spec.name)
                )
        return values

    def bind_arguments(self, args: tuple[Any, ...], kwargs: Mapping[str, Any]) -> dict[str, Any]:
        """Positional and keyword arguments of a client call, as inputs by name."""
        if len(args) > len(self.inputs):
            raise InputError(
                "", f"{self.name} takes {len(self.inputs)} inputs, {len(args)} were given"
            )
        values = {spec.name: value for spec, value in zip(self.inputs, args, strict=False)}
        for key, value in kwargs.items():
            if key in values:
                raise InputError(key, "given both by position and by name")
            values[key] = value
        return values

    def outputs_from_return(self, returned: Any) -> dict[str, Any]:
        """Map a method's return value onto its declared outputs, checking each."""
        if not self.outputs:
            return {}
        if len(self.outputs) == 1:
            only = self.outputs[0]
            is_map = type(returned) is dict or isinstance(returned, Mapping)
            if is_map and set(returned) == {only.name}:
                returned = returned[only.name]
            return {only.name: only.type.coerce(returned, f"output {only.name}")}
        names = [o.name for o in self.outputs]
        if isinstance(returned, Mapping):
            missing = [n for n in names if n not in returned]
            if missing:
                raise InputError(f"output {missing[0]}", "not returned by the method")
            values = [returned[n] for n in names]
        elif isinstance(returned, (tuple, list)) and len(returned) == len(names):
            values = list(returned)
        else:
            raise InputError(
                "outputs", f"the method must return a dict or a tuple of {', '.join(names)}"
            )
        return {
            o.name: o.type.coerce(v, f"output {o.name}")
            for o, v in zip(self.outputs, values, strict=True)
        }

    def outputs_from_wire(self, raw: Mapping[str, Any]) -> dict[str, Any]:
        """Client side: coerce a decoded response (JSON lists back into arrays)."""
        return {
            o.name: o.type.coerce(raw[o.name], o.name) if raw.get(o.name) is not None else None
            for o in self.outputs
        }


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    version: int
    doc: str
    class_name: str
    data_resources: tuple[dict[str, str], ...]
    methods: Mapping[str, MethodSpec]
    raw: Mapping[str, Any]

    @classmethod
    def parse(cls, raw: Mapping[str, Any], name: str = "", version: int = 0) -> ServiceSpec:
        methods = {}
        for method_name, method in raw["methods"].items():
            inputs = tuple(
                InputSpec(
                    i["name"],
                    from_schema(i["schema"]),
                    i.get("doc", ""),
                    bool(i.get("required", True)),
                    i.get("default"),
                )
                for i in method["inputs"]
            )
            outputs = tuple(
                OutputSpec(o["name"], from_schema(o["schema"]), o.get("doc", ""))
                for o in method["outputs"]
            )
            methods[method_name] = MethodSpec(method_name, method.get("doc", ""), inputs, outputs)
        return cls(
            name=name,
            version=version,
            doc=raw.get("doc", ""),
            class_name=raw.get("class", ""),
            data_resources=tuple(raw.get("data_resources", [])),
            methods=methods,
            raw=raw,
        )

    def method(self, name: str) -> MethodSpec:
        try:
            return self.methods[name]
        except KeyError:
            raise MethodNotFound(
                f"{self.name or self.class_name} has no method {name!r}; "
                f"its methods are {', '.join(self.methods) or 'none'}",
                method=name,
                methods=list(self.methods),
            ) from None

    @property
    def resource_names(self) -> list[str]:
        return [r["name"] for r in self.data_resources]

    @property
    def binding_defaults(self) -> dict[str, str]:
        """The dataset each data resource with a default is bound to when a call binds none."""
        return {r["name"]: r["default"] for r in self.data_resources if r.get("default")}
