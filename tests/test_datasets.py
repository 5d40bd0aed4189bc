"""The dataset store over HTTP, versions, and binding datasets to calls."""

from __future__ import annotations

import os
import uuid

import pytest

import brass
from brass.errors import DatasetNotFound, FileNotFound, InputError
from tests.conftest import ROOT, Cluster, wait_for

READER = ROOT / "tests" / "services" / "reader" / "service.py"


def _name() -> str:
    return f"tests/ds_{uuid.uuid4().hex[:8]}"


def test_upload_version_download(cluster: Cluster, tmp_path):
    dataset = brass.connect_to_dataset(_name(), url=cluster.url, create=True)
    local = tmp_path / "model.urdf"
    local.write_bytes(b"<robot/>")
    dataset.put("/model", local)
    dataset.put("/meshes/a.stl", b"solid a")
    assert [f["path"] for f in dataset.list("draft")] == ["/meshes/a.stl", "/model"]
    with pytest.raises(DatasetNotFound, match="no version yet"):
        dataset.get("/model")  # the newest version, and there is none
    first = dataset.create_version()
    assert first["version"] == 1 and first["created"] and first["files"] == 2
    again = dataset.create_version()  # nothing changed: the same version
    assert again["version"] == 1 and not again["created"]
    dataset.put("/model", b"<robot name='v2'/>")
    second = dataset.create_version()
    assert second["version"] == 2
    assert dataset.get("/model", version=1) == b"<robot/>"  # versions never change
    assert dataset.get("/model", version=2) == b"<robot name='v2'/>"
    assert dataset.info()["latest"] == 2
    dataset.put("/model", b"<robot name='draft'/>")
    assert dataset.get("/model") == b"<robot name='v2'/>"  # the newest version by default
    assert dataset.get("/model", version="draft") == b"<robot name='draft'/>"
    listed = dataset.list(version=1)
    assert {f["path"] for f in listed} == {"/model", "/meshes/a.stl"}
    assert all(len(f["sha256"]) == 64 for f in listed)


def test_versions_are_read_only_on_disk(cluster: Cluster):
    name = _name()
    dataset = brass.connect_to_dataset(name, url=cluster.url, create=True)
    dataset.put("/model", b"x")
    dataset.create_version()
    folder = cluster.data_dir / "datasets" / name / "versions" / "1"
    assert not os.stat(folder / "model").st_mode & 0o222
    assert not os.stat(folder).st_mode & 0o222


def test_dataset_errors(cluster: Cluster):
    missing = brass.connect_to_dataset(_name(), url=cluster.url)
    with pytest.raises(DatasetNotFound):
        missing.put("/model", b"x")
    dataset = brass.connect_to_dataset(_name(), url=cluster.url, create=True)
    with pytest.raises(FileNotFound):
        dataset.get("/nothing", version="draft")
    with pytest.raises(InputError, match="path"):
        dataset.put("/../escape", b"x")
    with pytest.raises(DatasetNotFound):
        dataset.get("/model", version=7)
    with pytest.raises(InputError, match="not a valid name"):
        brass.connect_to_dataset("no-namespace", url=cluster.url)


def test_calls_bind_the_latest_version_unless_one_is_named(cluster: Cluster):
    name = _name()
    dataset = brass.connect_to_dataset(name, url=cluster.url, create=True)
    dataset.put("/greeting", b"hello")
    dataset.create_version()
    dataset.put("/greeting", b"bonjour")
    dataset.create_version()
    service = cluster.load(READER)
    cluster.worker(service, f"data={name}@1")
    cluster.worker(service, f"data={name}@2")
    read = brass.connect(f"{cluster.url}/services/{service}", data=name)
    assert read.read("/greeting") == "bonjour"
    pinned = brass.connect(f"{cluster.url}/services/{service}", data=f"{name}@1")
    assert pinned.read("/greeting") == "hello"
    body = cluster.post(service, "read", {"path": "/greeting", "_datasets": {"data": f"{name}@1"}})
    assert body.json() == {"text": "hello"}
    unbound = cluster.post(service, "read", {"path": "/greeting"})
    assert unbound.status_code == 400 and unbound.json()["error"]["field"] == "data"
    unknown = cluster.post(service, "read", {"path": "/x"}, params={"data": "tests/none"})
    assert unknown.status_code == 404 and unknown.json()["error"]["type"] == "DatasetNotFound"
    nover = cluster.post(service, "read", {"path": "/x"}, params={"data": f"{name}@9"})
    assert nover.status_code == 404


def test_a_worker_sees_its_dataset_read_only(cluster: Cluster):
    name = _name()
    dataset = brass.connect_to_dataset(name, url=cluster.url, create=True)
    dataset.put("/greeting", b"hi")
    dataset.create_version()
    service = cluster.load(READER)
    cluster.worker(service, f"data={name}@1")
    read = brass.connect(f"{cluster.url}/services/{service}", data=name)
    info = read.where("/greeting")
    assert info.exists and not info.writable_bits


def test_a_version_made_through_another_gateway_is_bound_at_once(
    cluster: Cluster, valkey, tmp_path
):
    other = Cluster(valkey, cluster.data_dir)  # a second gateway on the same Redis and store
    try:
        name = _name()
        dataset = brass.connect_to_dataset(name, url=cluster.url, create=True)
        dataset.put("/greeting", b"one")
        dataset.create_version()
        service = cluster.load(READER)
        cluster.worker(service, f"data={name}@1")
        read = brass.connect(f"{cluster.url}/services/{service}", data=name)
        assert read.read("/greeting") == "one"  # this gateway now caches version 1 as latest
        via_other = brass.connect_to_dataset(name, url=other.url)
        via_other.put("/greeting", b"two")
        assert via_other.create_version()["version"] == 2
        cluster.worker(service, f"data={name}@2")
        # The announcement reaches the first gateway's cache within moments.
        assert wait_for(lambda: read.read("/greeting") == "two", timeout_s=5, what="version 2")
    finally:
        other.close()


def test_fork_shares_files_records_its_origin_and_diffs(cluster: Cluster):
    origin = brass.connect_to_dataset(_name(), url=cluster.url, create=True)
    origin.put("/model", b"<robot/>")
    origin.put("/meshes/a.stl", b"solid a")
    origin.put("/meshes/b.stl", b"solid b")
    origin.create_version()
    origin.put("/model", b"<robot name='v2'/>")
    origin.delete("/meshes/b.stl")
    origin.put("/meshes/c.stl", b"solid c")
    origin.create_version()

    diff = origin.diff(1, 2)
    assert diff["from"] == f"{origin.name}@1" and diff["to"] == f"{origin.name}@2"
    assert [f["path"] for f in diff["added"]] == ["/meshes/c.stl"]
    assert [f["path"] for f in diff["removed"]] == ["/meshes/b.stl"]
    assert diff["changed"] == [{"path": "/model", "bytes": [8, 18]}]
    assert diff["unchanged"] == 1
    assert origin.diff(2)["added"] == origin.diff(2, 2)["changed"] == []  # to: the newest

    # Version 1 of the origin into another namespace: the same files, on the same blobs.
    fork = origin.fork(f"forks/{origin.name.split('/')[1]}", version=1)
    info = fork.info()
    assert info["latest"] == 1 and info["forked_from"] == f"{origin.name}@1"
    assert fork.get("/model") == b"<robot/>"
    root = cluster.data_dir / "datasets"
    assert (
        os.stat(root / fork.name / "versions/1/model").st_ino
        == os.stat(root / origin.name / "versions/1/model").st_ino
    )
    same = fork.diff(f"{origin.name}@1")
    assert same["added"] == same["removed"] == same["changed"] == [] and same["unchanged"] == 3
    # The fork changes on its own; its origin does not.
    fork.put("/model", b"<robot name='mine'/>")
    fork.create_version()
    assert fork.diff(f"{origin.name}@1")["changed"][0]["path"] == "/model"
    assert origin.get("/model", version=1) == b"<robot/>"

    # Errors name their field; a refused fork leaves nothing behind.
    with pytest.raises(brass.BrassError, match="exists already"):
        origin.fork(fork.name)
    with pytest.raises(DatasetNotFound):
        origin.fork(_name(), version=9)
    with pytest.raises(DatasetNotFound):
        brass.connect_to_dataset(_name(), url=cluster.url).fork(_name())
    unnamed = cluster.http.get(f"/datasets/{origin.name}/diff")
    assert unnamed.status_code == 400 and unnamed.json()["error"]["field"] == "from"
    bad = cluster.http.get(f"/datasets/{origin.name}/diff", params={"from": "nope"})
    assert bad.status_code == 400 and bad.json()["error"]["field"] == "from"


def test_fork_and_diff_from_the_shell(cluster: Cluster):
    import json
    import subprocess
    import sys

    origin = brass.connect_to_dataset(_name(), url=cluster.url, create=True)
    origin.put("/model", b"<robot/>")
    origin.create_version()
    fork = f"forks/{origin.name.split('/')[1]}_cli"

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "brass_client.cli", "datasets", *args, "--url", cluster.url],
            capture_output=True,
            text=True,
        )

    made = cli("fork", f"{origin.name}@1", fork)
    assert made.returncode == 0 and f"into {fork}" in made.stdout, made.stderr
    brass.connect_to_dataset(fork, url=cluster.url).put("/extra", b"x")
    brass.connect_to_dataset(fork, url=cluster.url).create_version()
    shown = cli("diff", fork, f"{origin.name}@1", "2")
    assert shown.returncode == 0, shown.stderr
    assert [f["path"] for f in json.loads(shown.stdout)["added"]] == ["/extra"]
    wrong = cli("fork", origin.name)
    assert wrong.returncode != 0 and "name the new dataset" in wrong.stderr
