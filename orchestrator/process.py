"""The process backend: each worker is a local ``python -m brass_worker`` process."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from typing import Any

from brass import protocol as p
from brass.lifecycle import die_with_parent
from brass.settings import Settings

__all__ = ["ProcessBackend"]

log = logging.getLogger("brass.orchestrator")


class ProcessBackend:
    def __init__(self, settings: Settings, drain_timeout_s: float = 60.0) -> None:
        self.settings = settings
        self.drain_timeout_s = drain_timeout_s
        self.env = {**_inherited_env(), **settings.to_env()}

    def start(self, queue: p.QueueInfo) -> subprocess.Popen[bytes]:
        args = [sys.executable, "-m", "brass_worker", f"{queue.service}@{queue.version}"]
        for resource, ref in sorted(queue.bindings.items()):
            args += ["--bind", f"{resource}={ref}"]
        # A session of its own: a Ctrl-C at the terminal reaches `brass up` alone, which then
        # stops everything in order (workers drain before Valkey stops).
        return subprocess.Popen(
            args, env=self.env, preexec_fn=die_with_parent, start_new_session=True
        )

    def stop(self, handle: subprocess.Popen[bytes]) -> None:
        """SIGTERM (the worker drains its call), then SIGKILL if it outlives the drain."""
        if handle.poll() is not None:
            return
        handle.send_signal(signal.SIGTERM)
        try:
            handle.wait(self.drain_timeout_s)
        except subprocess.TimeoutExpired:
            log.warning(
                "worker %d did not drain in %.0f s: killing it", handle.pid, self.drain_timeout_s
            )
            handle.kill()
            handle.wait()

    def stop_all(self, handles: list[Any]) -> None:
        for handle in handles:
            if handle.poll() is None:
                handle.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.drain_timeout_s
        for handle in handles:
            try:
                handle.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                handle.kill()
                handle.wait()

    def alive(self, handle: subprocess.Popen[bytes]) -> bool:
        return handle.poll() is None

    def exit_code(self, handle: subprocess.Popen[bytes]) -> int | None:
        return handle.returncode


def _inherited_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
