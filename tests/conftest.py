"""Fixtures: a real Valkey server for the session, real gateway and worker subprocesses."""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis

from brass import codecs
from orchestrator.admin import ensure_admin_key
from orchestrator.embedded import EmbeddedValkey, find_valkey_server
from orchestrator.local import LocalCluster

ROOT = Path(__file__).resolve().parent.parent
ECHO = ROOT / "services" / "echo" / "service.py"
KINEMATICS = ROOT / "services" / "kinematics" / "service.py"
LEARNING = ROOT / "services" / "learning" / "service.py"
ROBOT_RECIPE = ROOT / "datasets" / "robots" / "recipe.py"


@pytest.fixture(scope="session")
def valkey() -> Iterator[EmbeddedValkey]:
    try:
        find_valkey_server()
    except FileNotFoundError as exc:
        pytest.fail(f"the tests need a real Valkey/Redis server: {exc}")
    # A password, as `brass up` sets one: then every worker runs as its queue's ACL user, and
    # the whole suite checks that those users may do all a worker needs.
    server = EmbeddedValkey(persist=False, password=secrets.token_hex(8)).start()
    yield server
    server.stop()


@pytest.fixture(scope="session", autouse=True)
def admin_key(valkey: EmbeddedValkey, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """An admin key in the session's Valkey, used by this process's clients
    (``BRASS_API_KEY``): every gateway on that Valkey accepts it. Tests of what anonymous
    callers and lesser keys may do send their own headers."""
    key = ensure_admin_key(
        redis.Redis.from_url(valkey.url), tmp_path_factory.mktemp("keys") / "admin.key"
    )
    before = os.environ.get("BRASS_API_KEY")
    os.environ["BRASS_API_KEY"] = key
    yield key
    if before is None:
        os.environ.pop("BRASS_API_KEY", None)
    else:
        os.environ["BRASS_API_KEY"] = before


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


class Cluster(LocalCluster):
    """A real gateway subprocess with test-friendly settings, and helpers to call it."""

    def __init__(self, valkey: EmbeddedValkey, data_dir: Path, **settings: Any) -> None:
        base = {"queue_wait_s": 5, "lease_ms": 1500, "call_timeout_s": 60, "debug": 0}
        super().__init__(valkey.url, data_dir, **{**base, **settings})
        self.http = httpx.Client(base_url=self.url, timeout=60)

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
        super().close()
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


@pytest.fixture(scope="session")
def robot_datasets(cluster: Cluster) -> None:
    """The robot recipe's datasets (robots/PR2, Panda, UR5, PlanarArm, PointRobot) at @1."""
    subprocess.run(
        [sys.executable, str(ROBOT_RECIPE), "--url", cluster.url, "--if-missing"],
        env=cluster.client_env,
        check=True,
        capture_output=True,
    )


def decode(response: httpx.Response) -> Any:
    fmt = codecs.format_for_content_type(response.headers["Content-Type"])
    return codecs.decode(response.content, fmt)


class BrassUp:
    """``brass up`` as a user starts it (its own data folder, a free port, no BRASS_*
    variables from this process), until ``stop()``: ``url``, its ``output`` so far, ``code``."""

    def __init__(self, data_dir: Path, *args: str, timeout_s: float = 180) -> None:
        from orchestrator.embedded import free_port

        self.data_dir = data_dir
        self.url = f"http://127.0.0.1:{free_port()}"
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
        port = self.url.rsplit(":", 1)[1]
        command = ["up", "--port", port, "--data-dir", str(data_dir), *args]
        self.process = subprocess.Popen(
            [sys.executable, "-m", "brass_client.cli", *command],
            env=self.env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=ROOT,
        )
        self.lines: list[str] = []
        self.code: int | None = None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.process.stdout.readline()  # type: ignore[union-attr]
            assert line or self.process.poll() is None, self.output
            self.lines.append(line)
            if "Brass is up at" in line:
                return
        raise TimeoutError(f"brass up did not come up in {timeout_s} s:\n{self.output}")

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def stop(self) -> int:
        """Ctrl-C, as a user stops it; its exit code (the rest of its output is kept)."""
        if self.code is None:
            self.process.send_signal(signal.SIGINT)
            self.code = self.process.wait(60)
            if self.process.stdout:
                self.lines.append(self.process.stdout.read())
                self.process.stdout.close()
        return self.code
