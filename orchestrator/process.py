"""The process backend: each worker is a local ``python -m brass_worker`` process."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time

from brass.lifecycle import die_with_parent
from brass.settings import Settings
from orchestrator.backend import WorkerHandle, WorkerSpec

__all__ = ["ProcessBackend"]

log = logging.getLogger("brass.orchestrator")

#: How long a stopped worker may take to finish its call before it is killed.
DRAIN_TIMEOUT_S = 60.0


class ProcessBackend:
    """Workers as child processes. They die with the orchestrator's process (``list`` finds
    only this backend's own), and run the service's code from the host's Python: for a
    developer's own machine, not for code from others."""

    def __init__(self, settings: Settings, drain_timeout_s: float = DRAIN_TIMEOUT_S) -> None:
        self.settings = settings
        self.drain_timeout_s = drain_timeout_s
        self.env = {**_inherited_env(), **settings.to_env()}
        self._started: list[WorkerHandle] = []

    def start(self, spec: WorkerSpec) -> WorkerHandle:
        if spec.launch.get("kind") != "module":
            raise ValueError(
                f"{spec.service_ref} is an image (launch kind {spec.launch.get('kind')!r}): "
                "run it with the Docker backend (brass up --backend docker)"
            )
        args = [sys.executable, "-m", "brass_worker", spec.service_ref, "--id", spec.worker_id]
        for mount in spec.mounts:
            args += ["--bind", f"{mount.resource}={mount.dataset}={mount.source}"]
        # A session of its own: a Ctrl-C at the terminal reaches `brass up` alone, which then
        # stops everything in order (workers drain before Valkey stops).
        env = {**self.env, "BRASS_REDIS_URL": spec.redis_url} if spec.redis_url else self.env
        process = subprocess.Popen(
            args, env=env, preexec_fn=die_with_parent, start_new_session=True
        )
        handle = WorkerHandle(spec.worker_id, spec.queue, process)
        self._started = [h for h in self._started if self.alive(h)] + [handle]
        return handle

    def stop(self, handle: WorkerHandle) -> None:
        """SIGTERM (the worker drains its call), then SIGKILL if it outlives the drain."""
        self.stop_all([handle])

    def stop_all(self, handles: list[WorkerHandle]) -> None:
        processes = [h.ref for h in handles if h.ref.poll() is None]
        for process in processes:
            process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.drain_timeout_s
        for process in processes:
            try:
                process.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                log.warning(
                    "worker %d did not drain in %.0f s: killing it",
                    process.pid,
                    self.drain_timeout_s,
                )
                process.kill()
                process.wait()

    def alive(self, handle: WorkerHandle) -> bool:
        return bool(handle.ref.poll() is None)

    def exit_code(self, handle: WorkerHandle) -> int | None:
        code = handle.ref.returncode
        return None if code is None else int(code)

    def list(self) -> list[WorkerHandle]:
        return [h for h in self._started if self.alive(h)]


def _inherited_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
