"""Proxy objects whose methods mirror a remote service's, built from its description.

Each method has the real signature and docstring of the remote one (``help(service)`` works).
Inputs are checked locally before they are sent; one output comes back as the value, several
as a named tuple. ``method.submit(...)`` returns a call handle (``brass_client.calls``): a
``concurrent.futures.Future`` with ``call_id``, ``status()``, ``progress`` and a remote
``cancel()``; on the asyncio proxy, ``await method.submit(...)`` gives an ``AsyncCall``.
"""

from __future__ import annotations

import inspect
from collections import namedtuple
from collections.abc import Callable
from typing import Any

from brass.errors import InputError
from brass.spec import MethodSpec, ServiceSpec
from brass_client.calls import AsyncCall, Call
from brass_client.transport import AsyncTransport, Transport

__all__ = ["AsyncServiceProxy", "ServiceProxy"]


def _signature(method: MethodSpec) -> inspect.Signature:
    params = [
        inspect.Parameter(
            spec.name,
            inspect.Parameter.POSITIONAL_OR_KEYWORD,
            default=inspect.Parameter.empty if spec.required else spec.default,
        )
        for spec in method.inputs
    ]
    params.append(inspect.Parameter("_timeout_s", inspect.Parameter.KEYWORD_ONLY, default=None))
    return inspect.Signature(params)


def _docstring(service: ServiceSpec, method: MethodSpec) -> str:
    lines = [method.doc or f"{method.name} of {service.name}.", ""]
    if method.inputs:
        lines.append("Inputs:")
        lines += [
            f"    {i.name}: {i.type.expected()}" + (f" -- {i.doc}" if i.doc else "")
            for i in method.inputs
        ]
    if method.outputs:
        lines.append("Outputs:")
        lines += [
            f"    {o.name}: {o.type.expected()}" + (f" -- {o.doc}" if o.doc else "")
            for o in method.outputs
        ]
    lines.append("_timeout_s: deadline of this call in seconds (default: the server's)")
    return "\n".join(lines)


def _check_bindings(spec: ServiceSpec, bindings: dict[str, str]) -> None:
    """Refuse at once what no call could use: an unknown keyword (often a misspelt option,
    which ``connect`` would otherwise take for a binding), or a data resource left unbound."""
    names = spec.resource_names
    for key, value in bindings.items():
        if key not in names:
            has = ", ".join(names) or "none"
            raise InputError(
                key,
                f"not a data resource of {spec.name} (it has {has}); the options of connect "
                "are format, timeout_s, url and api_key",
            )
        if not isinstance(value, str):
            raise InputError(key, f"bind it to a dataset name, as 'robots/PR2', not {value!r}")
    for name in names:
        if name not in bindings and name not in spec.binding_defaults:
            raise InputError(
                name,
                f"data resource of {spec.name} not bound: connect(..., {name}='namespace/dataset')",
            )


class _Base:
    def __init__(
        self,
        transport: Transport | AsyncTransport,  # each subclass narrows _transport
        description: dict[str, Any],
        bindings: dict[str, str],
        timeout_s: float | None,
    ) -> None:
        self._transport = transport
        self._description = description
        self._name = str(description["name"])
        self._version = int(description["version"])
        self._spec = ServiceSpec.parse(description, self._name, self._version)
        _check_bindings(self._spec, bindings)
        # Defaults too: calls through the cluster (no gateway to fill them in) need them.
        self._bindings = {**self._spec.binding_defaults, **bindings}
        self._timeout_s = timeout_s
        self._target = f"{self._name}@{self._version}"
        self.__doc__ = self._spec.doc
        for name, method in self._spec.methods.items():
            setattr(self, name, self._make_method(method))

    def _make_method(self, method: MethodSpec) -> Callable[..., Any]:
        raise NotImplementedError

    def _prepare(
        self, method: MethodSpec, args: tuple[Any, ...], kwargs: dict[str, Any]
    ) -> tuple[dict[str, Any], float | None]:
        timeout_s = kwargs.pop("_timeout_s", None) or self._timeout_s
        return method.validate_inputs(method.bind_arguments(args, kwargs)), timeout_s

    def _unpack(self, method: MethodSpec, raw: dict[str, Any]) -> Any:
        outputs = method.outputs_from_wire(raw)
        if not method.outputs:
            return None
        if len(method.outputs) == 1:
            return outputs[method.outputs[0].name]
        return _tuple_type(method)(**outputs)

    @property
    def name(self) -> str:
        return self._name

    @property
    def version(self) -> int:
        return self._version

    @property
    def spec(self) -> ServiceSpec:
        return self._spec

    def __repr__(self) -> str:
        bound = "".join(f" {k}={v}" for k, v in self._bindings.items())
        return f"<brass service {self._target}{bound}: {', '.join(self._spec.methods)}>"

    def __dir__(self) -> list[str]:
        return sorted(set(super().__dir__()) | set(self._spec.methods))


_TUPLES: dict[tuple[str, ...], type] = {}


def _tuple_type(method: MethodSpec) -> type:
    names = tuple(o.name for o in method.outputs)
    if names not in _TUPLES:
        _TUPLES[names] = namedtuple(f"{method.name}_result", names)
    return _TUPLES[names]


class ServiceProxy(_Base):
    """A remote service; each method call blocks until its result."""

    _transport: Transport

    def _make_method(self, method: MethodSpec) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            inputs, timeout_s = self._prepare(method, args, kwargs)
            raw = self._transport.call(self._target, method.name, inputs, self._bindings, timeout_s)
            return self._unpack(method, raw)

        def submit(*args: Any, **kwargs: Any) -> Call:
            inputs, timeout_s = self._prepare(method, args, kwargs)
            remote = self._transport.submit(
                self._target, method.name, inputs, self._bindings, timeout_s
            )
            return Call(remote, lambda raw: self._unpack(method, raw))

        call.__name__ = call.__qualname__ = method.name
        call.__doc__ = _docstring(self._spec, method)
        call.__signature__ = _signature(method)  # type: ignore[attr-defined]
        call.submit = submit  # type: ignore[attr-defined]
        return call


class AsyncServiceProxy(_Base):
    """A remote service whose methods are coroutines: many calls can be in flight."""

    _transport: AsyncTransport

    def _make_method(self, method: MethodSpec) -> Callable[..., Any]:
        async def call(*args: Any, **kwargs: Any) -> Any:
            inputs, timeout_s = self._prepare(method, args, kwargs)
            raw = await self._transport.call(
                self._target, method.name, inputs, self._bindings, timeout_s
            )
            return self._unpack(method, raw)

        async def submit(*args: Any, **kwargs: Any) -> AsyncCall:
            inputs, timeout_s = self._prepare(method, args, kwargs)
            transport = self._transport
            call_id = await transport.submit(
                self._target, method.name, inputs, self._bindings, timeout_s
            )
            return AsyncCall(
                call_id,
                lambda wait_s: transport.call_status(call_id, wait_s),
                lambda: transport.cancel(call_id),
                lambda raw: self._unpack(method, raw),
            )

        call.__name__ = call.__qualname__ = method.name
        call.__doc__ = _docstring(self._spec, method)
        call.__signature__ = _signature(method)  # type: ignore[attr-defined]
        call.submit = submit  # type: ignore[attr-defined]
        return call

    async def aclose(self) -> None:
        await self._transport.aclose()
