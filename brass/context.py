"""Where a service's code runs: the cluster (so ``brass.connect`` inside a method reaches other
services through Redis, not through the HTTP gateway) and the call it is running (so
``Service.progress`` reports on it), as rq's ``get_current_job``.

Both are process-wide, not context variables: a service process runs one call at a time, and a
service may report progress from threads of its own.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

__all__ = [
    "ClusterContext",
    "CurrentCall",
    "current_call",
    "current_cluster",
    "set_cluster",
    "set_current_call",
]


@dataclass(frozen=True)
class ClusterContext:
    redis_url: str
    call_timeout_s: float = 300.0
    result_ttl_s: int = 120
    #: Reply streams of calls made from here are named after this (a worker's Valkey user
    #: may read only its own).
    reply_prefix: str = "svc"


@dataclass(slots=True)
class CurrentCall:
    """The call a service process is running. ``report(fraction, message)`` records progress
    (None for a synchronous call: nobody polls it)."""

    call_id: str
    method: str
    attempt: int
    report: Callable[[float, str | None], None] | None = None


_cluster: ClusterContext | None = None
_call: CurrentCall | None = None


def set_cluster(context: ClusterContext | None) -> None:
    global _cluster
    _cluster = context


def current_cluster() -> ClusterContext | None:
    return _cluster


def set_current_call(call: CurrentCall | None) -> None:
    global _call
    _call = call


def current_call() -> CurrentCall | None:
    """The call being run in this process, or None outside one."""
    return _call
