"""A service author's path: ``brass new``, the manifest, ``brass run``, ``brass.testing``, and
``brass load FOLDER`` with the manifest's name and default bindings."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import brass
from brass.manifest import Manifest, ManifestError
from brass.testing import brass_serve  # noqa: F401  (the fixture, as a plugin would give it)
from tests.conftest import ROOT, Cluster

READER = ROOT / "tests" / "services" / "reader" / "service.py"


def _cli(*args: str, cwd: Path | None = None, env: dict[str, str] | None = None):
    return subprocess.run(
        [sys.executable, "-m", "brass_client.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
    )


def _manifest(tmp_path: Path, text: str) -> Manifest:
    (tmp_path / "service.toml").write_text(text)
    return Manifest.read(tmp_path)


@pytest.mark.parametrize(
    ("text", "field", "reason"),
    [
        ("[service]\n", "service.name", "required"),
        ('[service]\nname = "NoNamespace"\n', "service.name", "namespace/name"),
        ('[service]\nname = "a/B"\nclas = "B"\n', "service.clas", "unknown key"),
        ('[servce]\nname = "a/B"\n', "servce", "unknown section"),
        ('[service]\nname = "a/B"\n[bindings]\nrobot = "PR2"\n', "bindings.robot", "not a valid"),
        ('[service]\nname = "a/B"\n[scaling]\nmin = -1\n', "scaling.min", "0 or more"),
        ('[service]\nname = "a/B"\nfile = "../x.py"\n', "service.file", "inside"),
        ("[service\n", "service.toml", "not valid TOML"),
    ],
)
def test_a_bad_manifest_names_its_key(tmp_path, text, field, reason):
    with pytest.raises(ManifestError, match=reason) as info:
        _manifest(tmp_path, text)
    assert field in info.value.field


def test_a_manifest_binding_must_name_a_data_resource(tmp_path):
    manifest = _manifest(tmp_path, '[service]\nname = "a/B"\n[bindings]\nrobt = "robots/PR2"\n')
    spec = {"data_resources": [{"name": "robot", "type": "binary", "mode": "r"}]}
    with pytest.raises(ManifestError, match="no data resource 'robt'"):
        manifest.apply_bindings(spec)
    good = _manifest(tmp_path, '[service]\nname = "a/B"\n[bindings]\nrobot = "robots/PR2"\n')
    assert good.apply_bindings(spec)["data_resources"][0]["default"] == "robots/PR2"


def test_brass_new_makes_a_service_that_passes_its_own_tests(tmp_path):
    made = _cli("new", "lab/Stats", cwd=tmp_path)
    assert made.returncode == 0, made.stderr
    folder = tmp_path / "services" / "stats"
    assert sorted(p.name for p in folder.iterdir()) == [
        "Dockerfile",
        "service.py",
        "service.toml",
        "test_service.py",
    ]
    assert Manifest.read(folder).name == "lab/Stats"
    again = _cli("new", "lab/Stats", cwd=tmp_path)
    assert again.returncode == 1 and "already has" in again.stderr  # never overwrites
    # Its tests: one in process, one through a real local Brass (Valkey, gateway, worker).
    env = {k: v for k, v in os.environ.items() if not k.startswith("BRASS_")}
    tested = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(folder)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={**env, "PYTHONPATH": str(ROOT)},
        timeout=300,
    )
    assert tested.returncode == 0, tested.stdout + tested.stderr
    assert "2 passed" in tested.stdout


def test_brass_run_calls_a_method_in_process(tmp_path):
    assert _cli("new", "lab/Stats", "--dir", str(tmp_path / "stats")).returncode == 0
    ran = _cli("run", str(tmp_path / "stats"), "mean", "values=[1, 2, 6]")
    assert ran.returncode == 0, ran.stderr
    assert ran.stdout.strip() == '{"mean":3.0,"count":3}'
    bad = _cli("run", str(tmp_path / "stats"), "mean", "values=[]")
    assert bad.returncode == 1 and bad.stderr.strip() == (
        "error: InputError: values: give at least one number"
    )
    # A data resource bound to a local folder, through the same validation as a worker.
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "greeting").write_text("hello")
    read = _cli("run", str(READER), "read", "path=/greeting", "--bind", f"data={tmp_path / 'data'}")
    assert read.returncode == 0 and read.stdout.strip() == '{"text":"hello"}', read.stderr
    wrong = _cli("run", str(READER), "read", "path=/x", "--bind", f"dta={tmp_path}")
    assert wrong.returncode == 1 and "dta: not a data resource" in wrong.stderr


def test_loading_a_folder_uses_its_manifest(cluster: Cluster, tmp_path):
    dataset = brass.connect_to_dataset("tests/greetings", url=cluster.url, create=True)
    dataset.put("/greeting", b"hello")
    dataset.create_version()
    folder = tmp_path / "reader"
    folder.mkdir()
    shutil.copy(READER, folder / "service.py")
    (folder / "service.toml").write_text(
        '[service]\nname = "authors/Reader"\n[bindings]\ndata = "tests/greetings"\n'
        "[scaling]\nmax = 2\n"
    )
    loaded = _cli("load", "--url", cluster.url, str(folder), env=cluster.client_env)
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.startswith("loaded authors/Reader version 1")
    limits = cluster.http.get(
        "/services/authors/Reader/_scaling",
        headers={"Authorization": f"Bearer {cluster.admin_key}"},
    ).json()
    assert limits["max"] == 2
    cluster.worker("authors/Reader@1", "data=tests/greetings@1")
    # No binding given: the manifest's default, for HTTP clients and the proxy alike.
    answer = cluster.post("authors/Reader", "read", {"path": "/greeting"})
    assert answer.status_code == 200 and answer.json() == {"text": "hello"}, answer.text
    assert brass.connect(f"{cluster.url}/services/authors/Reader").read("/greeting") == "hello"
    described = cluster.http.get("/services/authors/Reader").json()
    assert described["data_resources"][0]["default"] == "tests/greetings"


def test_the_brass_serve_fixture_serves_a_folder(brass_serve, tmp_path):  # noqa: F811
    assert _cli("new", "lab/Stats", "--dir", str(tmp_path / "stats")).returncode == 0
    stats = brass_serve(tmp_path / "stats")
    assert stats.name == "lab/Stats" and stats.mean([2.0, 4.0]).mean == 3.0
