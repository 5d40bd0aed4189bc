"""Kubernetes manifests for Brass, with KEDA scaling the workers (``brass deploy k8s``).

Sans-IO: ``manifests(plan)`` turns a ``Plan`` (the queues to serve, each with its service's
image, bindings and scaling limits, and the deployment's options) into Kubernetes objects as
plain dicts. On Kubernetes no orchestrator runs: each queue is one worker ``Deployment`` whose
replicas KEDA sets from the queue's Valkey stream (``ScaledObject``, ``redis-streams``
trigger on ``streamLength``: Brass workers delete each entry once its call is finished, so
the stream's length is the calls waiting or running, the load our own policy divides by the
target per worker, ``orchestrator/policy.py``). That trigger cannot scale to zero: each queue
keeps at least one worker.

What the objects keep of the Docker backend's hardening: workers run as 10001 with a
read-only root, no capabilities, no privilege escalation, the runtime's seccomp profile, CPU
and memory limits, a small ``/tmp``, no service-account token; their datasets are the
read-only ``subPath`` of one version (a writable binding: the dataset's ``versions/``) on the
shared datasets volume; a ``NetworkPolicy`` lets them reach Valkey only. Valkey runs with an
ACL file (``valkey_acl``) holding the same users as ``brass up`` makes: the operator, the
gateways', and one per queue with ``protocol.worker_acl_rules``.
"""

from __future__ import annotations

import hashlib
import hmac
import re
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import quote

from brass import protocol as p
from brass.core import Limits
from brass.datasets import split_binding

__all__ = ["Plan", "QueuePlan", "k8s_name", "manifests", "valkey_acl"]

#: Labels every object carries, and the component label each kind of pod has.
PART_OF = "brass"
LABEL_COMPONENT = "app.kubernetes.io/component"
LABEL_PART_OF = "app.kubernetes.io/part-of"
WORKER_UID = 10001
VALKEY_PORT = 6379
GATEWAY_PORT = 8888
DATASETS_IN_POD = "/datasets"
DATA_IN_GATEWAY = "/data"


def k8s_name(text: str, prefix: str = "", limit: int = 63) -> str:
    """A DNS-1123 label for ``text`` (a queue or service name): lowercase letters, digits and
    '-', at most ``limit`` long, with 8 hex digits of its SHA-256 so that two names that read
    alike stay apart."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:8]
    slug = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")
    room = limit - len(prefix) - len(digest) - 1
    slug = slug[:room].rstrip("-")
    return f"{prefix}{slug}-{digest}" if slug else f"{prefix}{digest}"


@dataclass(frozen=True)
class QueuePlan:
    """One queue to serve: its service version, image and bindings, and its limits."""

    queue: str
    image: str
    limits: Limits

    @property
    def service(self) -> str:
        return p.parse_queue_name(self.queue)[0]

    @property
    def version(self) -> int:
        return p.parse_queue_name(self.queue)[1]

    @property
    def bindings(self) -> dict[str, str]:
        return p.parse_queue_name(self.queue)[2]

    @property
    def name(self) -> str:
        return k8s_name(self.queue, "brass-w-")


@dataclass(frozen=True)
class Plan:
    """A deployment: its queues and options. ``secret`` seeds every Valkey password (HMAC
    per user, as ``brass up``): keep the objects that carry them private."""

    queues: tuple[QueuePlan, ...]
    secret: str
    namespace: str = "brass"
    gateway_image: str = "brass/base:latest"
    valkey_image: str = "valkey/valkey:8"
    gateways: int = 2
    public_calls: bool = False
    datasets_size: str = "20Gi"
    datasets_storage_class: str | None = None
    valkey_size: str = "5Gi"
    worker_cpus: float = 1.0
    worker_memory_mb: int = 2048
    #: A worker's drain: its call's deadline, and then some (``terminationGracePeriodSeconds``).
    call_timeout_s: float = 300.0
    extra_labels: dict[str, str] = field(default_factory=dict)

    def password(self, user: str) -> str:
        return hmac.new(self.secret.encode(), user.encode(), hashlib.sha256).hexdigest()

    @property
    def valkey_host(self) -> str:
        return f"brass-valkey.{self.namespace}.svc.cluster.local"

    def url(self, user: str) -> str:
        return (
            f"redis://{quote(user, safe='')}:{self.password(user)}@{self.valkey_host}:"
            f"{VALKEY_PORT}/0"
        )


# --- Valkey's users ------------------------------------------------------------------------


def valkey_acl(plan: Plan) -> str:
    """An ACL file: the operator (``default``), the gateways and each queue's workers."""
    lines = [
        f"user default on >{plan.password('default')} ~* &* +@all",
        _acl_line(p.GATEWAY_USER, p.gateway_acl_rules(), plan),
    ]
    for queue in plan.queues:
        user = p.worker_user(queue.queue)
        lines.append(_acl_line(user, p.worker_acl_rules(queue.queue, user), plan))
    return "\n".join(lines) + "\n"


def _acl_line(user: str, rules: list[str], plan: Plan) -> str:
    for rule in rules:  # a rule with a space would split; protocol's never have one outside ()
        if " " in rule and not rule.startswith("("):
            raise ValueError(f"ACL rule {rule!r} of {user} holds a space")
    return " ".join(["user", user, *rules, f">{plan.password(user)}"])


# --- the objects -----------------------------------------------------------------------------


def manifests(plan: Plan) -> list[dict[str, Any]]:
    """Every object, in the order ``kubectl apply`` should create them."""
    objects: list[dict[str, Any]] = [
        {"apiVersion": "v1", "kind": "Namespace", "metadata": {"name": plan.namespace}},
        _secret(plan, "brass-valkey-acl", {"users.acl": valkey_acl(plan)}),
        _secret(plan, "brass-gateway", {"BRASS_REDIS_URL": plan.url(p.GATEWAY_USER)}),
        _datasets_claim(plan),
        *_valkey(plan),
        *_gateway(plan),
        *_network_policies(plan),
    ]
    for queue in plan.queues:
        objects += _worker(plan, queue)
    return objects


def _service(
    plan: Plan,
    component: str,
    selector: dict[str, str],
    port: int,
    target: int,
    port_name: str = "",
) -> dict[str, Any]:
    """The ``Service`` ``brass-<component>`` in front of one port of the pods ``selector``
    picks."""
    return {
        "apiVersion": "v1",
        "kind": "Service",
        "metadata": _meta(plan, f"brass-{component}", component),
        "spec": {
            "selector": selector,
            "ports": [{"name": port_name or component, "port": port, "targetPort": target}],
        },
    }


def _meta(plan: Plan, name: str, component: str, **more: Any) -> dict[str, Any]:
    return {
        "name": name,
        "namespace": plan.namespace,
        "labels": {
            LABEL_PART_OF: PART_OF,
            LABEL_COMPONENT: component,
            **plan.extra_labels,
        },
        **more,
    }


def _secret(plan: Plan, name: str, data: dict[str, str]) -> dict[str, Any]:
    return {
        "apiVersion": "v1",
        "kind": "Secret",
        "metadata": _meta(plan, name, "secret"),
        "type": "Opaque",
        "stringData": data,
    }


def _datasets_claim(plan: Plan) -> dict[str, Any]:
    """The datasets: written by gateways, read by workers on any node (ReadWriteMany)."""
    spec: dict[str, Any] = {
        "accessModes": ["ReadWriteMany"],
        "resources": {"requests": {"storage": plan.datasets_size}},
    }
    if plan.datasets_storage_class:
        spec["storageClassName"] = plan.datasets_storage_class
    return {
        "apiVersion": "v1",
        "kind": "PersistentVolumeClaim",
        "metadata": _meta(plan, "brass-datasets", "datasets"),
        "spec": spec,
    }


def _hardened(read_only_root: bool = True) -> dict[str, Any]:
    return {
        "runAsNonRoot": True,
        "runAsUser": WORKER_UID,
        "runAsGroup": WORKER_UID,
        "readOnlyRootFilesystem": read_only_root,
        "allowPrivilegeEscalation": False,
        "capabilities": {"drop": ["ALL"]},
        "seccompProfile": {"type": "RuntimeDefault"},
    }


def _selector(component: str, **more: str) -> dict[str, str]:
    return {LABEL_PART_OF: PART_OF, LABEL_COMPONENT: component, **more}


def _valkey(plan: Plan) -> list[dict[str, Any]]:
    labels = _selector("valkey")
    container = {
        "name": "valkey",
        "image": plan.valkey_image,
        "args": [
            "valkey-server",
            "--appendonly",
            "yes",
            "--dir",
            "/data",
            "--aclfile",
            "/etc/valkey/users.acl",
            "--protected-mode",
            "no",
        ],
        "ports": [{"name": "valkey", "containerPort": VALKEY_PORT}],
        "readinessProbe": {"tcpSocket": {"port": VALKEY_PORT}, "periodSeconds": 5},
        "securityContext": _hardened(),
        "volumeMounts": [
            {"name": "data", "mountPath": "/data"},
            {"name": "acl", "mountPath": "/etc/valkey", "readOnly": True},
        ],
        "resources": {"requests": {"cpu": "250m", "memory": "256Mi"}},
    }
    return [
        _service(plan, "valkey", labels, VALKEY_PORT, VALKEY_PORT),
        {
            "apiVersion": "apps/v1",
            "kind": "StatefulSet",
            "metadata": _meta(plan, "brass-valkey", "valkey"),
            "spec": {
                "serviceName": "brass-valkey",
                "replicas": 1,
                "selector": {"matchLabels": labels},
                "template": {
                    "metadata": {"labels": labels},
                    "spec": {
                        "automountServiceAccountToken": False,
                        "securityContext": {"fsGroup": WORKER_UID},
                        "containers": [container],
                        "volumes": [{"name": "acl", "secret": {"secretName": "brass-valkey-acl"}}],
                    },
                },
                "volumeClaimTemplates": [
                    {
                        "metadata": {"name": "data"},
                        "spec": {
                            "accessModes": ["ReadWriteOnce"],
                            "resources": {"requests": {"storage": plan.valkey_size}},
                        },
                    }
                ],
            },
        },
    ]


def _gateway(plan: Plan) -> list[dict[str, Any]]:
    labels = _selector("gateway")
    probe = {"httpGet": {"path": "/healthz", "port": GATEWAY_PORT}, "periodSeconds": 5}
    env = [
        {"name": "BRASS_HOST", "value": "0.0.0.0"},
        {"name": "BRASS_PORT", "value": str(GATEWAY_PORT)},
        {"name": "BRASS_DATA_DIR", "value": DATA_IN_GATEWAY},
        {"name": "BRASS_PUBLIC_CALLS", "value": "yes" if plan.public_calls else "no"},
        {
            "name": "BRASS_REDIS_URL",
            "valueFrom": {"secretKeyRef": {"name": "brass-gateway", "key": "BRASS_REDIS_URL"}},
        },
    ]
    container = {
        "name": "gateway",
        "image": plan.gateway_image,
        "command": ["python", "-m", "brass_server"],
        "env": env,
        "ports": [{"name": "http", "containerPort": GATEWAY_PORT}],
        "readinessProbe": probe,
        "livenessProbe": {**probe, "failureThreshold": 6},
        "securityContext": _hardened(),
        "volumeMounts": [
            {"name": "datasets", "mountPath": DATA_IN_GATEWAY},
            {"name": "tmp", "mountPath": "/tmp"},
        ],
        "resources": {"requests": {"cpu": "500m", "memory": "256Mi"}},
    }
    return [
        _service(plan, "gateway", labels, 80, GATEWAY_PORT, port_name="http"),
        {
            "apiVersion": "apps/v1",
            "kind": "Deployment",
            "metadata": _meta(plan, "brass-gateway", "gateway"),
            "spec": {
                "replicas": plan.gateways,
                "selector": {"matchLabels": labels},
                "template": {
                    "metadata": {"labels": labels},
                    "spec": {
                        "automountServiceAccountToken": False,
                        "terminationGracePeriodSeconds": int(plan.call_timeout_s) + 30,
                        "containers": [container],
                        "volumes": [
                            {
                                "name": "datasets",
                                "persistentVolumeClaim": {"claimName": "brass-datasets"},
                            },
                            {"name": "tmp", "emptyDir": {"sizeLimit": "1Gi"}},
                        ],
                    },
                },
            },
        },
    ]


def _network_policies(plan: Plan) -> list[dict[str, Any]]:
    """Workers reach Valkey (and DNS) only and take no connections; Valkey takes them from
    gateways, workers and KEDA's operator (namespace ``keda``); gateways from anyone."""
    valkey_port = [{"protocol": "TCP", "port": VALKEY_PORT}]
    dns = {
        "to": [{"namespaceSelector": {}}],
        "ports": [{"protocol": "UDP", "port": 53}, {"protocol": "TCP", "port": 53}],
    }
    return [
        {
            "apiVersion": "networking.k8s.io/v1",
            "kind": "NetworkPolicy",
            "metadata": _meta(plan, "brass-workers", "worker"),
            "spec": {
                "podSelector": {"matchLabels": _selector("worker")},
                "policyTypes": ["Ingress", "Egress"],
                "ingress": [],
                "egress": [
                    {
                        "to": [{"podSelector": {"matchLabels": _selector("valkey")}}],
                        "ports": valkey_port,
                    },
                    dns,
                ],
            },
        },
        {
            "apiVersion": "networking.k8s.io/v1",
            "kind": "NetworkPolicy",
            "metadata": _meta(plan, "brass-valkey", "valkey"),
            "spec": {
                "podSelector": {"matchLabels": _selector("valkey")},
                "policyTypes": ["Ingress"],
                "ingress": [
                    {
                        "from": [
                            {"podSelector": {"matchLabels": _selector("gateway")}},
                            {"podSelector": {"matchLabels": _selector("worker")}},
                            {
                                "namespaceSelector": {
                                    "matchLabels": {"kubernetes.io/metadata.name": "keda"}
                                }
                            },
                        ],
                        "ports": valkey_port,
                    }
                ],
            },
        },
    ]


def _worker(plan: Plan, queue: QueuePlan) -> list[dict[str, Any]]:
    """A queue's Secret, Deployment, KEDA TriggerAuthentication and ScaledObject."""
    name = queue.name
    user = p.worker_user(queue.queue)
    labels = _selector("worker", **{"brass.io/queue": name})
    annotations = {"brass.io/queue": queue.queue}
    service_ref = f"{queue.service}@{queue.version}"
    args = [service_ref, "--id", "$(POD_NAME)"]
    mounts: list[dict[str, Any]] = [{"name": "tmp", "mountPath": "/tmp"}]
    for resource, ref in sorted(queue.bindings.items()):
        dataset, version = split_binding(ref, resource)
        inside = f"{DATASETS_IN_POD}/{resource}"
        folder = f"datasets/{dataset}/versions" + ("" if version is None else f"/{version}")
        mounts.append(
            {"name": "datasets", "mountPath": inside, "subPath": folder, "readOnly": True}
        )
        args += ["--bind", f"{resource}={ref}={inside}"]
    memory = f"{plan.worker_memory_mb}Mi"
    threads = str(max(1, int(plan.worker_cpus)))
    container = {
        "name": "worker",
        "image": queue.image,
        "command": ["python", "-m", "brass_worker"],
        "args": args,
        "env": [
            {"name": "POD_NAME", "valueFrom": {"fieldRef": {"fieldPath": "metadata.name"}}},
            {
                "name": "BRASS_REDIS_URL",
                "valueFrom": {"secretKeyRef": {"name": name, "key": "BRASS_REDIS_URL"}},
            },
            {"name": "BRASS_CALL_TIMEOUT_S", "value": f"{plan.call_timeout_s:g}"},
            {"name": "OMP_NUM_THREADS", "value": threads},
            {"name": "OPENBLAS_NUM_THREADS", "value": threads},
            {"name": "MKL_NUM_THREADS", "value": threads},
        ],
        "securityContext": _hardened(),
        "resources": {
            "requests": {"cpu": f"{plan.worker_cpus:g}", "memory": memory},
            "limits": {"cpu": f"{plan.worker_cpus:g}", "memory": memory},
        },
        "volumeMounts": mounts,
    }
    target = max(1, round(queue.limits.target))
    # KEDA's XLEN trigger cannot scale to zero (its lag trigger can, but our deletes make lag
    # unreliable: docs/scaling.md), so every queue keeps one worker here.
    floor = max(1, queue.limits.min)
    return [
        _secret_for_queue(plan, name, user, queue),
        {
            "apiVersion": "apps/v1",
            "kind": "Deployment",
            "metadata": _meta(plan, name, "worker", annotations=annotations),
            "spec": {
                "replicas": floor,
                "selector": {"matchLabels": labels},
                "template": {
                    "metadata": {"labels": labels, "annotations": annotations},
                    "spec": {
                        "automountServiceAccountToken": False,
                        # SIGTERM drains: the call in hand is answered within its deadline.
                        "terminationGracePeriodSeconds": int(plan.call_timeout_s) + 30,
                        "containers": [container],
                        "volumes": [
                            {
                                "name": "datasets",
                                "persistentVolumeClaim": {
                                    "claimName": "brass-datasets",
                                    "readOnly": True,
                                },
                            },
                            {"name": "tmp", "emptyDir": {"sizeLimit": "256Mi"}},
                        ],
                    },
                },
            },
        },
        {
            "apiVersion": "keda.sh/v1alpha1",
            "kind": "TriggerAuthentication",
            "metadata": _meta(plan, name, "worker"),
            "spec": {
                "secretTargetRef": [
                    {"parameter": "username", "name": name, "key": "username"},
                    {"parameter": "password", "name": name, "key": "password"},
                ]
            },
        },
        {
            "apiVersion": "keda.sh/v1alpha1",
            "kind": "ScaledObject",
            "metadata": _meta(plan, name, "worker", annotations=annotations),
            "spec": {
                "scaleTargetRef": {"name": name},
                "minReplicaCount": floor,
                "maxReplicaCount": queue.limits.max,
                "pollingInterval": 5,
                "cooldownPeriod": 60,
                "triggers": [
                    {
                        "type": "redis-streams",
                        "metadata": {
                            "address": f"{plan.valkey_host}:{VALKEY_PORT}",
                            "stream": p.queue_stream(queue.queue),
                            "streamLength": str(target),
                            "databaseIndex": "0",
                        },
                        "authenticationRef": {"name": name},
                    }
                ],
            },
        },
    ]


def _secret_for_queue(plan: Plan, name: str, user: str, queue: QueuePlan) -> dict[str, Any]:
    secret = _secret(
        plan,
        name,
        {
            "BRASS_REDIS_URL": plan.url(user),
            "username": user,
            "password": plan.password(user),
        },
    )
    secret["metadata"]["annotations"] = {"brass.io/queue": queue.queue}
    return secret
