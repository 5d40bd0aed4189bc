"""Calls as multipart/form-data (``curl -F``), against a real gateway and worker."""

from __future__ import annotations

import io
import json
import subprocess

import numpy as np
import pytest
from PIL import Image

from tests.conftest import ROOT, Cluster

MEDIA = ROOT / "tests" / "services" / "media" / "service.py"


@pytest.fixture(scope="module")
def media(cluster: Cluster) -> str:
    service = cluster.load(MEDIA)
    cluster.worker(service)
    return service


def _png(array: np.ndarray, mode: str | None = None) -> bytes:
    out = io.BytesIO()
    Image.fromarray(array, mode).save(out, format="PNG")
    return out.getvalue()


def _npy(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    np.save(out, array)
    return out.getvalue()


PIXELS = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3) * 10
POINTS = np.array([[0.0, 1.0, 2.0], [3.0, 4.5, 5.0]])


def _post(cluster: Cluster, service: str, files: dict, data: dict, **kw):
    return cluster.http.post(f"/services/{service}/describe", files=files, data=data, **kw)


def test_curl_uploads_a_png_bytes_and_an_array(cluster: Cluster, media: str, tmp_path, admin_key):
    (tmp_path / "img.png").write_bytes(_png(PIXELS))
    (tmp_path / "blob.bin").write_bytes(b"\x00\x01\xfe")
    (tmp_path / "points.npy").write_bytes(_npy(POINTS))
    answer = subprocess.run(
        [
            "curl",
            "-sS",
            "-H",
            f"Authorization: Bearer {admin_key}",
            "-F",
            f"image=@{tmp_path / 'img.png'}",
            "-F",
            f"blob=@{tmp_path / 'blob.bin'}",
            "-F",
            f"points=@{tmp_path / 'points.npy'}",
            "-F",
            "label=hello form",
            "-F",
            "scale=1.25",
            f"{cluster.url}/services/{media}/describe",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    summary = json.loads(answer.stdout)["summary"]
    assert summary == {
        "image_shape": [2, 3, 3],
        "image_sum": int(PIXELS.astype(np.int64).sum()),
        "blob": "0001fe",
        "points": POINTS.tolist(),
        "label": "hello form",
        "scaled": 2.5,
    }
    # The same call in JSON gives the same answer.
    same = cluster.post(
        media,
        "describe",
        {
            "image": PIXELS.tolist(),
            "blob": "AAH+",
            "points": POINTS.tolist(),
            "label": "hello form",
            "scale": 1.25,
        },
    )
    assert same.json()["summary"] == summary


def test_parts_by_the_input_they_fill(cluster: Cluster, media: str):
    grey = np.array([[0, 128], [255, 7]], dtype=np.uint8)
    palette = Image.fromarray(PIXELS).convert("P")
    buffer = io.BytesIO()
    palette.save(buffer, format="PNG")
    for image, shape in ((_png(grey), [2, 2]), (buffer.getvalue(), [2, 3, 3])):
        answer = _post(
            cluster,
            media,
            {"image": ("x.png", image, "image/png")},
            # Bytes from a plain field; an optional input's part left empty, as a form does.
            {"blob": "raw", "label": "x", "scale": "3", "points": ""},
        )
        assert answer.status_code == 200, answer.text
        summary = answer.json()["summary"]
        assert summary["image_shape"] == shape and summary["blob"] == b"raw".hex()
        assert summary["points"] is None and summary["scaled"] == 6.0
    jpeg = io.BytesIO()
    Image.fromarray(np.full((8, 8, 3), 200, dtype=np.uint8)).save(jpeg, format="JPEG")
    answer = _post(
        cluster,
        media,
        {"image": ("x.jpg", jpeg.getvalue(), "image/jpeg")},
        {"blob": "", "label": "j", "scale": "1", "points": json.dumps(POINTS.tolist())},
    )
    assert answer.status_code == 200 and answer.json()["summary"]["image_shape"] == [8, 8, 3]
    assert answer.json()["summary"]["points"] == POINTS.tolist()


@pytest.mark.parametrize(
    ("files", "data", "field", "says"),
    [
        ({"image": ("x.png", b"not an image", "image/png")}, {}, "image", "PNG or JPEG"),
        (
            {"image": ("x.png", _png(np.full((2, 2), 1000, np.uint16)), "image/png")},
            {},
            "image",
            "8-bit",
        ),
        (
            {"image": ("x.png", _png(PIXELS), "image/png"), "points": ("p.npy", b"\x93NUMPYxx")},
            {},
            "points",
            ".npy",
        ),
        (
            {
                "image": ("x.png", _png(PIXELS), "image/png"),
                "points": ("p.npy", _npy(np.array([object()], dtype=object))),
            },
            {},
            "points",
            "no pickles",
        ),
        ({"image": ("x.png", _png(PIXELS), "image/png")}, {"scale": "fast"}, "scale", "number"),
    ],
    ids=["not an image", "16-bit", "a broken npy", "a pickle", "text for a number"],
)
def test_a_bad_part_names_its_input(cluster: Cluster, media: str, files, data, field, says):
    full = {"blob": "x", "label": "l", "scale": "1", **data}
    if "points" not in files:
        full["points"] = ""
    answer = _post(cluster, media, files, full)
    assert answer.status_code == 400, answer.text
    error = answer.json()["error"]
    assert error["field"] == field and says in error["message"], error


def test_malformed_multipart_and_where_it_is_not_taken(cluster: Cluster, media: str, admin_key):
    no_boundary = cluster.http.post(
        f"/services/{media}/describe",
        content=b"--x\r\n",
        headers={"Content-Type": "multipart/form-data"},
    )
    assert no_boundary.status_code == 400 and "boundary" in no_boundary.json()["error"]["message"]
    truncated = cluster.http.post(
        f"/services/{media}/describe",
        content=b'--b\r\nContent-Disposition: form-data; name="label"\r\n\r\nx',
        headers={"Content-Type": "multipart/form-data; boundary=b"},
    )
    assert truncated.status_code == 400 and "multipart" in truncated.json()["error"]["message"]
    twice = cluster.http.post(
        f"/services/{media}/describe",
        files=[("label", (None, "a")), ("label", (None, "b"))],
    )
    assert twice.status_code == 400 and twice.json()["error"]["field"] == "label"
    # Only calls take forms with files; elsewhere a clear 415.
    elsewhere = cluster.http.post(
        "/datasets/tests/formy",
        files={"kind": (None, "binary")},
        headers={"Authorization": f"Bearer {admin_key}"},
    )
    assert elsewhere.status_code == 415 and "for calls" in elsewhere.json()["error"]["message"]
