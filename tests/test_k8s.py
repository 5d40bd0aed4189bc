"""``brass deploy k8s``: Kubernetes manifests with KEDA-scaled workers, checked against the
Kubernetes schemas (``kubernetes-validate``, strict), KEDA's documented fields (our schema),
and a real valkey-server loading the ACL file they carry. No cluster runs here."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import jsonschema
import kubernetes_validate
import pytest
import redis
import yaml

from brass import protocol as p
from brass.core import Limits
from brass.loading import describe_target
from orchestrator.embedded import find_valkey_server, free_port
from orchestrator.k8s import Plan, QueuePlan, k8s_name, manifests, valkey_acl
from tests.conftest import ECHO, Cluster, wait_for

KEDA_SCHEMA = json.loads((Path(__file__).parent / "schemas" / "keda.schema.json").read_text())
K8S_VERSION = kubernetes_validate.utils.latest_version()
DNS_LABEL = re.compile(r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$")

QUEUES = (
    QueuePlan("example/Echo@3", "registry.example/brass/echo:abc", Limits(1, 4, 2.0)),
    QueuePlan(
        "example/Kinematics@1?robot=robots/PR2@2", "registry.example/brass/kin:def", Limits()
    ),
    QueuePlan(
        "example/GraspLearning@1?outcomes=outcomes/grasps@rw",
        "registry.example/brass/learn:0",
        Limits(0, 2, 1.0),
    ),
)


def _plan(**options: Any) -> Plan:
    return Plan(QUEUES, secret="s3cret", namespace="robots-lab", **options)


def _validate(objects: list[dict[str, Any]]) -> None:
    for obj in objects:
        if obj["apiVersion"].startswith("keda.sh/"):
            jsonschema.validate(obj, KEDA_SCHEMA)
        else:
            kubernetes_validate.validate(obj, K8S_VERSION, strict=True)


def _of(objects: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [o for o in objects if o["kind"] == kind]


def test_every_object_is_valid_and_every_name_a_dns_label():
    objects = manifests(_plan(datasets_storage_class="nfs"))
    _validate(objects)
    names = [(o["kind"], o["metadata"]["name"]) for o in objects]
    assert len(names) == len(set(names))
    assert all(DNS_LABEL.match(name) and len(name) <= 63 for _, name in names)
    assert {o["metadata"].get("namespace") for o in objects if o["kind"] != "Namespace"} == {
        "robots-lab"
    }
    # One Deployment, Secret, TriggerAuthentication and ScaledObject per queue.
    workers = [
        d for d in _of(objects, "Deployment") if d["metadata"]["name"].startswith("brass-w-")
    ]
    assert len(workers) == len(_of(objects, "ScaledObject")) == len(QUEUES)
    assert len(_of(objects, "TriggerAuthentication")) == len(QUEUES)
    # Names stay apart even where the queue names read alike once made DNS labels.
    assert k8s_name("a/B@1") != k8s_name("a/b@1") and len(k8s_name("x" * 300)) == 63


def test_bad_objects_are_caught_by_the_checks():
    """The checks can fail: a field KEDA does not document, a misspelt Kubernetes field."""
    objects = manifests(_plan())
    scaled = _of(objects, "ScaledObject")[0]
    scaled["spec"]["triggers"][0]["metadata"]["streamLenght"] = "1"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(scaled, KEDA_SCHEMA)
    deployment = _of(objects, "Deployment")[0]
    deployment["spec"]["template"]["spec"]["containers"][0]["imagePullPolcy"] = "Always"
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, K8S_VERSION, strict=True)


def test_workers_are_hardened_mount_one_version_and_scale_on_their_stream():
    objects = manifests(_plan())
    by_name = {o["metadata"]["name"]: o for o in _of(objects, "Deployment")}
    kinematics = by_name[QUEUES[1].name]
    pod = kinematics["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert pod["automountServiceAccountToken"] is False
    assert pod["terminationGracePeriodSeconds"] >= 300  # the drain covers a call's deadline
    context = container["securityContext"]
    assert context["runAsNonRoot"] and context["runAsUser"] == 10001
    assert context["readOnlyRootFilesystem"] and not context["allowPrivilegeEscalation"]
    assert context["capabilities"] == {"drop": ["ALL"]}
    assert container["resources"]["limits"] == {"cpu": "1", "memory": "2048Mi"}
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    assert mounts["/datasets/robot"] == {
        "name": "datasets",
        "mountPath": "/datasets/robot",
        "subPath": "datasets/robots/PR2/versions/2",
        "readOnly": True,
    }
    assert container["args"] == [
        "example/Kinematics@1",
        "--id",
        "$(POD_NAME)",
        "--bind",
        "robot=robots/PR2@2=/datasets/robot",
    ]
    learning = by_name[QUEUES[2].name]["spec"]["template"]["spec"]["containers"][0]
    writable = {m["mountPath"]: m for m in learning["volumeMounts"]}["/datasets/outcomes"]
    assert writable["subPath"] == "datasets/outcomes/grasps/versions" and writable["readOnly"]
    # KEDA: the queue's stream length against the target per worker, within the limits.
    scaled = {o["metadata"]["name"]: o for o in _of(objects, "ScaledObject")}[QUEUES[0].name]
    assert scaled["spec"]["minReplicaCount"] == 1 and scaled["spec"]["maxReplicaCount"] == 4
    # min 0: one all the same (KEDA's XLEN trigger does not scale from zero).
    learning_scaled = {o["metadata"]["name"]: o for o in _of(objects, "ScaledObject")}
    assert learning_scaled[QUEUES[2].name]["spec"]["minReplicaCount"] == 1
    (trigger,) = scaled["spec"]["triggers"]
    assert trigger["metadata"]["stream"] == p.queue_stream("example/Echo@3")
    assert trigger["metadata"]["streamLength"] == "2"
    assert trigger["metadata"]["address"] == "brass-valkey.robots-lab.svc.cluster.local:6379"
    # Workers take no connections and reach Valkey (and DNS) only.
    policy = {o["metadata"]["name"]: o for o in _of(objects, "NetworkPolicy")}["brass-workers"]
    assert policy["spec"]["ingress"] == [] and len(policy["spec"]["egress"]) == 2


def test_the_acl_file_loads_in_valkey_and_each_user_gets_its_rules(tmp_path):
    plan = _plan()
    acl = tmp_path / "users.acl"
    acl.write_text(valkey_acl(plan))
    port = free_port()
    server = subprocess.Popen(
        [find_valkey_server(), "--port", str(port), "--bind", "127.0.0.1", "--save", "",
         "--appendonly", "no", "--aclfile", str(acl), "--dir", str(tmp_path)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:

        def connect(user: str) -> Any:
            return redis.Redis(port=port, username=user, password=plan.password(user))

        def pings(user: str) -> bool:
            try:
                return bool(connect(user).ping())
            except redis.ConnectionError:
                return False

        wait_for(lambda: server.poll() is not None or pings("default"), what="valkey-server")
        assert server.poll() is None, "valkey-server refused the ACL file"
        gateway = connect(p.GATEWAY_USER)
        gateway.set("brass:probe", 1)
        queue = QUEUES[0].queue
        worker = connect(p.worker_user(queue))
        assert worker.xlen(p.queue_stream(queue)) == 0  # what KEDA reads, with these credentials
        with pytest.raises(redis.exceptions.NoPermissionError):
            worker.get("brass:probe")
        with pytest.raises(redis.exceptions.NoPermissionError):
            worker.xlen(p.queue_stream(QUEUES[1].queue))  # another queue's
        with pytest.raises(redis.exceptions.AuthenticationError):
            redis.Redis(port=port, username=p.GATEWAY_USER, password="wrong").ping()
    finally:
        server.kill()
        server.wait()


def test_brass_deploy_k8s_writes_the_queues_valkey_holds(cluster: Cluster, tmp_path):
    """End to end: an image-launched service with a registered queue is deployed; a service
    loaded from a host path is skipped, saying why."""
    spec = describe_target(str(ECHO))["spec"]
    name = f"tests/K8s{os.getpid()}"
    headers = {"Authorization": f"Bearer {cluster.admin_key}"}
    loaded = cluster.http.post(
        f"/services/{name}",
        json={"spec": spec, "launch": {"kind": "image", "image": "registry.example/echo:1"}},
        headers=headers,
    )
    assert loaded.status_code == 201, loaded.text
    version = loaded.json()["version"]
    on_host = cluster.load(ECHO)
    for service in (f"{name}@{version}", on_host):  # a call registers the queue
        cluster.http.post(f"/services/{service}/echo", json={"value": 1}, params={"timeout_s": 0.5})
    wait_for(lambda: cluster.redis.hexists(p.QUEUES_KEY, f"{name}@{version}"), what="queue")
    out = tmp_path / "brass.yaml"
    made = subprocess.run(
        [sys.executable, "-m", "brass_client.cli", "deploy", "k8s", "--redis-url",
         cluster.redis_url, "--namespace", "lab", "--out", str(out), "--secret", "x"],
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if not k.startswith("BRASS_")},
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    assert f"skipped {on_host}: loaded from a host path" in made.stderr
    assert oct(out.stat().st_mode & 0o777) == "0o600"
    objects = list(yaml.safe_load_all(out.read_text()))
    _validate(objects)
    images = {
        c["image"]
        for d in _of(objects, "Deployment")
        for c in d["spec"]["template"]["spec"]["containers"]
    }
    assert "registry.example/echo:1" in images
    assert not any(on_host in json.dumps(o) for o in objects)
    nothing = subprocess.run(
        [sys.executable, "-m", "brass_client.cli", "deploy", "k8s"],
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if not k.startswith("BRASS_")},
    )
    assert nothing.returncode == 1 and "--redis-url" in nothing.stderr
