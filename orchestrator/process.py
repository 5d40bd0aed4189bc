"""The process backend: each worker is a local ``python -m brass_worker`` process.

A worker's output goes to ``Settings.worker_log_dir(service)/<worker-id>.log`` (``brass
logs`` reads it); the newest ``LOGS_KEPT`` files of each service are kept.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from brass.lifecycle import die_with_parent
from brass.settings import Settings
from orchestrator.backend import WorkerHandle, WorkerSpec

__all__ = ["LOGS_KEPT", "ProcessBackend", "child_env", "prune_logs"]

log = logging.getLogger("brass.orchestrator")

#: Log files kept per service (the oldest go when a worker starts).
LOGS_KEPT = 20


class ProcessBackend:
    """Workers as child processes. They die with the orchestrator's process (``list`` finds
    only this backend's own), and run the service's code from the host's Python: for a
    developer's own machine, not for code from others."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.env = child_env(settings)
        self._started: list[WorkerHandle] = []
        # Workers die with the thread that started them (PR_SET_PDEATHSIG follows the
        # parent thread), so one thread that lives as long as this backend starts them all:
        # a control loop replaced in the same process adopts them instead.
        self._spawner = ThreadPoolExecutor(1, thread_name_prefix="brass-spawner")

    def start(self, spec: WorkerSpec) -> WorkerHandle:
        if spec.launch.get("kind") != "module":
            raise ValueError(
                f"{spec.service_ref} is an image (launch kind {spec.launch.get('kind')!r}): "
                "run it with the Docker backend (brass up --backend docker)"
            )
        args = [sys.executable, "-m", "brass_worker", spec.service_ref, "--id", spec.worker_id]
        for mount in spec.mounts:
            args += ["--bind", f"{mount.resource}={mount.dataset}={mount.source}"]
        env = {**self.env, "BRASS_REDIS_URL": spec.redis_url} if spec.redis_url else self.env
        folder = self.settings.worker_log_dir(spec.info.service)
        folder.mkdir(parents=True, exist_ok=True)
        prune_logs(folder, LOGS_KEPT - 1)
        with open(folder / f"{spec.worker_id}.log", "ab") as output:
            # A session of its own: a Ctrl-C at the terminal reaches `brass up` alone, which
            # then stops everything in order (workers drain before Valkey stops).
            process = self._spawner.submit(
                subprocess.Popen,
                args,
                env=env,
                preexec_fn=die_with_parent,
                start_new_session=True,
                stdout=output,
                stderr=subprocess.STDOUT,
            ).result()
        handle = WorkerHandle(spec.worker_id, spec.queue, process)
        self._started = [h for h in self._started if self.alive(h)] + [handle]
        return handle

    def stop(self, handle: WorkerHandle, grace_s: float) -> None:
        """SIGTERM now (the worker drains its call), SIGKILL if it outlives ``grace_s``."""
        process = handle.ref
        if process.poll() is not None:
            return
        process.send_signal(signal.SIGTERM)
        timer = threading.Timer(grace_s, self._kill_if_alive, args=(process, grace_s))
        timer.daemon = True
        timer.start()

    def _kill_if_alive(self, process: subprocess.Popen[bytes], grace_s: float) -> None:
        if process.poll() is None:
            log.warning("worker %d did not drain in %.0f s: killing it", process.pid, grace_s)
            process.kill()

    def stop_all(self, handles: list[WorkerHandle], grace_s: float) -> None:
        for handle in handles:
            self.stop(handle, grace_s)
        deadline = time.monotonic() + grace_s + 5
        for handle in handles:
            try:
                handle.ref.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                handle.ref.kill()
                handle.ref.wait()

    def alive(self, handle: WorkerHandle) -> bool:
        return bool(handle.ref.poll() is None)

    def exit_code(self, handle: WorkerHandle) -> int | None:
        code = handle.ref.returncode
        return None if code is None else int(code)

    def list(self) -> list[WorkerHandle]:
        return [h for h in self._started if self.alive(h)]


def prune_logs(folder: Path, keep: int) -> None:
    """Keep the newest ``keep`` log files of ``folder``."""
    files = sorted(folder.glob("*.log"), key=_mtime, reverse=True)
    for old in files[keep:]:
        old.unlink(missing_ok=True)


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except FileNotFoundError:
        return 0.0


def child_env(settings: Settings) -> dict[str, str]:
    """The environment of a child of `brass up`: this one without its ``BRASS_*``, then
    ``settings`` as ``BRASS_*``."""
    inherited = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
    return {**inherited, **settings.to_env()}
