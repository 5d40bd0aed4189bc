"""Command-line tools: ``brass`` (up, call, services, datasets, load, images, keys, and the
operators' scale, status and logs of ``ops_cli``), and the classic
``brass_load_service`` and ``brass_create_dataset``. Errors print one line, never a traceback."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from brass import codecs
from brass.errors import BrassError
from brass.keys import SCOPES
from brass.loading import IMAGE_SERVICE_DIR, load_class, resolve_target
from brass.manifest import MANIFEST, Manifest
from brass.names import check_name
from brass.service import spec_of
from brass.settings import DEFAULT_URL, Settings
from brass_client import DatasetClient, connect, connect_to_dataset
from brass_client.ops_cli import add_commands
from brass_client.transport import HTTPTransport

__all__ = ["build_docker_main", "create_dataset_main", "load_service_main", "main"]


def _url(args: argparse.Namespace) -> str:
    """``--url``, else ``BRASS_URL``, else the URL a local ``brass up`` recorded, else the
    local default."""
    return str(args.url or Settings.from_env().client_url())


def _key(args: argparse.Namespace) -> str | None:
    """``--api-key``, else ``Settings.client_key``: ``BRASS_API_KEY``, or the local admin key
    of a ``brass up`` on this machine."""
    return getattr(args, "api_key", None) or Settings.from_env().client_key(_url(args))


def _http(args: argparse.Namespace) -> HTTPTransport:
    return HTTPTransport(_url(args), "json", api_key=_key(args))


def _dataset(args: argparse.Namespace, name: str | None = None) -> DatasetClient:
    return connect_to_dataset(name or args.name, url=_url(args), api_key=_key(args))


def _print(obj: Any) -> None:
    print(json.dumps(codecs.decode(codecs.encode(obj, codecs.JSON), codecs.JSON), indent=2))


def _guarded(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except BrassError as exc:
            print(f"error: {type(exc).__name__}: {exc.message}", file=sys.stderr)
            return 1
        except (OSError, ValueError, ImportError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1

    return run


# --- load ---------------------------------------------------------------------------------


def _default_target(name: str) -> str:
    """Where ``brass_load_service ns/Name`` finds the service: ``services/<name>/`` (its
    manifest, else its ``service.py``), relative to the working directory."""
    folder = Path("services") / name.split("/", 1)[1].lower()
    if (folder / MANIFEST).is_file():
        return str(folder)
    if (folder / "service.py").exists():
        return f"{folder / 'service.py'}:{name.split('/', 1)[1]}"
    raise ValueError(
        f"no target given, and neither {folder / MANIFEST} nor {folder / 'service.py'} exists"
    )


def cmd_load(args: argparse.Namespace) -> int:
    if getattr(args, "image", None):
        return _load_image(args, args.name, args.image)
    target = args.target or _default_target(args.name)
    manifest = Manifest.read(Path(target)) if Path(target).is_dir() else None
    launch = resolve_target(manifest.target if manifest else target)
    cls = load_class(launch)
    name = args.name or (manifest.name if manifest else f"{args.namespace}/{cls.__name__}")
    check_name(name, "name")
    spec = manifest.apply_bindings(spec_of(cls)) if manifest else spec_of(cls)
    body = {"spec": spec, "launch": launch, "if_changed": args.if_changed}
    answer = _http(args).request(
        "POST", f"/services/{name}", json=_with_scaling(args, body, manifest)
    )
    word = "loaded" if answer["created"] else "unchanged:"
    print(f"{word} {answer['name']} version {answer['version']}")
    return 0


def _with_scaling(
    args: argparse.Namespace, body: dict[str, Any], manifest: Manifest | None = None
) -> dict[str, Any]:
    """``body`` with the worker limits ``--min``/``--max`` asked for, else the manifest's;
    ``--keep-limits``: only where the service has none yet."""
    given = {k: getattr(args, k, None) for k in ("min", "max")}
    scaling = {k: v for k, v in given.items() if v is not None}
    if not scaling and manifest is not None:
        scaling = dict(manifest.scaling)
    if not scaling:
        return body
    return {**body, "scaling": scaling, "keep_limits": bool(getattr(args, "keep_limits", False))}


def _load_image(args: argparse.Namespace, name: str | None, ref: str) -> int:
    """Register the service an image holds (its spec read from the image itself)."""
    from brass_client.images import describe_image, docker_client

    if not name:
        raise ValueError("name the service to load the image as, as example/Kinematics")
    check_name(name, "name")
    client = docker_client()
    image = client.images.get(ref)
    described = describe_image(client, image.id, f"{IMAGE_SERVICE_DIR}/service.py")
    launch = {**described["launch"], "image": image.id, "tag": ref}
    if getattr(args, "network", None):
        launch["network"] = args.network  # joined only where the operator allows it
    body = {"spec": described["spec"], "launch": launch, "if_changed": args.if_changed}
    answer = _http(args).request("POST", f"/services/{name}", json=_with_scaling(args, body))
    word = "loaded" if answer["created"] else "unchanged:"
    print(f"{word} {answer['name']} version {answer['version']} ({ref})")
    return 0


def cmd_images(args: argparse.Namespace) -> int:
    """``brass images base | build NAME [DIR] [--load] | load NAME REF``."""
    from brass_client import images

    client = images.docker_client()
    cache = Settings.from_env().data_dir / "image-cache"
    cache.mkdir(parents=True, exist_ok=True)
    if args.action == "base":
        print(images.ensure_base(client, cache, rebuild=args.rebuild, from_image=args.from_image))
        return 0
    if not args.name:
        raise ValueError(f"images {args.action} needs a service name, as example/Kinematics")
    if args.action == "load":
        if not args.folder:
            raise ValueError("images load NAME REF: give the image to load")
        return _load_image(args, args.name, args.folder)
    folder = Path(args.folder or Path("services") / args.name.split("/", 1)[1].lower())
    built = images.build_service(client, args.name, folder, cache, dockerfile=args.dockerfile)
    print(built.tag)
    if args.load:
        return _load_image(args, args.name, built.tag)
    return 0


def build_docker_main(argv: list[str] | None = None) -> int:
    """The classic ``brass_build_docker NAME DOCKERFILE [--context DIR]``."""
    parser = argparse.ArgumentParser(
        prog="brass_build_docker", description="Build a service image (offline, on our base)."
    )
    parser.add_argument("name", help="service name, as example/Kinematics")
    parser.add_argument("dockerfile", type=Path)
    parser.add_argument("--context", type=Path, help="build context (default: its folder)")
    parser.add_argument("--load", action="store_true", help="load it into Brass too")
    parser.add_argument("--if-changed", action="store_true")
    _client_flags(parser)
    args = parser.parse_args(argv)
    args.action, args.folder = "build", str(args.context or args.dockerfile.parent)
    args.rebuild, args.from_image = False, None
    return _guarded(cmd_images)(args)


def _load_parser(parser: argparse.ArgumentParser, name_optional: bool) -> None:
    if name_optional:
        parser.add_argument(
            "target",
            help="a service folder (with service.toml), FILE.py[:Class] or package.module[:Class]",
        )
        parser.add_argument("--name", help="service name (default NAMESPACE/<Class>)")
        parser.add_argument("--namespace", default="example")
    else:
        parser.add_argument("name", help="service name, as example/Kinematics")
        parser.add_argument(
            "target",
            nargs="?",
            help="a service folder, FILE.py[:Class] or module:Class (default services/<name>/: "
            "its service.toml, else its service.py)",
        )
    parser.add_argument(
        "--if-changed",
        action="store_true",
        help="make a new version only if the spec or code changed",
    )
    parser.add_argument("--image", help="load the service this image holds (built by brass images)")
    parser.add_argument(
        "--network",
        help="with --image: a Docker network its workers join (if BRASS_WORKER_NETWORKS allows)",
    )
    parser.add_argument(
        "--keep-limits",
        action="store_true",
        help="set the manifest's worker limits only if the service has none yet",
    )
    parser.add_argument("--min", type=int, help="workers kept without calls (brass scale)")
    parser.add_argument("--max", type=int, help="most workers at once (brass scale)")
    _client_flags(parser)


def _client_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--url",
        help=f"gateway URL (default $BRASS_URL, else the local brass up's, else {DEFAULT_URL})",
    )
    parser.add_argument(
        "--api-key",
        help="API key (default $BRASS_API_KEY, or the local admin key of `brass up`)",
    )


def load_service_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="brass_load_service", description="Load a service into Brass (a new version)."
    )
    _load_parser(parser, name_optional=False)
    args = parser.parse_args(argv)
    args.namespace = "example"
    return _guarded(cmd_load)(args)


# --- datasets -----------------------------------------------------------------------------


def cmd_create_dataset(args: argparse.Namespace) -> int:
    answer = _dataset(args).create(args.kind)
    print(("created" if answer["created"] else "exists:") + f" dataset {args.name}")
    return 0


def create_dataset_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="brass_create_dataset", description="Create a dataset.")
    parser.add_argument(
        "--binary",
        dest="kind",
        action="store_const",
        const="binary",
        default="binary",
        help="a dataset of files (the default)",
    )
    parser.add_argument("name", help="dataset name, as robots/PR2")
    _client_flags(parser)
    return _guarded(cmd_create_dataset)(parser.parse_args(argv))


def cmd_datasets(args: argparse.Namespace) -> int:
    http = _http(args)
    if args.action == "list":
        for info in http.get("/datasets")["datasets"]:
            latest = info["latest"] or "-"
            print(f"{info['name']:32} latest {latest:>4}  {len(info['versions'])} versions")
    elif args.action == "show":
        _print(http.get(f"/datasets/{args.name}"))
        _print(_dataset(args).list(args.version))
    elif args.action == "create":
        return cmd_create_dataset(args)
    elif args.action == "put":
        client = _dataset(args)
        for file in args.files:
            local = Path(file)
            if local.is_dir():
                for item in sorted(p for p in local.rglob("*") if p.is_file()):
                    client.put(f"{args.prefix}/{item.relative_to(local).as_posix()}", item)
            else:
                client.put(f"{args.prefix}/{local.name}" if args.prefix else local.name, local)
        print(f"uploaded to the draft of {args.name}")
    elif args.action == "version":
        _print(_dataset(args).create_version())
    elif args.action == "fork":
        if len(args.files) != 1:
            raise SystemExit("brass datasets fork SOURCE[@V] NEW: name the new dataset")
        source, _, version = args.name.partition("@")
        _dataset(args, source).fork(args.files[0], int(version) if version else args.version)
        print(f"forked {args.name} into {args.files[0]}")
    elif args.action == "diff":
        if not 1 <= len(args.files) <= 2:
            raise SystemExit("brass datasets diff NAME FROM [TO]: versions, or ns/name@v")
        _print(_dataset(args).diff(*args.files))
    return 0


# --- calls and services -------------------------------------------------------------------


def _parse_inputs(items: list[str]) -> dict[str, Any]:
    """``name=value`` pairs (values parsed as JSON when they can be), or one JSON object."""
    if len(items) == 1 and items[0].lstrip().startswith("{"):
        parsed = json.loads(items[0])
        if not isinstance(parsed, dict):
            raise ValueError("the inputs must be a JSON object")
        return parsed
    inputs: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"{item!r}: give inputs as name=value or one JSON object")
        try:
            inputs[key] = json.loads(value)
        except json.JSONDecodeError:
            inputs[key] = value
    return inputs


def cmd_call(args: argparse.Namespace) -> int:
    bindings = dict(b.split("=", 1) for b in args.bind)
    service = connect(
        f"{_url(args)}/services/{args.service}",
        format="json",
        timeout_s=args.timeout_s,
        api_key=_key(args),
        **bindings,
    )
    method = getattr(service, args.method, None)
    if method is None:
        service.spec.method(args.method)  # raises MethodNotFound naming the methods
    result = method(**_parse_inputs(args.inputs))  # type: ignore[misc]
    if hasattr(result, "_asdict"):
        result = result._asdict()
    _print(result)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from brass_client import bench

    bindings = dict(b.split("=", 1) for b in args.bind)
    base = args.service.partition("@")[0]
    targets = (
        [f"{base}@{v.strip()}" for v in args.versions.split(",")]
        if args.versions
        else [args.service]
    )
    targets += args.compare
    inputs = bench.load_inputs(args.inputs, lambda name: _dataset(args, name))
    proxies = {
        t: connect(f"{_url(args)}/services/{t}", api_key=_key(args), **bindings) for t in targets
    }
    first = proxies[targets[0]].spec.method(args.method)  # MethodNotFound names the methods
    quality = bench.quality_path(first, args.quality)
    runs = []
    with Progress(transient=True, disable=args.json) as progress:
        for target, proxy in proxies.items():
            spec = proxy.spec.method(args.method)
            fn = getattr(proxy, args.method)
            names = [o.name for o in spec.outputs]

            def call(item: dict[str, Any], fn: Any = fn, names: list[str] = names) -> Any:
                result = fn(**item)
                if len(names) == 1:
                    return {names[0]: result}
                return result._asdict() if hasattr(result, "_asdict") else {}

            task = progress.add_task(target, total=len(inputs) * args.repeat)

            def advance(n: int, task: Any = task) -> None:
                progress.advance(task, n)

            runs.append(
                bench.bench(call, target, inputs, args.repeat, args.concurrency, quality, advance)
            )
    if args.json:
        print(json.dumps([r.summary() for r in runs], indent=2))
    else:
        header, *rows = bench.table(runs)
        shown = Table(title=f"{args.method}: {len(inputs)} inputs, {args.repeat} times each")
        for name in header:
            shown.add_column(name, no_wrap=name in ("target", "errors"))
        for row in rows:
            shown.add_row(*row)
        Console().print(shown)
        if quality is not None:
            print(f"quality: output {'.'.join(quality)}")
    if args.plot is not None:
        bench.plot(runs, args.plot)
        if not args.json:
            print(f"plot: {args.plot}")
    return 0


def cmd_new(args: argparse.Namespace) -> int:
    from brass_client.scaffold import scaffold

    folder = scaffold(args.name, args.dir, force=args.force)
    print(f"made {folder}/: service.py, {MANIFEST}, test_service.py, Dockerfile")
    print(f"  brass run {folder} mean values='[1, 2, 3]'   # one call, in this process")
    print(f"  python -m pytest {folder}                   # its tests")
    print(f"  brass load {folder}                         # into a running brass up")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from brass.testing import run_local

    datasets = {}
    for item in args.bind:
        resource, sep, folder = item.partition("=")
        if not sep:
            raise ValueError(f"--bind {item!r}: give RESOURCE=FOLDER")
        datasets[resource] = Path(folder)
    outputs = run_local(args.target, args.method, _parse_inputs(args.inputs), datasets)
    sys.stdout.write(codecs.encode(outputs, codecs.JSON).decode() + "\n")
    return 0


def cmd_services(args: argparse.Namespace) -> int:
    http = _http(args)
    if args.remove:
        if not args.name:
            raise ValueError("name the service (or service@version) to remove")
        answer = http.request("DELETE", f"/services/{args.name}")
        versions = ", ".join(str(v) for v in answer["removed_versions"])
        print(f"removed {answer['name']} version{'s' if ',' in versions else ''} {versions}")
        return 0
    if args.name:
        _print(http.get(f"/services/{args.name}"))
        return 0
    for info in http.get("/services")["services"]:
        print(f"{info['name']:32} v{info['latest']:<4} {', '.join(info['methods'])}")
    return 0


def cmd_keys(args: argparse.Namespace) -> int:
    """``brass keys create|list|revoke`` (an admin key is needed)."""
    http = _http(args)
    if args.action == "list":
        for key in http.get("/keys")["keys"]:
            spaces = ",".join(key["namespaces"]) or "-"
            print(f"{key['id']}  {key['name']:20} {','.join(key['scopes']):32} {spaces}")
    elif args.action == "create":
        if not args.name:
            raise ValueError("name the key: brass keys create NAME --scope ... --namespace ...")
        body = {
            "name": args.name,
            "scopes": args.scope or ["call"],
            "namespaces": args.namespace,
            "rate_per_s": args.rate_per_s,
        }
        answer = http.request("POST", "/keys", json=body)
        print(answer["key"])
        print(
            f"(key {answer['id']} '{answer['name']}': {', '.join(answer['scopes'])}; "
            "shown this once: keep it)",
            file=sys.stderr,
        )
    elif args.action == "revoke":
        if not args.name:
            raise ValueError("give the id of the key to revoke (brass keys list)")
        http.request("DELETE", f"/keys/{args.name}")
        print(f"revoked {args.name}")
    return 0


def cmd_up(argv: list[str]) -> int:
    """Hand ``brass up ARGS`` to the orchestrator, which alone parses them, in this same
    process (so signals reach it)."""
    command = [sys.executable, "-m", "orchestrator", "up", *argv]
    sys.stdout.flush()
    if os.name == "posix":
        os.execv(sys.executable, command)
    return subprocess.call(command)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["up"]:
        return cmd_up(argv[1:])
    parser = argparse.ArgumentParser(prog="brass", description="Brass command-line tool")
    sub = parser.add_subparsers(dest="command", required=True)

    sub.add_parser("up", help="start everything on this machine (brass up --help)")

    call = sub.add_parser("call", help="call a method: brass call example/Echo echo value=3")
    call.add_argument("service")
    call.add_argument("method")
    call.add_argument("inputs", nargs="*", help="name=value pairs, or one JSON object")
    call.add_argument("--bind", action="append", default=[], metavar="RESOURCE=DATASET")
    call.add_argument("--timeout-s", type=float)
    _client_flags(call)
    call.set_defaults(run=_guarded(cmd_call))

    bn = sub.add_parser(
        "bench",
        help="a method over many inputs, on versions or services side by side: "
        "brass bench NAME METHOD --inputs FILE|DIR|DATASET [--versions 1,2]",
    )
    bn.add_argument("service", help="the service, as example/Grasping (or NAME@VERSION)")
    bn.add_argument("method")
    bn.add_argument(
        "--inputs", required=True, help=".jsonl/.json file, folder of .json, or dataset"
    )
    bn.add_argument("--versions", help="versions to compare, as 1,2")
    bn.add_argument(
        "--compare", action="append", default=[], metavar="SERVICE", help="another service"
    )
    bn.add_argument("--bind", action="append", default=[], metavar="RESOURCE=DATASET")
    bn.add_argument("--repeat", type=int, default=1, help="calls per input and target")
    bn.add_argument("--concurrency", type=int, default=1, help="calls in flight at once")
    bn.add_argument("--quality", help="output (or output.key) holding a quality figure")
    bn.add_argument("--plot", type=Path, help="box plots to FILE.svg or FILE.png")
    bn.add_argument("--json", action="store_true", help="the summaries as JSON")
    _client_flags(bn)
    bn.set_defaults(run=_guarded(cmd_bench))

    new = sub.add_parser("new", help="make a service folder: brass new ns/Name [--dir DIR]")
    new.add_argument("name", help="the service's name, as lab/Stats")
    new.add_argument("--dir", type=Path, help="where (default services/<name>)")
    new.add_argument("--force", action="store_true", help="overwrite the files it makes")
    new.set_defaults(run=_guarded(cmd_new))

    run = sub.add_parser(
        "run", help="call a method in this process: brass run FILE.py|DIR method name=value"
    )
    run.add_argument("target", help="a service folder (service.toml), or FILE.py[:Class]")
    run.add_argument("method")
    run.add_argument("inputs", nargs="*", help="name=value pairs, or one JSON object")
    run.add_argument("--bind", action="append", default=[], metavar="RESOURCE=FOLDER")
    run.set_defaults(run=_guarded(cmd_run))

    services = sub.add_parser("services", help="list services, describe or remove one")
    services.add_argument("name", nargs="?")
    services.add_argument(
        "--remove", action="store_true", help="remove the service (or NAME@VERSION only)"
    )
    _client_flags(services)
    services.set_defaults(run=_guarded(cmd_services))

    load = sub.add_parser("load", help="load a service from FILE.py[:Class]")
    _load_parser(load, name_optional=True)
    load.set_defaults(run=_guarded(cmd_load))

    datasets = sub.add_parser("datasets", help="list, show, create, put, version, fork, diff")
    datasets.add_argument(
        "action",
        nargs="?",
        default="list",
        choices=["list", "show", "create", "put", "version", "fork", "diff"],
    )
    datasets.add_argument("name", nargs="?")
    datasets.add_argument(
        "files",
        nargs="*",
        help="put: files or folders to upload; fork: the new dataset; diff: FROM [TO]",
    )
    datasets.add_argument("--prefix", default="", help="for put: folder inside the dataset")
    datasets.add_argument("--version", type=int)
    datasets.add_argument("--kind", default="binary", help=argparse.SUPPRESS)
    _client_flags(datasets)
    datasets.set_defaults(run=_guarded(cmd_datasets))

    imgs = sub.add_parser("images", help="service images: base, build NAME [DIR], load NAME REF")
    imgs.add_argument("action", choices=["base", "build", "load"])
    imgs.add_argument("name", nargs="?", help="the service, as example/Kinematics")
    imgs.add_argument("folder", nargs="?", help="build: its folder; load: the image")
    imgs.add_argument("--load", action="store_true", help="build: load it into Brass too")
    imgs.add_argument("--rebuild", action="store_true", help="base: build it again")
    imgs.add_argument(
        "--from",
        dest="from_image",
        help="base: build FROM this image (python:3.11-slim, where a registry is reachable) "
        "instead of a debootstrapped Debian",
    )
    imgs.add_argument("--dockerfile", type=Path, help="build: a Dockerfile (default DIR's)")
    imgs.add_argument("--if-changed", action="store_true")
    imgs.add_argument("--network", help="load: a Docker network its workers may join")
    _client_flags(imgs)
    imgs.set_defaults(run=_guarded(cmd_images))

    keys = sub.add_parser("keys", help="API keys (admin): list, create NAME, revoke ID")
    keys.add_argument("action", choices=["list", "create", "revoke"])
    keys.add_argument("name", nargs="?", help="create: the key's name; revoke: its id")
    keys.add_argument(
        "--scope", action="append", choices=list(SCOPES), help="repeat for several (default call)"
    )
    keys.add_argument(
        "--namespace", action="append", default=[], help="a namespace the key owns (repeatable)"
    )
    keys.add_argument("--rate-per-s", type=float, default=0.0, help="calls per second (0: default)")
    _client_flags(keys)
    keys.set_defaults(run=_guarded(cmd_keys))

    add_commands(sub, _client_flags, _guarded, _http)

    args = parser.parse_args(argv)
    if args.command == "datasets" and args.action != "list" and not args.name:
        parser.error(f"datasets {args.action} needs a dataset name")
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
