"""Running pipelines (``brass.pipelines``) in the gateway: ``POST /pipelines``,
``GET /pipelines/{id}``, ``DELETE /pipelines/{id}``.

Every step is a call like any other (its own queue, worker, deadline and record), made by the
gateway that took the pipeline: a step's outputs come back to it through Valkey and go on
to the next step's inputs, never to the client. The pipeline's record (``protocol
.pipeline_key``) holds each step's status and call id, and the final outputs or error; any
gateway reads it, and a cancellation through any gateway sets its ``cancel`` field, which the
running gateway sees within 0.1 s: the running step's call is cancelled, the rest skipped.

A pipeline runs in the gateway that took it: if that gateway stops, the pipeline ends there
(its running step, an ordinary call, still finishes).
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from brass import codecs, core, pipelines
from brass import protocol as p
from brass.errors import (
    BrassError,
    CallCancelled,
    CallNotFound,
    DeadlineExceeded,
    GatewayStopping,
    InputError,
    TooManyRequests,
)
from brass.keys import Principal
from brass.names import parse_ref
from brass.pipelines import Pipeline, Ref, Step
from brass.spec import MethodSpec

if TYPE_CHECKING:  # the gateway holds a runner
    from brass_server.gateway import Gateway

__all__ = ["PipelineRunner", "Run"]

log = logging.getLogger("brass.gateway")

_CANCEL_POLL_S = 0.1
#: Calls of one fan-out step in flight at once.
_FAN_OUT_AT_ONCE = 64
SKIPPED = "skipped"


class StepFailed(BrassError):
    """A step's call failed: the pipeline's error names the step, and holds the step's own
    error (``cause``)."""

    status = 502


class _Planned:
    """A checked pipeline, with each step's service version, method and resolved bindings."""

    def __init__(self, pipeline: Pipeline) -> None:
        self.pipeline = pipeline
        self.versions: dict[str, tuple[str, int]] = {}
        self.methods: dict[str, MethodSpec] = {}
        self.bindings: dict[str, dict[str, str]] = {}


Charge = Callable[[], Awaitable[None]]


@dataclass(frozen=True)
class Run:
    """One run of a checked pipeline: its id, who runs it (key id, or ""), its deadline
    (epoch seconds), and ``charge``, awaited before each call a step makes (the caller's call
    rate: a pipeline is as many calls as its steps make)."""

    id: str
    planned: _Planned
    principal: str
    deadline: float
    charge: Charge | None = None


class PipelineRunner:
    def __init__(self, gateway: Gateway) -> None:
        self.gateway = gateway
        self.redis: Any = gateway.redis
        self._running: dict[str, asyncio.Task[Any]] = {}

    async def plan(self, body: Any, principal: Principal) -> _Planned:
        """Parse and check a pipeline against every step's spec, before anything runs."""
        planned = _Planned(pipelines.parse(body))
        for step in planned.pipeline.steps:
            where = f"steps.{step.name}"
            name, version = parse_ref(step.service, f"{where}.service")
            found = await self.gateway.registry.get(name, version)
            try:
                method = found.spec.method(step.method)
            except BrassError as exc:
                raise InputError(f"{where}.method", exc.message) from None
            planned.versions[step.name] = (name, found.version)
            planned.methods[step.name] = method
            planned.bindings[step.name] = await self._bindings(found.spec, step, where, principal)
        pipelines.check(planned.pipeline, planned.methods)
        return planned

    async def _bindings(
        self, spec: Any, step: Step, where: str, principal: Principal
    ) -> dict[str, str]:
        given = {**spec.binding_defaults, **step.bindings}
        for key in step.bindings:
            if key not in spec.resource_names:
                known = ", ".join(spec.resource_names) or "no data resources"
                raise InputError(f"{where}.bindings.{key}", f"unknown data resource ({known})")
        for resource in spec.resource_names:
            if resource not in given:
                raise InputError(f"{where}.bindings.{resource}", "not bound to a dataset")
        return await self.gateway.datasets.resolve_bindings(
            spec, given, principal, lambda resource: f"{where}.bindings.{resource}"
        )

    # --- the record ---------------------------------------------------------------------

    async def open(self, planned: _Planned, principal: str) -> str:
        pipeline_id = p.new_call_id()
        steps = [{"name": s.name, "status": p.QUEUED} for s in planned.pipeline.steps]
        key = p.pipeline_key(pipeline_id)
        pipe = self.redis.pipeline(transaction=False)
        pipe.hset(
            key,
            mapping={
                "status": p.QUEUED,
                "steps": json.dumps(steps),
                "principal": principal,
                "created_ms": core.now_ms(),
            },
        )
        pipe.expire(key, self.gateway.settings.result_ttl_s)
        await pipe.execute()
        return pipeline_id

    async def record(self, pipeline_id: str) -> dict[str, Any]:
        raw = await self.redis.hgetall(p.pipeline_key(pipeline_id))
        if not raw:
            raise CallNotFound(
                f"no pipeline {pipeline_id!r} (unknown, or its result expired)",
                pipeline=pipeline_id,
            )
        return {k.decode(): v for k, v in raw.items()}

    def describe(self, pipeline_id: str, record: dict[str, Any]) -> dict[str, Any]:
        body: dict[str, Any] = {
            "pipeline_id": pipeline_id,
            "status": record["status"].decode(),
            "steps": json.loads(record["steps"]),
        }
        if "result" in record:
            body.update(codecs.decode(record["result"], codecs.MSGPACK))
        return body

    async def cancel(self, pipeline_id: str) -> str:
        record = await self.record(pipeline_id)
        status = record["status"].decode()
        if status in p.FINAL_STATUSES:
            return status
        await self.redis.hset(p.pipeline_key(pipeline_id), "cancel", "1")
        return "cancelling"

    # --- running ------------------------------------------------------------------------

    async def stop(self) -> None:
        """At the gateway's stop: the asynchronous pipelines still running end, marked so."""
        running = list(self._running.values())
        for task in running:
            task.cancel()
        if running:
            await asyncio.wait(running, timeout=5.0)

    def start(self, run: Run) -> None:
        """Run in the background (an asynchronous pipeline)."""
        task = asyncio.create_task(self.run(run))
        self._running[run.id] = task
        task.add_done_callback(lambda _: self._running.pop(run.id, None))

    async def run(self, run: Run) -> dict[str, Any]:
        """Run every step; the final ``{"outputs": ...}`` or ``{"error": ...}`` (stored)."""
        pipeline = run.planned.pipeline
        states: list[dict[str, Any]] = [
            {"name": s.name, "status": p.QUEUED} for s in pipeline.steps
        ]
        values: dict[str, dict[str, Any]] = {}
        outcome: dict[str, Any]
        status = p.DONE
        try:
            await self._update(run.id, p.RUNNING, states)
            for index, step in enumerate(pipeline.steps):
                states[index]["status"] = p.RUNNING
                await self._update(run.id, p.RUNNING, states)
                began = time.perf_counter()
                values[step.name] = await self._step(run, step, values, states[index])
                states[index].update(
                    status=p.DONE, elapsed_ms=round((time.perf_counter() - began) * 1000, 2)
                )
            outcome = {"outputs": _select(pipeline, values)}
        except asyncio.CancelledError:  # the gateway is stopping: say so, then stop
            stopped = GatewayStopping("the gateway running the pipeline stopped; send it again")
            with _quiet():
                result = codecs.encode({"error": stopped.to_dict()}, codecs.MSGPACK)
                await self._update(run.id, p.FAILED, states, result)
            raise
        except BrassError as exc:
            status = p.CANCELLED if isinstance(exc, CallCancelled) else p.FAILED
            for state in states:
                if state["status"] == p.RUNNING:
                    state["status"] = status
                elif state["status"] == p.QUEUED:
                    state["status"] = SKIPPED
            outcome = {"error": exc.to_dict()}
        await self._update(run.id, status, states, codecs.encode(outcome, codecs.MSGPACK))
        return outcome

    async def _update(
        self, pipeline_id: str, status: str, states: list[dict[str, Any]], result: bytes = b""
    ) -> None:
        fields: dict[str, Any] = {"status": status, "steps": json.dumps(states)}
        if result:
            fields["result"] = result
        key = p.pipeline_key(pipeline_id)
        pipe = self.redis.pipeline(transaction=False)
        pipe.hset(key, mapping=fields)
        pipe.expire(key, self.gateway.settings.result_ttl_s)  # from its last change
        await pipe.execute()

    async def _step(
        self, run: Run, step: Step, values: dict[str, dict[str, Any]], state: dict[str, Any]
    ) -> dict[str, Any]:
        pipeline = run.planned.pipeline
        if step.each is None:
            return await self._call(run, step, _inputs(pipeline, step, values), state)
        elements = _elements(values[step.each.source][step.each.name], step)
        gate = asyncio.Semaphore(_FAN_OUT_AT_ONCE)

        async def one(i: int, element: Any) -> dict[str, Any]:
            async with gate:
                inputs = _inputs(pipeline, step, values, element)
                return await self._call(run, step, inputs, state, i)

        calls = [asyncio.ensure_future(one(i, e)) for i, e in enumerate(elements)]
        try:
            results = await asyncio.gather(*calls)
        except BaseException:  # one element failed (or was cancelled): the rest need not run
            for call in calls:
                call.cancel()
            raise
        names = [o.name for o in run.planned.methods[step.name].outputs]
        return {name: [r[name] for r in results] for name in names}

    async def _call(
        self,
        run: Run,
        step: Step,
        raw: dict[str, Any],
        state: dict[str, Any],
        element: int | None = None,
    ) -> dict[str, Any]:
        where = f"steps.{step.name}" + ("" if element is None else f"[{element}]")
        method = run.planned.methods[step.name]
        try:
            inputs = method.validate_inputs(raw)
        except InputError as exc:  # a value only the run could check
            raise InputError(f"{where}.{exc.field}", exc.reason) from None
        service, version = run.planned.versions[step.name]
        remaining = run.deadline - time.time()
        if remaining <= 0:
            raise DeadlineExceeded(f"the pipeline reached its deadline before {where}")
        if run.charge is not None:
            try:
                await run.charge()  # each step's call counts against the caller's call rate
            except TooManyRequests as exc:
                raise TooManyRequests(
                    f"{where}: {exc.message}", step=step.name, **exc.details
                ) from None
        broker = self.gateway.broker
        envelope = core.new_envelope(
            service=service,
            version=version,
            method=method.name,
            inputs=inputs,
            bindings=run.planned.bindings[step.name],
            reply=broker.reply_stream,
            timeout_s=min(remaining, p.MAX_CALL_TIMEOUT_S),
            meta={"pipeline": run.id, **({"principal": run.principal} if run.principal else {})},
        )
        state.setdefault("call_ids", []).append(envelope.id)
        call = asyncio.ensure_future(broker.call(envelope))
        while not call.done():
            await asyncio.wait([call], timeout=_CANCEL_POLL_S)
            if not call.done() and await self.redis.hget(p.pipeline_key(run.id), "cancel"):
                with _quiet():
                    record, _ = await broker.status(envelope.id)
                    await broker.cancel(envelope.id, record)
                await asyncio.wait([call], timeout=5.0)
                if not call.done():
                    call.cancel()
                raise CallCancelled(f"the pipeline was cancelled during {where}")
        result = call.result()
        if not result.ok:
            error = dict(result.error or {})
            message = error.get("message", "failed")
            raise StepFailed(
                f"{where} failed: {message}",
                step=step.name,
                cause={**error, "status": result.status},
            )
        return core.decode_outputs(result)


class _quiet:
    """Errors while cancelling a step's call are not the pipeline's answer (it is cancelled)."""

    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: Any) -> bool:
        if exc[1] is not None:
            log.warning("cancelling a pipeline step: %s", exc[1])
        return True


def _inputs(
    pipeline: Pipeline, step: Step, values: dict[str, dict[str, Any]], element: Any = None
) -> dict[str, Any]:
    found = dict(step.literals)
    for key, ref in step.refs.items():
        found[key] = _value(pipeline, ref, values, element)
    return found


def _value(pipeline: Pipeline, ref: Ref, values: dict[str, dict[str, Any]], element: Any) -> Any:
    if ref.source == "each":
        return element
    if ref.source == "inputs":
        return pipeline.inputs[ref.name]
    return values[ref.source][ref.name]


def _elements(value: Any, step: Step) -> list[Any]:
    if isinstance(value, np.ndarray) and value.ndim >= 1:
        items = list(value)
    elif isinstance(value, list):
        items = value
    else:
        raise InputError(f"steps.{step.name}.each", f"{step.each} is not a list")
    if len(items) > pipelines.MAX_FAN_OUT:
        raise InputError(
            f"steps.{step.name}.each", f"{len(items)} elements; at most {pipelines.MAX_FAN_OUT}"
        )
    return items


def _select(pipeline: Pipeline, values: dict[str, dict[str, Any]]) -> dict[str, Any]:
    if pipeline.outputs:
        return {str(ref): values[ref.source][ref.name] for ref in pipeline.outputs}
    last = pipeline.steps[-1].name
    return {f"{last}.{name}": value for name, value in values[last].items()}
