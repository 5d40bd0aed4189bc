"""Service images, built with the docker SDK and no registry.

- ``ensure_rootfs``: Debian bookworm by ``debootstrap`` (minbase, Python 3.11), imported as
  ``brass/rootfs:bookworm``: the one thing fetched, from Debian's package mirror;
- ``ensure_base``: ``brass/base:<version>`` from ``docker/base.Dockerfile``, with the project
  and its dependencies installed from wheels built on the host (``pip wheel``);
- ``build_service``: a service folder (its ``Dockerfile``, else ``docker/service.Dockerfile``;
  ``requirements.txt`` wheels fetched on the host), tagged by content as
  ``brass/<ns>-<name>:<12 hex of the image id>``, then run once in describe mode to read the
  spec it holds. The version is given when it is loaded, not here.

Progress goes to ``progress`` (a callable taking one line), build output included.
"""

from __future__ import annotations

import contextvars
import hashlib
import json
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from brass.loading import IMAGE_SERVICE_DIR
from brass.names import check_name

__all__ = [
    "ROOTFS_TAG",
    "BuiltImage",
    "base_tag",
    "build_service",
    "ensure_base",
    "ensure_rootfs",
    "image_tag",
]

#: Bump the suffix when the package set changes (the tag is the cache key).
ROOTFS_TAG = "brass/rootfs:bookworm-2"
#: Debian packages of the root filesystem: Python, and OpenMP (numpy, scipy, Pinocchio).
ROOTFS_PACKAGES = ("python3", "python3-venv", "ca-certificates", "libgomp1")
DEBIAN_MIRROR = "http://deb.debian.org/debian"
_DOCKER_DIR = Path(__file__).resolve().parent / "docker"
Progress = Callable[[str], None]
#: Set by benchmarks that time a build from scratch (Docker's layer cache off).
_NO_CACHE: contextvars.ContextVar[bool] = contextvars.ContextVar("no_cache", default=False)
#: What the image's Python (Debian's 3.11.2) needs beyond what the host's resolved: redis-py
#: wants async-timeout before Python 3.11.3.
_IMAGE_PYTHON_EXTRAS = ["async-timeout>=4.0.3"]


class ImageError(OSError):
    """The engine, debootstrap or a build failed (one line says why)."""


@dataclass(frozen=True)
class BuiltImage:
    tag: str
    image_id: str
    spec: dict[str, Any]
    launch: dict[str, Any]


def _print(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def base_tag() -> str:
    """``brass/base:<version>-<digest of the project's source>``: a change to Brass makes a
    new base, never a stale one."""
    return f"brass/base:{metadata.version('brass')}-{_source_digest()}"


def _source_digest() -> str:
    root = _project_root()
    digest = hashlib.sha256((root / "pyproject.toml").read_bytes())
    for package in ("brass", "brass_server", "brass_worker", "brass_client", "orchestrator"):
        for file in sorted((root / package).rglob("*")):
            if file.is_file() and file.suffix in (".py", ".typed", ".Dockerfile"):
                digest.update(file.relative_to(root).as_posix().encode())
                digest.update(file.read_bytes())
    return digest.hexdigest()[:12]


def image_tag(name: str, image_id: str) -> str:
    """``brass/<ns>-<name>:<short id>``, lowercase (Docker refuses capitals)."""
    check_name(name, "name")
    short = image_id.split(":", 1)[-1][:12]
    return f"brass/{name.replace('/', '-').lower()}:{short}"


def _project_root() -> Path:
    root = Path(__file__).resolve().parent.parent
    if not (root / "pyproject.toml").is_file():
        raise ImageError("building images needs the Brass source tree (pyproject.toml not found)")
    return root


def _has_image(client: Any, tag: str) -> bool:
    import docker.errors

    try:
        client.images.get(tag)
        return True
    except docker.errors.ImageNotFound:
        return False


def _run(args: list[str], progress: Progress, what: str) -> None:
    progress(f"{what}: {' '.join(args[:4])} ...")
    done = subprocess.run(args, capture_output=True, text=True)
    if done.returncode:
        raise ImageError(f"{what} failed: {(done.stderr or done.stdout).strip()[-2000:]}")


def ensure_rootfs(client: Any, cache: Path, progress: Progress = _print) -> str:
    """``brass/rootfs:bookworm``, made by debootstrap unless it exists."""
    if _has_image(client, ROOTFS_TAG):
        return ROOTFS_TAG
    if shutil.which("debootstrap") is None:
        raise ImageError("debootstrap is missing: apt-get install debootstrap (as root)")
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        root = Path(tmp) / "rootfs"
        _run(
            [
                "debootstrap",
                "--variant=minbase",
                "--include=" + ",".join(ROOTFS_PACKAGES),
                "bookworm",
                str(root),
                DEBIAN_MIRROR,
            ],
            progress,
            "debootstrap (about a minute)",
        )
        for junk in ("var/cache/apt/archives", "var/lib/apt/lists"):
            shutil.rmtree(root / junk, ignore_errors=True)
        progress(f"importing the root filesystem as {ROOTFS_TAG}")
        with subprocess.Popen(["tar", "-C", str(root), "-c", "."], stdout=subprocess.PIPE) as tar:
            imported = subprocess.run(
                ["docker", "import", "-", ROOTFS_TAG],
                stdin=tar.stdout,
                capture_output=True,
                text=True,
            )
        if imported.returncode:
            raise ImageError(f"docker import failed: {imported.stderr.strip()}")
    return ROOTFS_TAG


def _wheels(into: Path, args: list[str], progress: Progress) -> None:
    into.mkdir(parents=True, exist_ok=True)
    _run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--wheel-dir", str(into), *args],
        progress,
        "pip wheel",
    )


def _build(
    client: Any,
    context: Path,
    dockerfile: Path,
    tag: str,
    buildargs: dict[str, str],
    progress: Progress,
) -> str:
    """Build ``context`` with ``dockerfile``, streaming its output; returns the image id."""
    target = context / "Dockerfile"
    if dockerfile.resolve() != target.resolve():
        shutil.copyfile(dockerfile, target)
    image_id = ""
    for chunk in client.api.build(
        path=str(context),
        tag=tag,
        buildargs=buildargs,
        rm=True,
        forcerm=True,
        decode=True,
        nocache=_NO_CACHE.get(),
    ):
        if "stream" in chunk and chunk["stream"].strip():
            progress("  " + chunk["stream"].rstrip())
        if "error" in chunk:
            raise ImageError(f"docker build of {tag} failed: {chunk['error'].strip()}")
        if "aux" in chunk and "ID" in chunk["aux"]:
            image_id = chunk["aux"]["ID"]
    return image_id or client.images.get(tag).id


def ensure_base(
    client: Any,
    cache: Path,
    progress: Progress = _print,
    rebuild: bool = False,
    from_image: str | None = None,
) -> str:
    """``brass/base:<version>-<digest>`` (made unless it exists): offline from our rootfs, or
    ``from_image`` (e.g. ``python:3.11-slim`` where a registry is reachable; pip may then
    fetch what the host's wheels lack)."""
    tag = base_tag()
    if rebuild or not _has_image(client, tag):
        _build_base(client, cache, tag, progress, from_image)
    client.images.get(tag).tag("brass/base", "latest")  # what compose.yaml runs
    return tag


def _build_base(
    client: Any, cache: Path, tag: str, progress: Progress, from_image: str | None
) -> None:
    if from_image is None:
        ensure_rootfs(client, cache, progress)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        context = Path(tmp)
        project = f"{_project_root()}[docker]"  # the SDK: an orchestrator can run from the base
        _wheels(context / "wheels", [project, *_IMAGE_PYTHON_EXTRAS], progress)
        progress(f"building {tag}")
        _build(
            client,
            context,
            _DOCKER_DIR / "base.Dockerfile",
            tag,
            {"BASE_IMAGE": from_image or ROOTFS_TAG, "OFFLINE": "" if from_image else "1"},
            progress,
        )


def docker_client() -> Any:
    """The docker SDK's client for the local engine, or a one-line reason why there is none."""
    try:
        import docker
    except ImportError:
        raise ImageError("the docker SDK is missing: pip install 'brass[docker]'") from None
    try:
        client = docker.from_env()
        client.ping()
    except docker.errors.DockerException as exc:
        raise ImageError(f"no Docker engine to talk to: {exc}") from None
    return client


def build_service(
    client: Any,
    name: str,
    folder: Path,
    cache: Path,
    progress: Progress = _print,
    target: str = "service.py",
    dockerfile: Path | None = None,
    build_args: Mapping[str, str] | None = None,
) -> BuiltImage:
    """Build the image of the service in ``folder`` (the build context; its ``Dockerfile``
    unless ``dockerfile`` is given; ``build_args`` as a manifest's), tag it by content, read
    its spec from the image."""
    check_name(name, "name")
    folder = Path(folder)
    if dockerfile is None and not (folder / target.split(":")[0]).is_file():
        raise ImageError(f"{folder} has no {target.split(':')[0]}")
    base = ensure_base(client, cache, progress)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        context = Path(tmp) / "context"
        shutil.copytree(
            folder,
            context,
            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".wheels", "test_*.py"),
        )
        requirements = context / "requirements.txt"
        if requirements.is_file():
            _wheels(context / ".wheels", ["-r", str(requirements)], progress)
        if dockerfile is None:
            dockerfile = folder / "Dockerfile"
            if not dockerfile.is_file():
                dockerfile = _DOCKER_DIR / "service.Dockerfile"
        progress(f"building the image of {name}")
        staging = f"brass/staging:{name.replace('/', '-').lower()}"
        image_id = _build(
            client,
            context,
            dockerfile,
            staging,
            {**(build_args or {}), "BASE_IMAGE": base, "OFFLINE": "1"},
            progress,
        )
    tag = image_tag(name, image_id)
    client.images.get(image_id).tag(*tag.split(":"))
    client.images.remove(staging, noprune=True)
    described = describe_image(client, tag, f"{IMAGE_SERVICE_DIR}/{target}")
    launch = {**described["launch"], "image": image_id, "tag": tag}
    progress(f"built {tag} ({described['spec']['class']})")
    return BuiltImage(tag, image_id, described["spec"], launch)


def describe_image(client: Any, image: str, target: str) -> dict[str, Any]:
    """Run the image once, with no network, to read the spec of the service it holds."""
    import docker.errors

    try:
        out = client.containers.run(
            image,
            ["python", "-m", "brass_worker.describe", target],
            network_mode="none",
            remove=True,
            stdout=True,
            stderr=True,
            read_only=True,
            tmpfs={"/tmp": ""},
        )
    except docker.errors.ContainerError as exc:
        detail = exc.stderr.decode(errors="replace").strip() if exc.stderr else str(exc)
        raise ImageError(f"{image} holds no loadable service: {detail[-1000:]}") from None
    described: dict[str, Any] = json.loads(out.decode().strip().splitlines()[-1])
    return described
