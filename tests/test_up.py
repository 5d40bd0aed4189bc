"""``brass up`` from nothing, the paper's example end to end, and a clean stop."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import fields
from pathlib import Path

import httpx
import numpy as np
import pytest
import redis

import brass
from brass import protocol as p
from brass.manifest import Manifest
from brass.settings import Settings
from orchestrator.embedded import fits_unix_socket
from tests.conftest import ROOT, BrassUp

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


def _readme_blocks(language: str) -> list[str]:
    """The README's fenced code blocks in ``language``."""
    text = (ROOT / "README.md").read_text()
    return re.findall(rf"^```{language}\n(.*?)^```", text, flags=re.S | re.M)


def test_the_readme_names_every_setting_and_its_manifest_parses(tmp_path):
    readme = (ROOT / "README.md").read_text()
    missing = [f"BRASS_{f.name.upper()}" for f in fields(Settings)]
    assert [name for name in missing if name not in readme] == []
    (tomls,) = _readme_blocks("toml")
    assert Manifest.parse(tomllib.loads(tomls), tmp_path / "service.toml").name == "lab/Stats"


def test_brass_up_serves_the_paper_example_and_stops_cleanly(tmp_path):
    data_dir = tmp_path / "brass-up-data"
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
    # A service folder of one's own, made by `brass new`, served with --services.
    mine = tmp_path / "my-services"
    made = subprocess.run(
        [
            sys.executable,
            "-m",
            "brass_client.cli",
            "new",
            "lab/Stats",
            "--dir",
            str(mine / "stats"),
        ],
        env=env,
        capture_output=True,
        text=True,
    )
    assert made.returncode == 0, made.stderr
    up = BrassUp(data_dir, "--services", str(mine))
    try:
        url = up.url
        text = up.output
        assert f"Brass is up at {url}" in text, text
        assert "robots/PR2@1" in text
        # Each load said once (by the gateway), and no HTTP client chatter.
        assert text.count("loaded example/Echo version") == 1, text
        assert "loaded lab/Stats version 1" in text and "httpx" not in text, text
        assert (data_dir / "url").read_text().strip() == url  # where clients find it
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
        # A writable resource: each report is the next version of outcomes/grasps (made empty
        # by its recipe), and the prior is learnt from them.
        learning = brass.connect(f"{url}/services/example/GraspLearning", api_key=key)
        angles = [100.0, 110.0, 20.0, 200.0, 105.0, 300.0]
        with ThreadPoolExecutor(len(angles)) as pool:  # at once: none may be lost
            counts = list(pool.map(lambda a: learning.report("bracket-07", a, a > 90), angles))
        assert sorted(counts) == list(range(1, len(angles) + 1))
        outcomes = brass.connect_to_dataset("outcomes/grasps", url=url, api_key=key)
        assert outcomes.info()["latest"] == len(angles)
        assert learning.prior("bracket-07", bins=4).trials.tolist() == [1, 3, 1, 1]
        # Its own service, by its manifest's name; the manifest's scaling limits were set.
        assert brass.connect(f"{url}/services/lab/Stats", api_key=key).mean([1, 2, 6]) == (3.0, 3)
        # The README's Python, verbatim, as a user on this machine runs it: no URL, no key
        # given (the client finds both through the data folder).
        readme = subprocess.run(
            [sys.executable, "-c", "\n".join(_readme_blocks("python"))],
            env={**env, "BRASS_DATA_DIR": str(data_dir)},
            capture_output=True,
            text=True,
            cwd=tmp_path,
            timeout=300,
        )
        assert readme.returncode == 0, readme.stdout + readme.stderr
        assert "[[0, 0], [2, 0]]" in readme.stdout and "Outputs:" in readme.stdout
        assert _processes_with(str(data_dir)), "expected gateway, Valkey and workers running"
        # The gateway and the workers reach Valkey through its Unix socket (cheaper than
        # loopback TCP), where the data folder's path leaves room for one.
        socket = (data_dir / "valkey" / "socket" / "valkey.sock").absolute()
        if fits_unix_socket(socket):
            password = (data_dir / "valkey" / "password").read_text().strip()
            valkey = redis.Redis(unix_socket_path=str(socket), password=password)
            clients = [c for c in valkey.client_list() if c["user"] != "default"]
            valkey.close()
            users = {c["user"] for c in clients}
            worker = p.worker_user(p.queue_name("lab/Stats", 1, {}))  # called a moment ago
            assert p.GATEWAY_USER in users and worker in users, users
            assert [c["addr"] for c in clients if "valkey.sock" not in c["addr"]] == []
        else:
            assert not socket.exists()
    finally:
        code = up.stop()
    assert code == 0, up.output
    assert not (data_dir / "url").exists()  # a stopped brass up is not where clients look
    time.sleep(0.5)
    assert _processes_with(str(data_dir)) == []  # nothing orphaned
