"""The Docker backend: each worker is one hardened container of its service's image.

A container runs ``python -m brass_worker`` (the supervisor) behind ``--init`` (tini signals the
supervisor only, never the service process), as user 10001, with a read-only root and a tmpfs
``/tmp``, no capabilities, ``no-new-privileges``, memory, CPU and pids limits, and thread pools
sized to its CPUs. Its datasets are bind-mounted read-only at ``/datasets/<resource>`` (one
host folder per dataset version, shared by every worker of it). It has **no network**: it
reaches Valkey through the Unix socket mounted at ``/run/brass`` (``Settings.valkey_socket``)
as its queue's ACL user. A service that needs a network (an outside API, a licence server)
is loaded with ``brass load --network NAME``; its workers join that Docker network only if
the operator lists it in ``BRASS_WORKER_NETWORKS``, else they are not started, with the
reason in the orchestrator's log.

Containers carry labels (service, version, queue, worker id, and this Brass's instance), and
the worker id is the container's name; an orchestrator restarting finds its running containers
by label (``list``) and adopts them. Stops run in threads: SIGTERM, then SIGKILL after the
grace period the orchestrator gives (what is left of the deadline of the call the worker
holds), without blocking the control loop.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from brass import valkey
from brass.settings import Settings
from orchestrator.backend import WorkerHandle, WorkerSpec
from orchestrator.process import LOGS_KEPT, prune_logs

__all__ = ["DockerBackend"]

log = logging.getLogger("brass.orchestrator")

LABEL = "io.brass"
SOCKET_DIR_IN_CONTAINER = "/run/brass"
DATASETS_IN_CONTAINER = "/datasets"
#: The settings a worker reads (its Valkey URL is given apart).
WORKER_SETTINGS = (
    "debug",
    "call_timeout_s",
    "lease_ms",
    "max_deliveries",
    "result_ttl_s",
    "sync_result_ttl_s",
)
#: Lines of a failed worker's log kept after its container is removed.
LOG_LINES_KEPT = 500
#: The user workers run as, and the size of their ``/tmp``.
WORKER_USER = "10001:10001"
TMP_SIZE_MB = 256
#: How long container states read from the engine are trusted (one listing per step).
_STATE_TTL_S = 0.2


def instance_of(settings: Settings) -> str:
    """A name for this Brass (its data folder), so two on one engine keep apart."""
    return hashlib.sha256(str(Path(settings.data_dir).resolve()).encode()).hexdigest()[:12]


def image_of(spec: WorkerSpec) -> str:
    """The image a worker of ``spec`` runs; a service loaded from a host path has none."""
    image = spec.launch.get("image")
    if spec.launch.get("kind") != "image" or not image:
        raise ValueError(
            f"{spec.service_ref} was loaded from a host path (launch kind "
            f"{spec.launch.get('kind')!r}): container backends run images (brass images build)"
        )
    return str(image)


def worker_command(spec: WorkerSpec, worker_id: str) -> tuple[list[str], list[tuple[str, str]]]:
    """The worker's command line, and its dataset mounts as (host folder, path inside)."""
    command = ["python", "-m", "brass_worker", spec.service_ref, "--id", worker_id]
    binds = []
    for mount in spec.mounts:
        inside = f"{DATASETS_IN_CONTAINER}/{mount.resource}"
        binds.append((str(mount.source), inside))
        command += ["--bind", f"{mount.resource}={mount.dataset}={inside}"]
    return command, binds


def allowed_network(spec: WorkerSpec, settings: Settings) -> str | None:
    """The network a service asks its workers to join, if the operator allows it (None: the
    service asks for none)."""
    wanted = spec.launch.get("network")
    if not wanted:
        return None
    allowed = {n.strip() for n in settings.worker_networks.split(",") if n.strip()}
    if wanted not in allowed:
        raise ValueError(
            f"{spec.service_ref} asks for the network {wanted!r}, which the operator has "
            "not allowed (BRASS_WORKER_NETWORKS)"
        )
    return str(wanted)


def worker_environment(settings: Settings, redis_url: str) -> dict[str, str]:
    """A worker container's environment: only the settings a worker reads (an image of
    another Brass version may not know the rest, and a worker refuses settings it does not
    know; host paths mean nothing inside: it is told its mounts), its Valkey URL, and thread
    pools sized to its CPUs."""
    env = settings.to_env()
    threads = str(max(1, int(settings.worker_cpus)))
    return {
        **{f"BRASS_{n.upper()}": env[f"BRASS_{n.upper()}"] for n in WORKER_SETTINGS},
        "BRASS_REDIS_URL": redis_url,
        "OMP_NUM_THREADS": threads,
        "OPENBLAS_NUM_THREADS": threads,
        "MKL_NUM_THREADS": threads,
    }


def socket_url(url: str, socket: Path) -> str:
    """The credentials of ``url``, over Valkey's socket as it is seen inside a container."""
    parts = urlsplit(url)
    auth = ""
    if parts.username or parts.password:
        auth = f"{parts.username or ''}:{parts.password or ''}@"
    return f"unix://{auth}{SOCKET_DIR_IN_CONTAINER}/{socket.name}?db=0"


def refuse_several_servers(settings: Settings, backend: str) -> None:
    """Workers that reach Valkey through its socket reach one server: a Sentinel or Cluster
    URL names several, over TCP."""
    if valkey.kind(settings.redis_url) != valkey.SERVER:
        raise ValueError(
            f"{backend}'s workers reach Valkey through its Unix socket, one server: with a "
            "Sentinel or Cluster BRASS_REDIS_URL use the Swarm backend with "
            "BRASS_SWARM_NETWORK (and no BRASS_VALKEY_SOCKET), or Kubernetes"
        )


def worker_labels(spec: WorkerSpec, instance: str) -> dict[str, str]:
    """The labels of a worker's container (or Swarm service): who it serves, for whom."""
    return {
        LABEL: "worker",
        f"{LABEL}.instance": instance,
        f"{LABEL}.service": spec.info.service,
        f"{LABEL}.version": str(spec.info.version),
        f"{LABEL}.queue": spec.queue,
    }


class DockerBackend:
    def __init__(self, settings: Settings, client: Any = None) -> None:
        import docker  # an optional dependency: only this backend needs it

        if not settings.valkey_socket:
            raise ValueError("the Docker backend needs BRASS_VALKEY_SOCKET (Valkey's Unix socket)")
        refuse_several_servers(settings, "the Docker backend")
        self.settings = settings
        self.client = client or docker.from_env()
        self.instance = instance_of(settings)
        self.socket = Path(settings.valkey_socket)
        self._states: dict[str, tuple[str, int | None]] = {}
        self._read_at = 0.0
        self._stopping: dict[str, threading.Thread] = {}

    # --- start ----------------------------------------------------------------------------

    def start(self, spec: WorkerSpec) -> WorkerHandle:
        image = image_of(spec)
        command, binds = worker_command(spec, spec.worker_id)
        volumes = {
            str(self.socket.parent): {"bind": SOCKET_DIR_IN_CONTAINER, "mode": "ro"},
            **{source: {"bind": inside, "mode": "ro"} for source, inside in binds},
        }
        cpus = self.settings.worker_cpus
        container = self.client.containers.run(
            image,
            command,
            name=spec.worker_id,
            detach=True,
            init=True,
            user=WORKER_USER,
            read_only=True,
            tmpfs={"/tmp": f"rw,size={TMP_SIZE_MB}m"},
            cap_drop=["ALL"],
            security_opt=["no-new-privileges"],
            mem_limit=f"{self.settings.worker_memory_mb}m",
            nano_cpus=int(cpus * 1e9),
            pids_limit=self.settings.worker_pids,
            network_mode=allowed_network(spec, self.settings) or "none",
            environment=worker_environment(
                self.settings, socket_url(spec.redis_url or self.settings.redis_url, self.socket)
            ),
            labels={**worker_labels(spec, self.instance), f"{LABEL}.worker": spec.worker_id},
            volumes=volumes,
        )
        self._read_at = 0.0
        return WorkerHandle(spec.worker_id, spec.queue, container.id)

    # --- watch ----------------------------------------------------------------------------

    def _refresh(self) -> None:
        if time.monotonic() - self._read_at < _STATE_TTL_S:
            return
        # ignore_removed: the SDK inspects each container it lists, and a stop thread may
        # remove one in between.
        found = self.client.containers.list(
            all=True,
            filters={"label": [f"{LABEL}.instance={self.instance}"]},
            ignore_removed=True,
        )
        self._states = {c.id: (c.status, c.attrs["State"].get("ExitCode")) for c in found}
        self._read_at = time.monotonic()

    def alive(self, handle: WorkerHandle) -> bool:
        self._refresh()
        status, _ = self._states.get(handle.ref, ("gone", None))
        return status in ("created", "running", "restarting")

    def exit_code(self, handle: WorkerHandle) -> int | None:
        self._refresh()
        _, code = self._states.get(handle.ref, ("gone", None))
        if code:
            self._keep_log(handle)
        self._remove(handle.ref)
        return None if code is None else int(code)

    def _keep_log(self, handle: WorkerHandle) -> None:
        """The last lines of a worker that failed, kept where ``brass logs`` looks (its
        container is removed)."""
        import docker.errors

        service = handle.queue.partition("@")[0]
        folder = self.settings.worker_log_dir(service)
        try:
            text = self.client.containers.get(handle.ref).logs(tail=LOG_LINES_KEPT)
            folder.mkdir(parents=True, exist_ok=True)
            prune_logs(folder, LOGS_KEPT - 1)
            (folder / f"{handle.worker_id}.log").write_bytes(text)
        except (docker.errors.APIError, OSError) as exc:
            log.warning("could not keep the log of %s: %s", handle.worker_id, exc)

    # --- stop -----------------------------------------------------------------------------

    def stop(self, handle: WorkerHandle, grace_s: float) -> None:
        """SIGTERM now (the worker drains), SIGKILL after ``grace_s``, in a thread."""
        if handle.ref in self._stopping:
            return
        thread = threading.Thread(
            target=self._stop,
            args=(handle.ref, grace_s),
            name=f"stop-{handle.worker_id}",
            daemon=True,
        )
        self._stopping[handle.ref] = thread
        thread.start()

    def stop_all(self, handles: list[WorkerHandle], grace_s: float) -> None:
        for handle in handles:
            self.stop(handle, grace_s)
        for handle in handles:
            thread = self._stopping.get(handle.ref)
            if thread is not None:
                thread.join(grace_s + 30)

    def _stop(self, ref: str, grace_s: float) -> None:
        import docker.errors

        try:
            self.client.containers.get(ref).stop(timeout=max(1, round(grace_s)))
        except docker.errors.NotFound:
            pass
        except docker.errors.APIError as exc:
            log.warning("stopping container %s: %s", ref[:12], exc)
        self._remove(ref)
        self._stopping.pop(ref, None)

    def _remove(self, ref: str) -> None:
        import docker.errors

        with contextlib.suppress(docker.errors.NotFound, docker.errors.APIError):
            self.client.containers.get(ref).remove(force=False)

    # Last: within the class, ``list`` names this method from here on.
    def list(self) -> list[WorkerHandle]:
        """Running workers of this Brass (adopted after a restart); exited ones an earlier
        orchestrator never reaped are removed on the way."""
        mine = {"label": [f"{LABEL}.instance={self.instance}"]}
        for status in ("exited", "dead"):
            listed = self.client.containers.list(
                all=True, filters={**mine, "status": status}, ignore_removed=True
            )
            for gone in listed:
                self._remove(gone.id)
        found = self.client.containers.list(
            filters={**mine, "status": "running"}, ignore_removed=True
        )
        return [
            WorkerHandle(c.labels[f"{LABEL}.worker"], c.labels[f"{LABEL}.queue"], c.id)
            for c in found
        ]
