"""A gateway and workers as local processes against one Redis: for tests, benchmarks, demos.

Unlike ``brass up`` it starts no orchestrator: the caller decides which workers run.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

from brass import protocol as p
from brass import valkey
from brass.lifecycle import die_with_parent
from orchestrator.acl import ensure_gateway_user, ensure_worker_user
from orchestrator.admin import ensure_admin_key
from orchestrator.embedded import EmbeddedValkey, free_port

__all__ = ["LocalCluster", "scratch_cluster"]


def _wait(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


class LocalCluster:
    def __init__(
        self,
        redis_url: str,
        data_dir: Path,
        port: int | None = None,
        *,
        gateway_wrapper: Sequence[str] = (),
        gateway_startup_s: float = 30,
        **settings: Any,
    ) -> None:
        """``settings`` become ``BRASS_*`` of the gateway and workers. ``gateway_wrapper``: a
        command the gateway runs under (``valgrind --tool=callgrind``, say), which may make it
        slower to answer than the usual ``gateway_startup_s``."""
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.redis_url = redis_url
        self.redis: Any = valkey.connect(redis_url)
        self.data_dir = Path(data_dir)
        values = {"redis_url": redis_url, "port": self.port, "data_dir": data_dir, **settings}
        clean = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
        #: The gateway's and the workers' environment (no API key in it).
        self.env = {**clean, **{f"BRASS_{k.upper()}": str(v) for k, v in values.items()}}
        #: An admin key, and the environment of command-line tools that use it.
        self.admin_key = ensure_admin_key(self.redis, self.data_dir / "admin.key")
        self.client_env = {**self.env, "BRASS_API_KEY": self.admin_key}
        self.workers: list[subprocess.Popen[bytes]] = []
        gateway_env = {**self.env, "BRASS_REDIS_URL": ensure_gateway_user(self.redis, redis_url)}
        self.gateway = subprocess.Popen(
            [*gateway_wrapper, sys.executable, "-m", "brass_server"],
            env=gateway_env,
            preexec_fn=die_with_parent,
        )
        _wait(self._healthy, gateway_startup_s, "the gateway")

    def _healthy(self) -> bool:
        if self.gateway.poll() is not None:
            raise RuntimeError(f"the gateway exited with code {self.gateway.returncode}")
        try:
            return httpx.get(f"{self.url}/healthz", timeout=1).is_success
        except httpx.HTTPError:
            return False

    def load(self, target: Path, name: str | None = None) -> str:
        """Load the service in ``target`` (a new version); returns ``name@version``."""
        name = name or f"tests/{target.parent.name.title()}_{uuid.uuid4().hex[:8]}"
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "brass_client.cli",
                "load",
                "--url",
                self.url,
                "--name",
                name,
                str(target),
            ],
            env=self.client_env,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        return f"{name}@{out.strip().rsplit(' ', 1)[-1]}"

    def worker(
        self,
        service: str,
        *binds: str,
        wait: bool = True,
        wrapper: Sequence[str] = (),
        startup_s: float = 60,
        **settings: Any,
    ) -> subprocess.Popen[bytes]:
        """Start a worker for ``service`` (``name@version``); ``binds`` as ``res=ds@v``. It
        connects as its queue's Valkey user, as under the orchestrator. ``wrapper``: a
        command it runs under (``valgrind``, say), given ``startup_s`` to come up."""
        name, _, version = service.rpartition("@")
        bindings = dict(b.split("=")[:2] for b in binds)
        queue = p.queue_name(name, int(version), bindings)
        url = ensure_worker_user(self.redis, self.redis_url, queue)
        env = {
            **self.env,
            **{f"BRASS_{k.upper()}": str(v) for k, v in settings.items()},
            "BRASS_REDIS_URL": url,
        }
        worker_id = f"local-{uuid.uuid4().hex[:8]}"
        args = [*wrapper, sys.executable, "-m", "brass_worker", service, "--id", worker_id]
        for bind in binds:
            args += ["--bind", bind]
        process = subprocess.Popen(args, env=env, preexec_fn=die_with_parent)
        process.worker_id = worker_id  # type: ignore[attr-defined]
        self.workers.append(process)
        if wait:
            _wait(
                lambda: process.poll() is not None or self.redis.exists(p.worker_key(worker_id)),
                startup_s,
                f"worker {worker_id}",
            )
            if process.poll() is not None:
                raise RuntimeError(f"worker {worker_id} exited with {process.returncode}")
        return process

    def close(self) -> None:
        for process in self.workers:
            if process.poll() is None:
                process.kill()
            process.wait()
        self.gateway.send_signal(signal.SIGTERM)
        try:
            self.gateway.wait(10)
        except subprocess.TimeoutExpired:
            self.gateway.kill()
            self.gateway.wait()
        self.redis.close()


@contextmanager
def scratch_cluster(**settings: Any) -> Iterator[tuple[EmbeddedValkey, LocalCluster]]:
    """A throwaway Valkey (no persistence) and a ``LocalCluster`` on a temporary data
    folder, all gone after the block: what a benchmark starts from."""
    valkey = EmbeddedValkey(persist=False).start()
    data = Path(tempfile.mkdtemp(prefix="brass-bench-"))
    try:
        cluster = LocalCluster(valkey.url, data, **settings)
        try:
            yield valkey, cluster
        finally:
            cluster.close()
    finally:
        valkey.stop()
        shutil.rmtree(data, ignore_errors=True)
