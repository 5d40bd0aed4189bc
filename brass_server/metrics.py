"""``GET /metrics``: the gateway's own call metrics, and the orchestrator's view of every queue,
in Prometheus' text format (``prometheus-client``).

Each gateway process counts the calls it served (latency by service and method, errors by
type, calls withdrawn for want of a worker). The queue figures (backlog, in flight, workers
desired / ready / starting / draining, dead letters, redeliveries, whether the service cannot
start) come from the snapshot the orchestrator writes each step (``brass:orchestrator:status``),
so every gateway exports the same; ``brass_orchestrator_up`` says whether that snapshot is
fresh.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, Info, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric

__all__ = ["CONTENT_TYPE", "UNKNOWN", "GatewayMetrics"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
#: The service and method label of a call refused before its method was known.
UNKNOWN = "-"
#: Call latency buckets, in seconds: a queued echo is a millisecond, a plan a few seconds.
BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 300)


class GatewayMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=False)
        self.latency = Histogram(
            "brass_call_seconds",
            "Time from a synchronous call's request to its answer, by service and method",
            ["service", "method"],
            buckets=BUCKETS,
            registry=self.registry,
        )
        self.errors = Counter(
            "brass_call_errors",
            "Calls answered with an error, by service, method and error type",
            ["service", "method", "type"],
            registry=self.registry,
        )
        self.lane = Counter(
            "brass_call_lane_requests",
            "Call requests answered by the call lane (the others went through the handlers)",
            registry=self.registry,
        )
        #: ``latency``'s series by (service, method), looked up once each.
        self._latency_of: dict[tuple[str, str], Any] = {}
        # Which process answered (BRASS_GATEWAY_PROCESSES: each serves its own metrics).
        Info("brass_gateway", "This gateway process", registry=self.registry).info(
            {"pid": str(os.getpid())}
        )

    def observe(self, service: str, method: str, seconds: float, error: str | None) -> None:
        """One call answered: ``service`` and ``method`` as the service describes them (a
        call refused before its method is known, say to a service or method that does not
        exist, counts under ``UNKNOWN``: clients choose those names, and each name would be
        a series of its own)."""
        series = self._latency_of.get((service, method))
        if series is None:
            series = self._latency_of[service, method] = self.latency.labels(service, method)
        series.observe(seconds)
        if error is not None:
            self.errors.labels(service, method, error).inc()

    def render(
        self,
        status: dict[str, Any] | None,
        withdrawn: int,
        in_flight: int,
        replica_wait_short: int = 0,
    ) -> bytes:
        """Everything, as Prometheus text: this process's metrics and the queues'."""
        queues = CollectorRegistry(auto_describe=False)
        queues.register(_Snapshot(status, withdrawn, in_flight, replica_wait_short))
        return generate_latest(self.registry) + generate_latest(queues)


class _Snapshot:
    """The orchestrator's latest status as metric families."""

    def __init__(
        self,
        status: dict[str, Any] | None,
        withdrawn: int,
        in_flight: int,
        replica_wait_short: int = 0,
    ) -> None:
        self.status = status or {}
        self.withdrawn = withdrawn
        self.in_flight = in_flight
        self.replica_wait_short = replica_wait_short

    def collect(self) -> Iterator[Metric]:
        withdrawn = CounterMetricFamily(
            "brass_calls_withdrawn",
            "Synchronous calls this gateway withdrew: no worker took them in time",
        )
        withdrawn.add_metric([], self.withdrawn)
        yield withdrawn
        short = CounterMetricFamily(
            "brass_replica_wait_short",
            "Calls accepted before as many replicas as BRASS_REPLICA_ACKS held them",
        )
        short.add_metric([], self.replica_wait_short)
        yield short
        waiting = GaugeMetricFamily(
            "brass_gateway_calls_waiting", "Synchronous calls this gateway waits on"
        )
        waiting.add_metric([], self.in_flight)
        yield waiting
        at_ms = self.status.get("at_ms", 0)
        fresh = GaugeMetricFamily(
            "brass_orchestrator_up", "1 if the orchestrator reported in the last 10 s"
        )
        fresh.add_metric([], 1.0 if at_ms and time.time() * 1000 - at_ms < 10_000 else 0.0)
        yield fresh
        labels = ["queue", "service", "version"]
        gauges = {
            name: GaugeMetricFamily(f"brass_queue_{name}", text, labels=labels)
            for name, text in (
                ("backlog", "Calls waiting for a worker"),
                ("in_flight", "Calls taken by a worker and not finished"),
                ("dead_letters", "Calls kept in the queue's dead-letter stream"),
                ("unavailable", "1 if the queue's service cannot start"),
            )
        }
        workers = GaugeMetricFamily(
            "brass_queue_workers",
            "Workers of the queue by state (desired: the policy's number)",
            labels=[*labels, "state"],
        )
        redeliveries = CounterMetricFamily(
            "brass_queue_redeliveries",
            "Calls taken over from a worker that stopped holding them",
            labels=labels,
        )
        for queue, q in sorted(self.status.get("queues", {}).items()):
            values = [queue, str(q.get("service", "")), str(q.get("version", ""))]
            gauges["backlog"].add_metric(values, q.get("backlog", 0))
            gauges["in_flight"].add_metric(values, q.get("in_flight", 0))
            gauges["dead_letters"].add_metric(values, q.get("dead_letters", 0))
            gauges["unavailable"].add_metric(values, 1.0 if q.get("unavailable") else 0.0)
            for state in ("desired", "ready", "starting", "draining"):
                workers.add_metric([*values, state], q.get(state, 0))
            redeliveries.add_metric(values, q.get("redeliveries", 0))
        yield from gauges.values()
        yield workers
        yield redeliveries
