"""The seams between the orchestrator and the places workers run.

A ``Backend`` (processes, Docker) starts one worker from a ``WorkerSpec`` (everything a
container engine needs: what to launch and which dataset versions to mount), stops the one the
orchestrator picks, watches and lists them. A ``ReplicaBackend`` (Docker Swarm) is an engine
that keeps a number of replicas of a queue's worker itself: the orchestrator only sets the
number, and the engine starts, restarts and places them, and picks which replica stops (the
worker's drain on SIGTERM is what protects its call). Both are watched the same way: workers
are listed, and reaped once they are no longer alive. The orchestrator never looks inside a
handle's ``ref``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from brass import protocol as p
from brass.datasets import split_binding, version_dir, versions_dir

__all__ = ["Backend", "Mount", "ReplicaBackend", "WorkerHandle", "WorkerSpec", "mounts_for"]


@dataclass(frozen=True)
class Mount:
    """A dataset version bound to a data resource, and the host folder that holds it
    (mounted read-only where the backend can)."""

    resource: str
    dataset: str  # name@version
    source: Path


@dataclass(frozen=True)
class WorkerSpec:
    """One worker to start: its id, its queue, how its service launches, its mounts, and the
    Valkey URL it connects with (its queue's ACL user; empty: the backend's own)."""

    worker_id: str
    queue: str
    info: p.QueueInfo
    launch: dict[str, Any]
    mounts: tuple[Mount, ...] = ()
    redis_url: str = ""

    @property
    def service_ref(self) -> str:
        return f"{self.info.service}@{self.info.version}"


@dataclass
class WorkerHandle:
    """A started worker. ``ref`` is the backend's own (a process, a container id, a Swarm
    task id). ``draining``: the engine is stopping it (a ``ReplicaBackend``'s choice)."""

    worker_id: str
    queue: str
    ref: Any
    draining: bool = False


class Backend(Protocol):
    def start(self, spec: WorkerSpec) -> WorkerHandle:
        """Start a worker; return at once (it reaches its queue when it is ready)."""
        ...

    def stop(self, handle: WorkerHandle, grace_s: float) -> None:
        """Ask a worker to drain its call and exit, and force it once ``grace_s`` has passed.
        Returns at once: the orchestrator watches the drain through ``alive``."""
        ...

    def stop_all(self, handles: list[WorkerHandle], grace_s: float) -> None:
        """Stop several workers, letting them drain at the same time; returns once all are
        gone (at shutdown)."""
        ...

    def alive(self, handle: WorkerHandle) -> bool: ...

    def exit_code(self, handle: WorkerHandle) -> int | None:
        """The exit code of a worker that is no longer alive (None if unknown)."""
        ...

    def list(self) -> list[WorkerHandle]:
        """This backend's workers that are running, including ones an earlier orchestrator
        started where they outlive it (the orchestrator adopts them at start)."""
        ...


@runtime_checkable
class ReplicaBackend(Protocol):
    def scale(self, queue: str, replicas: int, spec: WorkerSpec | None) -> None:
        """Have ``replicas`` workers of ``queue`` (``spec``: how one starts, given whenever
        ``replicas`` > 0). Returns at once; the workers appear in ``list``."""
        ...

    def stop_all(self, handles: list[WorkerHandle], grace_s: float) -> None:
        """Stop every worker of the queues of ``handles`` and of every queue scaled to zero,
        letting them drain; returns once all are gone (at shutdown)."""
        ...

    def alive(self, handle: WorkerHandle) -> bool: ...

    def exit_code(self, handle: WorkerHandle) -> int | None: ...

    def list(self) -> list[WorkerHandle]:
        """Every worker that runs or is starting, each marked ``draining`` if the engine is
        stopping it (read once per step: the orchestrator learns new replicas here)."""
        ...


def mounts_for(data_dir: Path, bindings: dict[str, str]) -> tuple[Mount, ...]:
    """The mounts of a queue's bindings (``resource -> name@version``) under ``data_dir``: a
    version's folder, or for a writable binding (``name@rw``) the dataset's ``versions/``
    (made here if the dataset has none yet: a first call may make the first)."""
    mounts = []
    for resource, ref in sorted(bindings.items()):
        name, version = split_binding(ref, resource)
        if version is None:
            source = versions_dir(data_dir, name)
            source.mkdir(parents=True, exist_ok=True)
        else:
            source = version_dir(data_dir, name, version)
        mounts.append(Mount(resource, ref, source))
    return tuple(mounts)
