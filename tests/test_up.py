"""``brass up`` from nothing, the paper's example end to end, and a clean stop."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

import brass
from orchestrator.embedded import free_port
from tests.conftest import ROOT

pytestmark = pytest.mark.slow


def _processes_with(marker: str) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            if (
                marker.encode() in (entry / "environ").read_bytes()
                or marker.encode() in (entry / "cmdline").read_bytes()
            ):
                found.append(int(entry.name))
        except OSError:
            continue
    return found


def test_brass_up_serves_the_paper_example_and_stops_cleanly(tmp_path):
    port = free_port()
    data_dir = tmp_path / "brass-up-data"
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "brass_client.cli",
            "up",
            "--port",
            str(port),
            "--data-dir",
            str(data_dir),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
    )
    lines = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = up.stdout.readline()  # type: ignore[union-attr]
            assert line or up.poll() is None, "".join(lines)
            lines.append(line)
            if "Brass is up at" in line:
                break
        url = f"http://127.0.0.1:{port}"
        text = "".join(lines)
        assert f"Brass is up at {url}" in text, text
        assert "robots/PR2@1" in text
        # Secure by default: Valkey has a password, the operator an admin key (0600) made on
        # first start, and nothing anonymous writes.
        key_file = data_dir / "admin.key"
        assert f"Admin key: {key_file}" in text
        assert oct(key_file.stat().st_mode & 0o777) == "0o600"
        key = key_file.read_text().strip()
        anonymous = httpx.post(f"{url}/datasets/tests/anon", json={"kind": "binary"}, timeout=10)
        assert anonymous.status_code == 401, anonymous.text
        # The brass command finds the admin key of a local `brass up` by itself.
        listed = subprocess.run(
            [sys.executable, "-m", "brass_client.cli", "keys", "list", "--url", url],
            env={**env, "BRASS_DATA_DIR": str(data_dir)},
            capture_output=True,
            text=True,
        )
        assert listed.returncode == 0 and " admin " in listed.stdout, listed.stderr

        # The end user's side, as in the paper (calls on a loopback gateway are public).
        service = brass.connect(
            f"{url}/services/example/Kinematics", robot="robots/PR2", api_key=key
        )
        joints = np.array([0.1, 0.2, -0.3, -0.5, 0.4, -0.2, 0.3])
        pose = service.forwardKinematics("rightarm", joints)
        assert pose.shape == (4, 4)
        assert np.allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-9)

        # The same call in JSON, as curl would make it.
        reply = httpx.post(
            f"{url}/services/example/Kinematics/forwardKinematics",
            params={"robot": "robots/PR2"},
            json={"manipulator": "rightarm", "joints": joints.tolist()},
            timeout=60,
        )
        assert reply.status_code == 200
        assert np.allclose(reply.json()["pose"], pose)
        wrong = httpx.post(
            f"{url}/services/example/Kinematics/forwardKinematics",
            params={"robot": "robots/PR2"},
            json={"manipulator": "rightarm", "joints": [0, 0]},
            timeout=60,
        )
        assert wrong.status_code == 400 and wrong.json()["error"]["field"] == "joints"
        assert brass.connect(f"{url}/services/example/Echo", api_key=key).echo(5) == 5

        # A dataset upload, then a call bound to it.
        dataset = brass.connect_to_dataset("tests/upload", url=url, create=True, api_key=key)
        dataset.put("/note.txt", b"hello")
        assert dataset.create_version()["version"] == 1
        assert _processes_with(str(data_dir)), "expected gateway, Valkey and workers running"
    finally:
        up.send_signal(signal.SIGINT)
        code = up.wait(60)
        rest = up.stdout.read() if up.stdout else ""
        if up.stdout:
            up.stdout.close()
    assert code == 0, "".join(lines) + rest
    time.sleep(0.5)
    assert _processes_with(str(data_dir)) == []  # nothing orphaned
