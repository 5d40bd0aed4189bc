"""The promise of any language: a JavaScript client (Node's built-in fetch, no packages) calls
kinematics in JSON, and gets what the Python proxy gets."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

import brass
from tests.conftest import KINEMATICS, ROOT, Cluster

NODE = shutil.which("node")
CLIENT = ROOT / "examples" / "js" / "kinematics.mjs"


@pytest.mark.skipif(NODE is None, reason="node is not installed: the JavaScript client is not run")
def test_the_javascript_client_calls_kinematics(cluster: Cluster, robot_datasets: None):
    service = cluster.load(KINEMATICS)
    cluster.worker(service, "robot=robots/PR2@1")
    ran = subprocess.run(
        [str(NODE), str(CLIENT), cluster.url, service],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert ran.returncode == 0, ran.stdout + ran.stderr
    lines = ran.stdout.strip().splitlines()
    assert lines[0].startswith(f"{service}: forwardKinematics(manipulator, joints")
    assert "async batch: 2 poses, equal to the first: true" in ran.stdout
    assert "refused as expected: InputError on field joints" in ran.stdout
    position = json.loads(lines[-1])["position"]
    joints = np.array([0.1, 0.2, -0.3, -0.5, 0.4, -0.2, 0.3])
    proxy = brass.connect(f"{cluster.url}/services/{service}", robot="robots/PR2")
    assert np.allclose(position, proxy.forwardKinematics("rightarm", joints)[:3, 3], atol=1e-12)
