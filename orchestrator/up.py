"""``brass up``: the whole system on one machine.

Starts an embedded Valkey with a password of its own (unless ``BRASS_REDIS_URL`` names a
server), makes the operator's admin key on first start (``<data-dir>/admin.key``), starts the
gateway and the orchestrator with the process backend; loads every service folder of
``services/`` (and of ``--services DIR``) by its manifest, ``service.toml``, and
creates the ``robots/*`` and ``parts/*`` datasets if they are missing. An embedded Valkey that
dies is started again on the same data (its AOF) and port. Ctrl-C or SIGTERM stops
everything: workers drain, then the gateway and Valkey stop. Every child also dies with this
process.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

import httpx

from brass.errors import BrassError
from brass.lifecycle import die_with_parent
from brass.manifest import MANIFEST, Manifest, find_manifests
from brass.settings import Settings
from brass.valkey import connect as connect_valkey
from orchestrator.admin import ensure_admin_key
from orchestrator.backend import Backend, ReplicaBackend
from orchestrator.control import Orchestrator
from orchestrator.embedded import (
    UNIX_PATH_MAX,
    EmbeddedValkey,
    fits_unix_socket,
    stored_password,
)
from orchestrator.process import ProcessBackend, child_env

__all__ = ["find_content_dir", "service_folders", "up"]

log = logging.getLogger("brass.up")
#: How often `brass up` looks at its children, and the longest pause between tries to start
#: its Valkey again.
WATCH_S = 0.2
VALKEY_RETRY_MAX_S = 5.0


def find_content_dir(name: str) -> Path | None:
    """``services/`` or ``datasets/`` of the source tree, else of the working directory."""
    for base in (Path(__file__).resolve().parent.parent, Path.cwd()):
        if (base / name).is_dir():
            return base / name
    return None


def _wait_healthy(url: str, process: subprocess.Popen[bytes], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the gateway exited with code {process.returncode}")
        try:
            if httpx.get(f"{url}/healthz", timeout=1).is_success:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.05)
    raise RuntimeError(f"the gateway did not answer on {url} within {timeout_s:.0f} s")


def service_folders(extra: list[Path], examples: bool = True) -> list[Path]:
    """The service folders to load: those of ``services/`` with a manifest (unless not
    ``examples``), then those of each ``extra`` folder (a service folder, or a folder of
    them). A folder of ``services/`` with a ``service.py`` but no manifest is skipped, said."""
    folders: list[Path] = []
    services_dir = find_content_dir("services") if examples else None
    if services_dir is not None:
        folders += find_manifests(services_dir)
        for file in sorted(services_dir.glob("*/service.py")):
            if not (file.parent / MANIFEST).is_file():
                log.warning(
                    "%s has no %s: not loaded (brass new NAME --dir %s makes one)",
                    file.parent,
                    MANIFEST,
                    file.parent,
                )
    for folder in extra:
        found = find_manifests(folder)
        if not found:
            log.error("%s holds no service folder (no %s in it or below it)", folder, MANIFEST)
        folders += found
    return folders


def load_services(url: str, folders: list[Path], env: dict[str, str]) -> None:
    """Load each service folder by its manifest (a new version only if it changed; its
    worker limits only if it has none). Each runs in its own process: service modules
    share the name ``service``. The gateway logs each load; failures are printed here."""
    for folder in folders:
        result = subprocess.run(
            [
                sys.executable,
                "-m",
                "brass_client.cli",
                "load",
                "--url",
                url,
                "--if-changed",
                "--keep-limits",
                str(folder),
            ],
            env=env,
            capture_output=True,
            text=True,
        )
        if result.returncode:
            log.error("could not load %s: %s", folder, result.stderr.strip())


def make_backend(settings: Settings) -> Backend | ReplicaBackend:
    if settings.backend == "docker":
        from orchestrator.docker_backend import DockerBackend

        return DockerBackend(settings)
    if settings.backend == "swarm":
        from orchestrator.swarm_backend import SwarmBackend

        return SwarmBackend(settings)
    return ProcessBackend(settings)


def load_service_images(url: str, folders: list[Path], settings: Settings, key: str) -> None:
    """Build (if missing) and load the image of each service folder, by its manifest."""
    import docker

    from brass_client.images import ImageError, build_service
    from brass_client.transport import HTTPTransport

    client = docker.from_env()
    cache = settings.data_dir / "image-cache"
    cache.mkdir(parents=True, exist_ok=True)
    http = HTTPTransport(url, "json", api_key=key)
    for folder in folders:
        try:
            manifest = Manifest.read(folder)
            built = build_service(
                client,
                manifest.name,
                folder,
                cache,
                target=f"{manifest.file}:{manifest.class_name}".rstrip(":"),
                build_args=manifest.build_args,
            )
            body: dict[str, Any] = {
                "spec": manifest.apply_bindings(built.spec),
                "launch": built.launch,
                "if_changed": True,
            }
        except (ImageError, OSError, ValueError, BrassError) as exc:
            log.error("could not build the image of %s: %s", folder, exc)
            continue
        if manifest.scaling:
            body.update(scaling=dict(manifest.scaling), keep_limits=True)
        http.request("POST", f"/services/{manifest.name}", json=body)


def create_datasets(url: str, datasets_dir: Path, env: dict[str, str]) -> None:
    """Run every ``datasets/*/recipe.py`` (robots, parts) with ``--if-missing``."""
    for recipe in sorted(datasets_dir.glob("*/recipe.py")):
        result = subprocess.run(
            [sys.executable, str(recipe), "--url", url, "--if-missing"],
            env=env,
            capture_output=True,
            text=True,
        )
        if result.returncode:
            log.error(
                "could not create the %s datasets: %s",
                recipe.parent.name,
                result.stderr.strip()[-2000:],
            )
        elif result.stdout.strip():
            print(result.stdout.strip(), flush=True)


def _url_host(host: str) -> str:
    """Where this machine's clients reach a gateway listening on ``host``."""
    if host in ("0.0.0.0", "::", ""):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def check_exposure(settings: Settings) -> str | None:
    """Why ``brass up`` must not start as configured (None: it may). A gateway reachable
    from other machines must be told whether strangers may call services."""
    if settings.loopback_only or settings.public_calls != "auto":
        return None
    return (
        f"--host {settings.host} makes the gateway reachable from other machines: say "
        "--public-calls to let anyone call services, or --no-public-calls to require an API "
        "key for calls (brass keys create NAME --scope call). Loading services and writing "
        "datasets always need a key."
    )


def watch_children(
    stop: threading.Event, gateway: subprocess.Popen[bytes], valkey: EmbeddedValkey | None
) -> None:
    """Until ``stop`` or the gateway exits: start an embedded Valkey again when it dies (same
    port, password and data), trying with a growing pause while it fails."""
    pause = WATCH_S
    while not stop.is_set() and gateway.poll() is None:
        stop.wait(pause)
        if valkey is None or stop.is_set() or valkey.running:
            pause = WATCH_S
            continue
        log.error("Valkey exited (code %s); starting it again", valkey.exit_code)
        try:
            valkey.start()
            log.warning("Valkey is back on port %d", valkey.port)
            pause = WATCH_S
        except RuntimeError as exc:
            pause = min(pause * 2, VALKEY_RETRY_MAX_S)
            log.error("%s; trying again in %.1f s", exc, pause)


def _record_url(settings: Settings, url: str) -> None:
    """Where clients using this data folder find the gateway (atomically replaced)."""
    partial = settings.url_file.with_suffix(".partial")
    partial.write_text(url + "\n")
    partial.replace(settings.url_file)


#: The backends whose workers are containers, which reach Valkey only through its socket.
CONTAINER_BACKENDS = ("docker", "swarm")


def valkey_socket(settings: Settings, folder: Path) -> Path | None:
    """Where ``brass up``'s Valkey (its data in ``folder``) listens on a Unix socket: in a
    folder of its own, which is what worker containers mount. The gateway, the orchestrator
    and process workers use it too, as a call's messages through Valkey cost less over it
    than over loopback TCP (``bench/RESULTS.md``). None where its path would be too long for a
    socket (a deep data folder): they use loopback TCP then, but containers have no other
    way in, so for those backends that is an error (``RuntimeError``)."""
    path = (folder / "socket" / "valkey.sock").absolute()  # the same path for every process
    if fits_unix_socket(path):
        return path
    if settings.backend in CONTAINER_BACKENDS:
        raise RuntimeError(
            f"Valkey's Unix socket, through which worker containers reach it, cannot be made "
            f"in {settings.data_dir}: its path would be over {UNIX_PATH_MAX} bytes (choose a "
            "shorter --data-dir)"
        )
    return None


def up(settings: Settings, examples: bool = True, service_dirs: tuple[Path, ...] = ()) -> int:
    refusal = check_exposure(settings)
    if refusal is not None:
        print(f"brass up: {refusal}", file=sys.stderr)
        return 2
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, on_signal)
    valkey = None
    gateway = None
    orchestrator = None
    url = ""
    try:
        if not settings.redis_url:
            folder = settings.data_dir / "valkey"
            password = stored_password(folder / "password")
            socket = valkey_socket(settings, folder)
            valkey = EmbeddedValkey(
                folder, password=password, unix_socket=socket, fsync=settings.valkey_fsync
            ).start()
            settings = settings.replace(
                redis_url=valkey.url if socket is None else valkey.socket_url
            )
            if settings.backend in CONTAINER_BACKENDS:
                settings = settings.replace(valkey_socket=str(socket))
        url = f"http://{_url_host(settings.host)}:{settings.port}"
        settings = settings.replace(url=url, api_key="")
        admin_key = ensure_admin_key(connect_valkey(settings.redis_url), settings.admin_key_file)
        print(
            f"Admin key: {settings.admin_key_file} (the brass command finds it there)",
            flush=True,
        )
        env = child_env(settings)
        # Only the loaders get the admin key: never the gateway or a worker (service code).
        loader_env = {**env, "BRASS_API_KEY": admin_key}
        orchestrator = Orchestrator(settings, make_backend(settings))
        # The orchestrator makes the gateway's Valkey user, and makes it again if Valkey
        # restarts (users live in memory).
        gateway = subprocess.Popen(
            [sys.executable, "-m", "brass_server"],
            env={**env, "BRASS_REDIS_URL": orchestrator.users.gateway()},
            start_new_session=True,
            preexec_fn=die_with_parent,
        )
        _wait_healthy(url, gateway)
        runner = threading.Thread(target=orchestrator.run, args=(stop,), name="orchestrator")
        runner.start()
        folders = service_folders(list(service_dirs), examples)
        if settings.backend in CONTAINER_BACKENDS:
            load_service_images(url, folders, settings, admin_key)
        else:
            load_services(url, folders, loader_env)
        datasets_dir = find_content_dir("datasets") if examples else None
        if datasets_dir is not None:
            create_datasets(url, datasets_dir, loader_env)
        _record_url(settings, url)
        print(f"Brass is up at {url}  (data in {settings.data_dir}; Ctrl-C stops)", flush=True)
        print(
            f"Clients on this machine find it (recorded in {settings.url_file}); elsewhere "
            f"set BRASS_URL={url}. `brass status` shows its queues and workers, "
            "`brass logs NAME` a service's worker log.",
            flush=True,
        )
        watch_children(stop, gateway, valkey)
        if gateway.poll() is not None:
            log.error("the gateway exited with code %s; stopping", gateway.returncode)
        stop.set()
        runner.join()
        return 0
    except RuntimeError as exc:
        print(f"brass up: {exc}", file=sys.stderr)
        return 1
    finally:
        stop.set()
        if orchestrator is not None:
            orchestrator.shutdown()
        if gateway is not None and gateway.poll() is None:
            gateway.terminate()  # it answers its calls in flight first (shutdown_grace_s)
            try:
                gateway.wait(settings.shutdown_grace_s + 10)
            except subprocess.TimeoutExpired:
                gateway.kill()
                gateway.wait()
        if valkey is not None:
            valkey.stop()
        with contextlib.suppress(OSError):
            if url and settings.url_file.read_text().strip() == url:
                settings.url_file.unlink()
