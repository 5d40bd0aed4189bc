"""Running and testing a service without a deployment.

``run_local`` calls one method in this process, with the validation and codecs a worker
uses (inputs checked against the spec, sent and returned through msgpack), and no cluster:
what ``brass run`` does. ``serve`` starts a real local Brass (Valkey, gateway, orchestrator)
serving one service and gives a proxy to it, so a test goes through the path users take::

    from brass.testing import serve

    def test_mean():
        with serve("service.py") as stats:
            assert stats.mean([1, 2, 3]) == 2

or, with pytest, ``pytest_plugins = ["brass.testing"]`` and the ``brass_serve`` fixture
(``stats = brass_serve("service.py")``; everything stops after the test).
"""

from __future__ import annotations

import contextlib
import tempfile
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from brass import codecs
from brass.errors import InputError, error_from_dict

if TYPE_CHECKING:
    from brass_client.proxy import ServiceProxy

__all__ = ["brass_serve", "run_local", "serve"]


def run_local(
    target: str, method: str, inputs: Mapping[str, Any], datasets: Mapping[str, Path] | None = None
) -> dict[str, Any]:
    """Call ``method`` of the service ``target`` (``FILE.py[:Class]``, a module, or a folder
    with a ``service.toml``) in this process: its ``@startup`` hooks run first and its
    ``@shutdown`` hooks after. ``datasets`` binds data resources to local folders (a
    writable one is written in place: no versions, no commit). Returns
    the outputs by name; a failure raises the error a caller would get."""
    from brass.loading import resolve_target
    from brass.manifest import Manifest
    from brass.service import shutdown_hooks, startup_hooks
    from brass_worker.service_process import ServiceHost

    if Path(target).is_dir():
        target = Manifest.read(Path(target)).target
    launch = resolve_target(target)
    mounts = {}
    for resource, folder in (datasets or {}).items():
        if not Path(folder).is_dir():
            raise InputError(resource, f"bind a data resource to a local folder: {folder} is none")
        # Used in place: a writable resource writes straight into the folder.
        mounts[resource] = {
            "path": str(Path(folder).resolve()),
            "dataset": str(folder),
            "local": True,
        }
    host = ServiceHost(launch, mounts, debug=True)
    declared = host.spec.resource_names
    for resource in mounts:
        if resource not in declared:
            has = ", ".join(declared) or "none"
            raise InputError(resource, f"not a data resource of the service (it has {has})")
    host.spec.method(method)  # the error naming the methods there are, before any hook runs
    host.run_hooks(startup_hooks(host.cls))
    try:
        outcome = host.call(method, codecs.encode(dict(inputs), codecs.MSGPACK))
    finally:
        host.run_hooks(shutdown_hooks(host.cls))
    if not outcome.ok:
        raise error_from_dict(outcome.error or {}, outcome.status)
    decoded = codecs.decode(outcome.outputs, codecs.MSGPACK) if outcome.outputs else {}
    return dict(decoded)


@contextlib.contextmanager
def serve(
    target: str | Path,
    *,
    name: str | None = None,
    datasets: Mapping[str, Path] | None = None,
    **connect_options: Any,
) -> Iterator[ServiceProxy]:
    """A proxy to the service ``target`` (a ``service.py``, or a folder with a manifest)
    served by a real local Brass that starts here and stops when the block ends: Valkey, a
    gateway, and the orchestrator starting workers as calls come. ``datasets`` uploads local
    folders as datasets bound to those data resources; ``connect_options`` go to
    ``brass.connect`` (``format``, ``timeout_s``, other bindings)."""
    import brass
    from brass.manifest import Manifest
    from orchestrator.system import LocalSystem

    path = Path(target)
    manifest = Manifest.read(path) if path.is_dir() else None
    service_name = name or (manifest.name if manifest else f"testing/S{uuid.uuid4().hex[:8]}")
    with tempfile.TemporaryDirectory(prefix="brass-testing-") as tmp:
        system = LocalSystem(Path(tmp))
        try:
            loaded = system.cluster.load(path, service_name)
            url = system.cluster.url
            key = system.cluster.admin_key
            bindings = {}
            for resource, folder in (datasets or {}).items():
                dataset = brass.connect_to_dataset(
                    f"testing/{resource}", url=url, create=True, api_key=key
                )
                files = {
                    "/" + f.relative_to(folder).as_posix(): f
                    for f in sorted(Path(folder).rglob("*"))
                    if f.is_file()
                }
                dataset.publish(files)
                bindings[resource] = f"testing/{resource}"
            yield brass.connect(
                f"{url}/services/{loaded}", api_key=key, **{**bindings, **connect_options}
            )
        finally:
            system.close()


def brass_serve_factory() -> Iterator[Any]:
    stack = contextlib.ExitStack()

    def start(target: str | Path, **options: Any) -> ServiceProxy:
        return stack.enter_context(serve(target, **options))

    with stack:
        yield start


try:  # the fixture, for `pytest_plugins = ["brass.testing"]`; pytest is optional
    import pytest

    brass_serve = pytest.fixture(brass_serve_factory, name="brass_serve")
except ImportError:  # pragma: no cover
    brass_serve = None  # type: ignore[assignment]
