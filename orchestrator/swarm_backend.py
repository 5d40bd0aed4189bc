"""The Swarm backend: one Docker Swarm service per queue, its replica count set by the policy.

The orchestrator decides how many workers a queue needs, as with every backend; here it hands
that number to Swarm (``scale``), and Swarm does the rest: it starts the tasks, places them
on nodes, restarts one that dies, and, when the number goes down, picks which replica stops.
A stopping replica gets SIGTERM (through ``--init``) and drains: it finishes its call and
takes no other; Swarm kills it only after the service's ``stop_grace_period``, which is the
default call deadline plus ``STOP_MARGIN_S``. The drain is what protects calls, not the choice
of replica; a call that outlives the grace (it asked for a longer deadline) is queued again
by the orchestrator once its worker is gone.

Each step the orchestrator lists the tasks (``list``): a task is a worker, its id
``w-<task id>`` (the task's host name, which the worker puts in its id), *starting* until its
first heartbeat; a task Swarm is shutting down is *draining*; a task that ended is reaped as a
Docker backend's container is (its calls queued again, a failed start backing the queue off
and marking it unavailable).

Containers are hardened as the Docker backend's: user 10001, read-only root, a tmpfs
``/tmp``, no capabilities, ``--init``, CPU, memory and pids limits, datasets bind-mounted
read-only (the path must exist on every node that may run the task: an NFS export or a
volume driver's mount, ``docs/scaling.md``). Swarm has no ``--network none``: each queue gets
an *internal* overlay network of its own, which reaches nothing but the queue's other
replicas. Workers reach Valkey through its Unix socket (``BRASS_VALKEY_SOCKET``, this node
only) or, across nodes, on ``BRASS_SWARM_NETWORK`` at ``BRASS_REDIS_URL``'s address; always as
their queue's ACL user. ``no-new-privileges`` is asked for, but Engine API 1.41 (Docker 20.10)
ignores it for services; with no capabilities a setuid binary gains none.

Services carry the Docker backend's labels, so an orchestrator that restarts finds them and
their tasks (adoption); a service scaled to zero is removed, with its network, once its last
task has gone. Images must be present on every node (a registry, or built on each).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import time
from pathlib import Path
from typing import Any

from brass.settings import Settings
from orchestrator.backend import WorkerHandle, WorkerSpec
from orchestrator.docker_backend import (
    LABEL,
    LOG_LINES_KEPT,
    SOCKET_DIR_IN_CONTAINER,
    TMP_SIZE_MB,
    WORKER_USER,
    allowed_network,
    image_of,
    instance_of,
    refuse_several_servers,
    socket_url,
    worker_command,
    worker_environment,
    worker_labels,
)
from orchestrator.process import LOGS_KEPT, prune_logs

__all__ = ["SwarmBackend", "task_worker_id"]

log = logging.getLogger("brass.orchestrator")

#: Task states before the task's end (``docker service ps``).
LIVE_STATES = frozenset(
    {"new", "allocated", "pending", "assigned", "accepted", "preparing", "ready", "starting",
     "running"}
)  # fmt: skip
#: How long Swarm waits before it restarts a replica that exited.
RESTART_DELAY_S = 1.0
#: How often networks left by removed services are looked for.
NETWORK_SWEEP_S = 30.0
#: How long task states read from the engine are trusted (one listing per step).
_STATE_TTL_S = 0.2


def task_worker_id(task_id: str) -> str:
    """The worker id of a Swarm task (its host name is its task id)."""
    return f"w-{task_id}"


class SwarmBackend:
    def __init__(self, settings: Settings, client: Any = None) -> None:
        import docker  # an optional dependency: only container backends need it

        if not settings.valkey_socket and not settings.swarm_network:
            raise ValueError(
                "the Swarm backend needs BRASS_VALKEY_SOCKET (Valkey's Unix socket, workers on "
                "this node) or BRASS_SWARM_NETWORK (a network on which workers reach "
                "BRASS_REDIS_URL)"
            )
        if settings.valkey_socket:
            refuse_several_servers(settings, "the Swarm backend with BRASS_VALKEY_SOCKET")
        self.settings = settings
        self.client = client or docker.from_env()
        swarm = self.client.info().get("Swarm", {})
        if swarm.get("LocalNodeState") != "active" or not swarm.get("ControlAvailable"):
            raise RuntimeError(
                "the Swarm backend needs this Docker engine to be a Swarm manager "
                "(docker swarm init, or run on a manager node)"
            )
        self.instance = instance_of(settings)
        self.socket = Path(settings.valkey_socket) if settings.valkey_socket else None
        #: Service id -> its queue and replica count; task id -> the task, as last read.
        self._services: dict[str, tuple[str, int]] = {}
        self._tasks: dict[str, dict[str, Any]] = {}
        self._read_at = 0.0
        self._networks_swept_at = 0.0

    def service_name(self, queue: str) -> str:
        """A queue's Swarm service (and network) name: valid, short, and this Brass's."""
        digest = hashlib.sha256(queue.encode()).hexdigest()[:12]
        return f"brass-{self.instance}-{digest}"

    # --- scale ----------------------------------------------------------------------------

    def scale(self, queue: str, replicas: int, spec: WorkerSpec | None) -> None:
        import docker.errors

        api = self.client.api
        for attempt in range(3):
            try:
                current = api.inspect_service(self.service_name(queue))
            except docker.errors.NotFound:
                if replicas > 0:
                    if spec is None:
                        raise ValueError(f"scaling {queue} up needs its worker spec") from None
                    self._create(spec, replicas)
                return
            # The spec as it is, with only the count changed: docker-py's own update
            # rewrites the task template, and a changed template replaces every replica.
            held = current["Spec"]
            if held.get("Mode", {}).get("Replicated", {}).get("Replicas") == replicas:
                break
            held["Mode"] = {"Replicated": {"Replicas": replicas}}
            url = api._url("/services/{0}/update", current["ID"])
            try:
                params = {"version": current["Version"]["Index"]}
                api._raise_for_status(api._post_json(url, data=held, params=params))
                break
            except docker.errors.APIError as exc:
                # "update out of sequence": the service changed since it was read.
                if attempt == 2 or "out of sequence" not in str(exc):
                    raise
        self._read_at = 0.0

    def _create(self, spec: WorkerSpec, replicas: int) -> None:
        import docker.errors
        import docker.types

        image = image_of(spec)
        name = self.service_name(spec.queue)
        labels = worker_labels(spec, self.instance)
        command, binds = worker_command(spec, task_worker_id("{host}"))
        mounts = [
            docker.types.Mount(inside, source, type="bind", read_only=True)
            for source, inside in binds
        ]
        mounts.append(docker.types.Mount("/tmp", None, type="tmpfs", tmpfs_size=TMP_SIZE_MB << 20))
        url = spec.redis_url or self.settings.redis_url
        if self.socket is not None:
            source = str(self.socket.parent)
            mounts.append(
                docker.types.Mount(SOCKET_DIR_IN_CONTAINER, source, type="bind", read_only=True)
            )
            url = socket_url(url, self.socket)
        networks = [self._private_network(name, labels)]
        if self.settings.swarm_network:
            networks.append(self.settings.swarm_network)
        wanted = allowed_network(spec, self.settings)
        if wanted:
            networks.append(wanted)
        # The API's own field names: docker-py's types lack pids limits and privileges.
        container = {
            "Image": image,
            "Command": command,
            "Hostname": "{{.Task.ID}}",
            "Env": [f"{k}={v}" for k, v in worker_environment(self.settings, url).items()],
            "User": WORKER_USER,
            "ReadOnly": True,
            "Init": True,
            "CapabilityDrop": ["ALL"],
            "Privileges": {"NoNewPrivileges": True},
            "StopGracePeriod": int(self.grace_s * 1e9),
            "Labels": labels,
            "Mounts": mounts,
        }
        definition = {
            "Name": name,
            "Labels": labels,
            "TaskTemplate": {
                "ContainerSpec": container,
                "Resources": {
                    "Limits": {
                        "NanoCPUs": int(self.settings.worker_cpus * 1e9),
                        "MemoryBytes": self.settings.worker_memory_mb << 20,
                        "Pids": self.settings.worker_pids,
                    }
                },
                "RestartPolicy": {"Condition": "any", "Delay": int(RESTART_DELAY_S * 1e9)},
                "Networks": [{"Target": n} for n in networks],
            },
            "Mode": {"Replicated": {"Replicas": replicas}},
        }
        api = self.client.api
        try:
            api._result(api._post_json(api._url("/services/create"), data=definition), True)
        except docker.errors.APIError as exc:
            if exc.status_code != 409:  # another orchestrator made it first: scale that one
                raise
            self.scale(spec.queue, replicas, spec)
        log.info("swarm service %s for %s: %d replicas", name, spec.queue, replicas)
        self._read_at = 0.0

    @property
    def grace_s(self) -> float:
        """How long a stopping replica may drain: the default call deadline, and a margin."""
        from orchestrator.control import STOP_MARGIN_S

        return self.settings.call_timeout_s + STOP_MARGIN_S

    def _private_network(self, name: str, labels: dict[str, str]) -> str:
        """The queue's own internal overlay network (Swarm has no ``none``)."""
        import docker.errors

        try:
            self.client.networks.create(
                name, driver="overlay", internal=True, labels=labels, check_duplicate=True
            )
        except docker.errors.APIError as exc:
            if exc.status_code != 409:
                raise
        return name

    # --- watch ----------------------------------------------------------------------------

    def _refresh(self) -> None:
        import docker.errors

        if time.monotonic() - self._read_at < _STATE_TTL_S:
            return
        tasks: list[Any] = []
        for attempt in range(3):
            services = self.client.api.services(
                filters={"label": f"{LABEL}.instance={self.instance}"}
            )
            self._services = {
                s["ID"]: (
                    s["Spec"]["Labels"][f"{LABEL}.queue"],
                    int(s["Spec"].get("Mode", {}).get("Replicated", {}).get("Replicas", 0)),
                )
                for s in services
            }
            ids = list(self._services)
            try:
                tasks = self.client.api.tasks(filters={"service": ids}) if ids else []
                break
            except docker.errors.NotFound:  # a service removed since (its queue went idle)
                if attempt == 2:
                    raise
        self._tasks = {t["ID"]: t for t in tasks if t.get("ServiceID") in self._services}
        self._read_at = time.monotonic()

    def _state(self, task_id: str) -> str:
        task = self._tasks.get(task_id)
        return str(task["Status"]["State"]) if task else "gone"

    def alive(self, handle: WorkerHandle) -> bool:
        self._refresh()
        return self._state(handle.ref) in LIVE_STATES

    def exit_code(self, handle: WorkerHandle) -> int | None:
        self._refresh()
        task = self._tasks.get(handle.ref)
        if task is None:
            return None
        status = task["Status"].get("ContainerStatus") or {}
        code = status.get("ExitCode")
        if code:
            self._keep_log(handle, status.get("ContainerID"))
        return None if code is None else int(code)

    def _keep_log(self, handle: WorkerHandle, container_id: str | None) -> None:
        """The last lines of a replica that failed, where ``brass logs`` looks (its
        container is on this node; Swarm prunes old tasks' containers)."""
        import docker.errors

        if not container_id:
            return
        folder = self.settings.worker_log_dir(handle.queue.partition("@")[0])
        try:
            text = self.client.containers.get(container_id).logs(tail=LOG_LINES_KEPT)
            folder.mkdir(parents=True, exist_ok=True)
            prune_logs(folder, LOGS_KEPT - 1)
            (folder / f"{handle.worker_id}.log").write_bytes(text)
        except docker.errors.NotFound:  # on another node
            pass
        except (docker.errors.APIError, OSError) as exc:
            log.warning("could not keep the log of %s: %s", handle.worker_id, exc)

    # --- stop -----------------------------------------------------------------------------

    def stop_all(self, handles: list[WorkerHandle], grace_s: float) -> None:
        """Scale every queue of this Brass to zero, wait (up to ``grace_s``, and the time
        Swarm takes to stop them) for the replicas to drain, and remove the services."""
        self._read_at = 0.0
        self._refresh()
        queues = {queue for queue, _ in self._services.values()} | {h.queue for h in handles}
        for queue in queues:
            with contextlib.suppress(Exception):  # each queue as far as it goes
                self.scale(queue, 0, None)
        until = time.monotonic() + max(grace_s, 1.0) + 30
        while time.monotonic() < until:
            self._read_at = 0.0
            self._refresh()
            if not any(self._state(t) in LIVE_STATES for t in self._tasks):
                break
            time.sleep(0.5)
        self._remove_idle(force=True)

    def _remove_idle(self, force: bool = False) -> None:
        """Remove the services scaled to zero whose tasks have all ended (``force``: every
        service of this Brass, at shutdown), then the networks no service uses."""
        import docker.errors

        live = {t["ServiceID"] for t in self._tasks.values() if self._state(t["ID"]) in LIVE_STATES}
        removed = False
        for service_id, (queue, replicas) in list(self._services.items()):
            if not force and (replicas or service_id in live):
                continue
            with contextlib.suppress(docker.errors.NotFound):
                self.client.api.remove_service(service_id)
                log.info("removed swarm service %s of %s", self.service_name(queue), queue)
            self._services.pop(service_id, None)
            removed = True
        now = time.monotonic()
        if removed or force or now - self._networks_swept_at > NETWORK_SWEEP_S:
            self._networks_swept_at = now
            self._sweep_networks(wait_s=10.0 if force else 0.0)

    def _sweep_networks(self, wait_s: float) -> None:
        """Remove this Brass's queue networks that no service uses. A removed service's
        containers leave its network a few seconds later: one still in use is left for the
        next sweep (``wait_s``: or retried for that long, at shutdown)."""
        import docker.errors

        names = {self.service_name(queue) for queue, _ in self._services.values()}
        mine = self.client.networks.list(filters={"label": f"{LABEL}.instance={self.instance}"})
        until = time.monotonic() + wait_s
        for network in mine:
            if network.name in names:
                continue
            while True:
                try:
                    network.remove()
                    break
                except docker.errors.NotFound:
                    break
                except docker.errors.APIError:  # containers still attached
                    if time.monotonic() >= until:
                        break
                    time.sleep(0.25)

    # Last: within the class, ``list`` names this method from here on.
    def list(self) -> list[WorkerHandle]:
        """Every live replica of this Brass's services (marked draining when Swarm is
        stopping it); services scaled to zero with no replica left are removed."""
        self._refresh()
        self._remove_idle()
        handles = []
        for task_id, task in self._tasks.items():
            if self._state(task_id) not in LIVE_STATES:
                continue
            queue, _ = self._services.get(task["ServiceID"], ("", 0))
            if not queue:
                continue
            draining = task.get("DesiredState") not in ("running", "ready", "accepted")
            handles.append(WorkerHandle(task_worker_id(task_id), queue, task_id, draining))
        return handles
