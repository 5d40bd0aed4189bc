"""Fixtures: a real Valkey server for the session, real gateway and worker subprocesses."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis

from brass import codecs
from brass import protocol as p
from orchestrator.embedded import EmbeddedValkey, find_valkey_server, free_port

ROOT = Path(__file__).resolve().parent.parent
ECHO = ROOT / "services" / "echo" / "service.py"
KINEMATICS = ROOT / "services" / "kinematics" / "service.py"


@pytest.fixture(scope="session")
def valkey() -> Iterator[EmbeddedValkey]:
    try:
        find_valkey_server()
    except FileNotFoundError as exc:
        pytest.fail(f"the tests need a real Valkey/Redis server: {exc}")
    server = EmbeddedValkey(persist=False).start()
    yield server
    server.stop()


@pytest.fixture
def r(valkey: EmbeddedValkey) -> redis.Redis:
    return redis.Redis.from_url(valkey.url)


def wait_for(predicate: Any, timeout_s: float = 20.0, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


class Cluster:
    """A gateway subprocess on its own port, and the workers a test starts."""

    def __init__(self, valkey: EmbeddedValkey, data_dir: Path, **settings: Any) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.redis_url = valkey.url
        self.redis = redis.Redis.from_url(valkey.url)
        self.data_dir = data_dir
        base = {
            "redis_url": valkey.url,
            "port": self.port,
            "data_dir": data_dir,
            "queue_wait_s": 5,
            "lease_ms": 1500,
            "call_timeout_s": 60,
            "debug": 0,
        }
        base.update(settings)
        clean = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
        self.env = {**clean, **{f"BRASS_{k.upper()}": str(v) for k, v in base.items()}}
        self.workers: list[subprocess.Popen[bytes]] = []
        self.gateway = subprocess.Popen([sys.executable, "-m", "brass_server"], env=self.env)
        self.http = httpx.Client(base_url=self.url, timeout=60)
        wait_for(self._healthy, what="the gateway")

    def _healthy(self) -> bool:
        assert self.gateway.poll() is None, "the gateway exited"
        try:
            return self.http.get("/healthz").is_success
        except httpx.HTTPError:
            return False

    def load(self, target: Path = ECHO, name: str | None = None) -> str:
        """Load a service under a fresh name; returns ``name@version``."""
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
            env=self.env,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        version = out.strip().rsplit(" ", 1)[-1]
        return f"{name}@{version}"

    def worker(
        self, service: str, *binds: str, wait: bool = True, **settings: Any
    ) -> subprocess.Popen[bytes]:
        env = {**self.env, **{f"BRASS_{k.upper()}": str(v) for k, v in settings.items()}}
        worker_id = f"test-{uuid.uuid4().hex[:8]}"
        args = [sys.executable, "-m", "brass_worker", service, "--id", worker_id]
        for bind in binds:
            args += ["--bind", bind]
        process = subprocess.Popen(args, env=env)
        process.worker_id = worker_id  # type: ignore[attr-defined]
        self.workers.append(process)
        if wait:
            wait_for(
                lambda: process.poll() is not None or self.redis.exists(p.worker_key(worker_id)),
                what=f"worker {worker_id}",
            )
            assert process.poll() is None, f"worker exited with {process.returncode}"
        return process

    def post(
        self,
        service: str,
        method: str,
        body: Any = None,
        fmt: str = codecs.JSON,
        accept: str | None = None,
        params: dict[str, str] | None = None,
    ) -> httpx.Response:
        content = codecs.encode(body if body is not None else {}, fmt)
        headers = {"Content-Type": fmt, "Accept": accept or fmt}
        return self.http.post(
            f"/services/{service}/{method}", content=content, headers=headers, params=params or {}
        )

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
        self.http.close()


@pytest.fixture(scope="session")
def cluster(valkey: EmbeddedValkey, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    c = Cluster(valkey, tmp_path_factory.mktemp("brass-data"))
    yield c
    c.close()


@pytest.fixture(scope="session")
def echo(cluster: Cluster) -> str:
    """An Echo service with one worker, shared by the tests that only make calls."""
    service = cluster.load(ECHO)
    cluster.worker(service)
    return service


def decode(response: httpx.Response) -> Any:
    fmt = codecs.format_for_content_type(response.headers["Content-Type"])
    return codecs.decode(response.content, fmt)


def dumps(obj: Any) -> str:
    return json.dumps(obj, default=str)
