"""Spreading independent jobs over the service's own replicas, with the calling worker doing
its share.

The caller runs job 0 itself and submits the others as sub-calls to its own service
(``brass.connect(service_ref)``, over the cluster). When its own job is done it waits for the
others; a job that has not come back within ``steal_after_s`` (no free worker took it, or its
worker is slow or lost) it computes itself. ``copies`` marks jobs that repeat another (hedged
sub-calls, the paper's asynchronous parallelism: launch more than needed, finish with the
first): each distinct job's result is the first copy's to come back, and the same whichever
copy it is, so the answer does not depend on timing. Outside a worker (no ``service_ref``)
each distinct job runs once, locally.
"""

from __future__ import annotations

import concurrent.futures
import threading
import time
from collections.abc import Callable
from typing import Any

import brass

__all__ = ["run_jobs"]

_SUBCALL_TIMEOUT_S = 120.0
# Proxies by service reference: a version's description never changes, and building a proxy
# (reading the description, making its methods) costs milliseconds per call.
_proxies: dict[str, Any] = {}
_lock = threading.Lock()


def _proxy(service_ref: str) -> Any:
    with _lock:
        proxy = _proxies.get(service_ref)
        if proxy is None:
            proxy = _proxies[service_ref] = brass.connect(service_ref)
    return proxy


def run_jobs(
    service_ref: str | None,
    method: str,
    jobs: list[dict[str, Any]],
    local: Callable[[dict[str, Any]], Any],
    copies: list[int] | None = None,
    steal_after_s: float | None = None,
) -> dict[int, Any]:
    """Results by distinct job: ``copies[i]`` is the job that job ``i`` repeats (default:
    every job is its own)."""
    same = list(range(len(jobs))) if copies is None else list(copies)
    distinct = sorted(set(same))
    results: dict[int, Any] = {}
    if service_ref is None or len(jobs) == 1:
        for index in distinct:
            results[index] = local(jobs[index])
        return results
    remote = getattr(_proxy(service_ref), method)
    futures = {
        remote.submit(**job, _timeout_s=_SUBCALL_TIMEOUT_S): index
        for index, job in enumerate(jobs)
        if index > 0
    }
    began = time.perf_counter()
    results[same[0]] = local(jobs[0])
    own_s = time.perf_counter() - began
    patience = steal_after_s if steal_after_s is not None else 2 * own_s + 1.0
    pending = set(futures)
    while len(results) < len(distinct) and pending:
        done, pending = concurrent.futures.wait(
            pending, timeout=patience, return_when=concurrent.futures.FIRST_COMPLETED
        )
        for future in done:
            key = same[futures[future]]
            if key in results:
                continue  # another copy came back first
            try:
                result = future.result()
                # Several outputs come back as a named tuple; make it a dict like local ones.
                results[key] = result._asdict() if hasattr(result, "_asdict") else result
            except Exception:  # a lost or failed sub-call: compute it here
                results[key] = local(jobs[key])
        if not done:
            # Nothing came back in time: take over the first outstanding job.
            stolen = min(same[futures[f]] for f in pending if same[futures[f]] not in results)
            results[stolen] = local(jobs[stolen])
        pending = {f for f in pending if same[futures[f]] not in results}
    for key in distinct:  # every copy of it failed to come back: compute it here
        if key not in results:
            results[key] = local(jobs[key])
    for future in pending:
        future.cancel()  # copies no one needs any more
    return results
