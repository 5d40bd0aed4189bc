"""Typed settings, read once at each entry point from ``BRASS_*`` environment variables.

Every variable with the ``BRASS_`` prefix must name a field here: a misspelt setting is an
error, not silently ignored. Nothing reads the environment at import.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from brass import valkey

__all__ = ["DEFAULT_URL", "PREFIX", "Settings", "SettingsError"]

PREFIX = "BRASS_"
#: Where clients and command-line tools look for a gateway when told nothing else.
DEFAULT_URL = "http://127.0.0.1:8888"
LOOPBACK_HOSTS = ("127.0.0.1", "::1", "localhost")


class SettingsError(ValueError):
    pass


def _default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "brass"


@dataclass(frozen=True)
class Settings:
    """Every knob of a Brass deployment. Units are in the names."""

    #: Redis/Valkey URL; empty means ``brass up`` starts an embedded Valkey.
    redis_url: str = ""
    #: The gateway URL clients and command-line tools talk to (empty: ``client_url``).
    url: str = ""
    host: str = "127.0.0.1"
    port: int = 8888
    data_dir: Path = field(default_factory=_default_data_dir)
    debug: bool = False
    #: Largest call body the gateway accepts (413 above it).
    max_body_bytes: int = 64 * 1024 * 1024
    #: Largest single dataset file upload.
    max_upload_bytes: int = 4 * 1024 * 1024 * 1024
    #: Largest body of any other request (loading a service, creating a dataset, a key):
    #: refused before it is read. The largest example spec is ~21 KB.
    max_request_bytes: int = 1024 * 1024
    #: Default deadline of a call when the caller gives no ``timeout_s``.
    call_timeout_s: float = 300.0
    #: How long a synchronous call waits for a worker to take it before answering 503.
    queue_wait_s: float = 30.0
    #: A worker's claim on a call; extended while it runs, reclaimed by others after it lapses.
    lease_ms: int = 15_000
    #: Deliveries of one call before it is dead-lettered (every worker that took it died).
    max_deliveries: int = 3
    #: How long results of asynchronous calls are kept.
    result_ttl_s: int = 3600
    #: How long results of synchronous calls are kept (for retried deliveries and late lookups).
    sync_result_ttl_s: int = 120
    #: The API key clients and command-line tools send (``Authorization: Bearer``).
    api_key: str = ""
    #: Whether anonymous callers may call services: ``auto`` (yes when the gateway listens on
    #: a loopback address only), ``yes`` or ``no``. Every write needs a key regardless.
    public_calls: str = "auto"
    #: ``Host`` names the gateway answers to, comma-separated; empty: loopback names and
    #: ``host``; ``*``: any (behind a proxy that checks them).
    allowed_hosts: str = ""
    #: Origins whose pages may send non-GET requests (CORS), comma-separated.
    cors_origins: str = ""
    #: A connection that sends no complete request headers for this long is closed (idle
    #: keep-alive connections and slow clients alike).
    idle_connection_timeout_s: float = 30.0
    #: The longest a request body may take to arrive.
    body_timeout_s: float = 600.0
    #: Open connections one gateway process keeps; more are answered 503 and closed.
    max_connections: int = 10_000
    #: On SIGTERM the gateway stops accepting, and waits this long for the results of the
    #: synchronous calls in flight; then each left is answered ``503 GatewayStopping``.
    shutdown_grace_s: float = 30.0
    #: The listen backlog (connections the kernel queues before the gateway accepts them).
    listen_backlog: int = 1024
    #: Gateway processes sharing the port (``SO_REUSEPORT``: the kernel spreads connections
    #: over them; Linux). On 2 cores a second adds 7-9% throughput and ~0.1 ms of latency
    #: (``bench/RESULTS.md``); more pay where cores are spare. Each serves its own
    #: ``/metrics``.
    gateway_processes: int = 1
    #: Calls per second one key (or one anonymous address) may make; 0: unlimited. A key's own
    #: ``rate_per_s`` overrides it. Bursts of twice the rate (at least 1) pass.
    call_rate_per_s: float = 0.0
    #: Replicas that must hold a call before the gateway answers for it (Valkey's ``WAIT``,
    #: up to 1 s): a failover then loses no call a caller was told of. -1: 1 with a
    #: Sentinel URL, else 0. Too few replicas within the second is logged and counted
    #: (``brass_replica_wait_short_total``), and the call goes on; to refuse writes then
    #: instead, set ``min-replicas-to-write`` on the primary.
    replica_acks: int = -1
    #: Where workers run: ``process`` (local processes; code from host paths), ``docker``
    #: (one hardened container per worker; services loaded as images) or ``swarm`` (one
    #: Docker Swarm service per queue, its replica count set by the orchestrator).
    backend: str = "process"
    #: Valkey's Unix socket, the only way into Valkey from a container (``brass up --backend
    #: docker`` sets it); its folder is mounted into every worker container.
    valkey_socket: str = ""
    #: When the embedded Valkey writes its append-only file to disk: ``everysec`` (a crash of
    #: the machine or a SIGKILL of Valkey may lose the last second of accepted calls) or
    #: ``always`` (nothing accepted is lost; each write waits for the disk, ~0.1-0.3 ms).
    valkey_fsync: str = "everysec"
    #: Docker networks a service may ask its workers to join (``launch["network"]``, set by
    #: ``brass load --network``), comma-separated. Workers of every other service have no
    #: network at all: only Valkey's socket.
    worker_networks: str = ""
    #: Swarm: the network (an attachable overlay) on which workers reach Valkey at
    #: ``BRASS_REDIS_URL``'s address, when they run on more than this node. Empty: they reach
    #: it through ``BRASS_VALKEY_SOCKET``, which only this node has.
    swarm_network: str = ""
    #: Limits of one worker container.
    worker_cpus: float = 1.0
    worker_memory_mb: int = 2048
    worker_pids: int = 512
    #: Orchestrator: workers per queue unless a service was given its own (``brass scale``):
    #: at least ``min_workers`` for the latest version of a service without data resources
    #: (every other queue may go to zero), at most ``max_workers``.
    min_workers: int = 0
    max_workers: int = 8
    #: Calls (waiting or running) per worker the orchestrator aims at.
    target_per_worker: float = 1.0
    #: Fewer workers only once the load has asked for fewer for this long...
    downscale_delay_s: float = 30.0
    #: ... and none only after this long without any work.
    idle_to_zero_s: float = 300.0
    #: More workers only once the load per worker exceeds the target by this fraction.
    scale_tolerance: float = 0.1

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: Any) -> Settings:
        """Build settings from ``environ`` (default ``os.environ``), then ``overrides``."""
        environ = os.environ if environ is None else environ
        known = {f.name: f for f in fields(cls)}
        values: dict[str, Any] = {}
        for key, text in environ.items():
            if not key.startswith(PREFIX):
                continue
            name = key[len(PREFIX) :].lower()
            if name not in known:
                raise SettingsError(
                    f"unknown setting {key}; known settings are "
                    + ", ".join(PREFIX + n.upper() for n in known)
                )
            values[name] = _parse(known[name], text, key)
        values.update({k: v for k, v in overrides.items() if v is not None})
        unknown = set(values) - set(known)
        if unknown:
            raise SettingsError(f"unknown settings {sorted(unknown)}")
        return cls(**values)

    def to_env(self) -> dict[str, str]:
        """These settings as ``BRASS_*`` variables, to hand to a child process."""
        env = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool):
                value = "1" if value else "0"
            env[PREFIX + f.name.upper()] = str(value)
        return env

    def __post_init__(self) -> None:
        if self.public_calls not in ("auto", "yes", "no"):
            raise SettingsError(
                f"BRASS_PUBLIC_CALLS={self.public_calls!r}: must be auto, yes or no"
            )
        if self.valkey_fsync not in ("always", "everysec"):
            raise SettingsError(
                f"BRASS_VALKEY_FSYNC={self.valkey_fsync!r}: must be always or everysec"
            )
        if self.backend not in ("process", "docker", "swarm"):
            raise SettingsError(f"BRASS_BACKEND={self.backend!r}: must be process, docker or swarm")
        if self.redis_url:
            try:
                valkey.parse(self.redis_url)
            except ValueError as exc:
                raise SettingsError(f"BRASS_REDIS_URL: {exc}") from None
        if self.replica_acks < -1:
            raise SettingsError(
                f"BRASS_REPLICA_ACKS={self.replica_acks}: must be -1 (automatic), 0 or more"
            )
        if self.replica_acks > 0 and valkey.kind(self.redis_url) == valkey.CLUSTER:
            raise SettingsError(
                "BRASS_REPLICA_ACKS: waiting for replicas is not supported on a Cluster URL"
            )
        if not 1 <= self.gateway_processes <= 256:
            raise SettingsError(
                f"BRASS_GATEWAY_PROCESSES={self.gateway_processes}: must be from 1 to 256"
            )

    def wanted_replica_acks(self) -> int:
        """``replica_acks``, with -1 resolved for this ``redis_url``."""
        if self.replica_acks >= 0:
            return self.replica_acks
        return 1 if valkey.kind(self.redis_url) == valkey.SENTINEL else 0

    def replace(self, **changes: Any) -> Settings:
        return dataclasses.replace(self, **changes)

    @property
    def url_file(self) -> Path:
        """Where a running ``brass up`` records its URL, for clients to find it."""
        return self.data_dir / "url"

    def recorded_url(self) -> str:
        """The URL a running ``brass up`` with this data folder recorded ("" if none)."""
        try:
            recorded = self.url_file.read_text().strip()
        except OSError:
            return ""
        return recorded if recorded.startswith(("http://", "https://")) else ""

    def client_url(self) -> str:
        """The gateway clients talk to: ``url`` (``BRASS_URL``) if set, else the one a
        ``brass up`` with this data folder recorded, else ``DEFAULT_URL``."""
        return self.url or self.recorded_url() or DEFAULT_URL

    def client_key(self, url: str) -> str | None:
        """The API key clients send to ``url``: ``api_key`` (``BRASS_API_KEY``) if set, else
        the admin key kept in this data folder (if this user may read it) for a gateway on
        this machine: while a ``brass up`` runs, only the one it recorded (never another
        process listening on a loopback port); with none recorded (``docker-compose``), any
        loopback address. Else none."""
        if self.api_key:
            return self.api_key
        target = urlsplit(url)
        recorded = self.recorded_url()
        if recorded:
            own = urlsplit(recorded)
            mine = (target.hostname, target.port) == (own.hostname, own.port)
        else:
            mine = True
        if (
            mine
            and (target.hostname or "").lower() in LOOPBACK_HOSTS
            and os.access(self.admin_key_file, os.R_OK)
        ):
            return self.admin_key_file.read_text().strip() or None
        return None

    @property
    def admin_key_file(self) -> Path:
        """Where ``brass up`` keeps the operator's admin key (mode 0600)."""
        return self.data_dir / "admin.key"

    def worker_log_dir(self, service: str) -> Path:
        """Where the logs of ``service``'s workers are kept (``brass logs`` reads them)."""
        return self.data_dir / "logs" / service

    @property
    def loopback_only(self) -> bool:
        """Whether the gateway listens on a loopback address only."""
        return self.host in LOOPBACK_HOSTS

    @property
    def calls_are_public(self) -> bool:
        if self.public_calls == "auto":
            return self.loopback_only
        return self.public_calls == "yes"

    def host_names(self) -> frozenset[str] | None:
        """The ``Host`` names to answer to; None: any."""
        if self.allowed_hosts.strip() == "*":
            return None
        given = {h.strip().lower() for h in self.allowed_hosts.split(",") if h.strip()}
        if given:
            return frozenset(given)
        names = set(LOOPBACK_HOSTS) | {"localhost"}
        if self.host not in ("0.0.0.0", "::", ""):
            names.add(self.host.lower())
        return frozenset(names)

    def origins(self) -> frozenset[str]:
        return frozenset(o.strip().rstrip("/") for o in self.cors_origins.split(",") if o.strip())


def _parse(f: dataclasses.Field[Any], text: str, key: str) -> Any:
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    try:
        if kind == "bool":
            lowered = text.strip().lower()
            if lowered in ("1", "true", "yes", "on"):
                return True
            if lowered in ("0", "false", "no", "off", ""):
                return False
            raise ValueError(text)
        if kind == "int":
            return int(text)
        if kind == "float":
            return float(text)
        if kind == "Path":
            return Path(text).expanduser()
        return text
    except ValueError:
        raise SettingsError(f"{key}={text!r} is not a valid {kind}") from None
