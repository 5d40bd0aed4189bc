"""``brass bench`` against a real gateway: two versions side by side, errors counted, a
quality figure's distribution, the plots."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET

from PIL import Image

import brass
from tests.conftest import ROOT, Cluster

SPLIT = ROOT / "tests" / "services" / "split" / "service.py"


def _bench(cluster: Cluster, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "brass_client.cli", "bench", *args, "--url", cluster.url],
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_two_versions_side_by_side_with_errors_quality_and_plots(cluster: Cluster, tmp_path):
    first = cluster.load(SPLIT)
    name = first.split("@")[0]
    second = cluster.load(SPLIT, name)
    for service in (first, second):
        cluster.worker(service)
    inputs = tmp_path / "inputs.jsonl"
    inputs.write_text("\n".join(json.dumps({"x": x}) for x in (1, 2, 3, "oops")) + "\n")
    versions = f"{first.split('@')[1]},{second.split('@')[1]}"
    svg, png = tmp_path / "out.svg", tmp_path / "out.png"
    done = _bench(
        cluster, name, "split", "--inputs", str(inputs), "--versions", versions,
        "--quality", "half", "--repeat", "2", "--concurrency", "2", "--json", "--plot", str(svg),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    runs = json.loads(done.stdout)
    assert [r["target"] for r in runs] == [first, second]
    for run in runs:
        assert run["calls"] == 8 and run["errors"] == {"InputError": 2}
        assert run["quality"]["p50"] == 1.0
        assert (run["quality"]["min"], run["quality"]["max"]) == (0.5, 1.5)
        assert 0 < run["latency_ms"]["p50"] <= run["latency_ms"]["p99"]
    drawn = ET.parse(svg).getroot()
    boxes = [e for e in drawn.iter() if e.tag.endswith("rect") and e.get("class") == "box"]
    assert len(boxes) == 4  # latency and quality, for each version
    # The table, and a PNG.
    shown = _bench(
        cluster, name, "split", "--inputs", str(inputs), "--versions", versions,
        "--quality", "double", "--plot", str(png),
    )  # fmt: skip
    assert shown.returncode == 0, shown.stderr
    assert first in shown.stdout and second in shown.stdout and "InputError 1" in shown.stdout
    with Image.open(png) as image:
        assert image.format == "PNG" and image.size[0] == 640


def test_inputs_from_a_dataset_and_errors_that_name_the_option(cluster: Cluster, tmp_path):
    service = cluster.load(SPLIT)
    cluster.worker(service)
    name = f"tests/bench_{service.split('_')[1].split('@')[0]}"
    brass.connect_to_dataset(name, url=cluster.url, create=True).publish(
        {f"/{x}.json": json.dumps({"x": x}).encode() for x in (4, 8)} | {"/README": b"not one"}
    )
    done = _bench(cluster, service, "split", "--inputs", name, "--quality", "double", "--json")
    assert done.returncode == 0, done.stderr
    (run,) = json.loads(done.stdout)
    assert run["calls"] == 2 and run["quality"]["max"] == 16.0
    wrong = _bench(cluster, service, "split", "--inputs", name, "--quality", "third")
    assert wrong.returncode != 0 and "quality" in wrong.stderr and "half" in wrong.stderr
    missing = _bench(cluster, service, "split", "--inputs", str(tmp_path / "none.jsonl"))
    assert missing.returncode != 0 and "inputs" in missing.stderr
    (tmp_path / "bad.jsonl").write_text("[1, 2]\n")
    bad = _bench(cluster, service, "split", "--inputs", str(tmp_path / "bad.jsonl"))
    assert bad.returncode != 0 and "object of inputs" in bad.stderr
