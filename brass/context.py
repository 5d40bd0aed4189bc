"""The cluster a service process runs in, so that ``brass.connect`` inside a service method
reaches other services through Redis directly instead of through the HTTP gateway."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ClusterContext", "current_cluster", "set_cluster"]


@dataclass(frozen=True)
class ClusterContext:
    redis_url: str
    call_timeout_s: float = 300.0
    result_ttl_s: int = 120


_current: ClusterContext | None = None


def set_cluster(context: ClusterContext | None) -> None:
    global _current
    _current = context


def current_cluster() -> ClusterContext | None:
    return _current
