"""``brass new ns/Name``: a service folder that works as made, and passes its own test.

It holds ``service.py`` (one method, typed and documented), ``service.toml`` (the manifest:
``brass up --services`` and ``brass load FOLDER`` read it), ``Dockerfile`` (the image
template, base image as a build argument; the service's own dependencies go in a
``requirements.txt`` beside it), and ``test_service.py`` (an in-process call, and one through a
real local Brass).
"""

from __future__ import annotations

import re
from pathlib import Path

from brass.manifest import MANIFEST
from brass.names import check_name

__all__ = ["scaffold"]

_DOCKERFILE = Path(__file__).parent / "docker" / "service.Dockerfile"

_SERVICE = '''"""{name}: a Brass service. Run a method here with
    brass run {folder}/service.py mean values='[1, 2, 3]'
and serve it with `brass up --services {parent}` (or `brass load {folder}`)."""

import numpy as np

from brass import Float, Int, Service, input, output
from brass.errors import InputError


class {cls}(Service):
    """Statistics of a list of numbers (replace with your algorithm)."""

    @input(Float[...], "values", doc="the numbers")
    @output(Float, "mean", doc="their arithmetic mean")
    @output(Int, "count", doc="how many there were")
    def mean(self, values):
        """The mean of ``values`` and how many there were."""
        if values.size == 0:
            raise InputError("values", "give at least one number")
        return {{"mean": float(np.mean(values)), "count": int(values.size)}}
'''

_MANIFEST = """[service]
name = "{name}"
class = "{cls}"
# file = "service.py"

# Datasets bound to the service's data resources when a call binds none:
# [bindings]
# robot = "robots/PR2"

# Worker limits, set when it is first loaded (`brass scale` changes them later):
[scaling]
min = 0
max = 4

# Build arguments of its image (`brass images build`):
# [build]
# args = {{ PIP_INDEX_URL = "https://pypi.org/simple" }}
"""

_TEST = '''"""Tests of {name}: `python -m pytest {folder}`."""

from pathlib import Path

import pytest

from brass.errors import InputError
from brass.testing import run_local, serve

HERE = Path(__file__).parent


def test_mean_in_process():
    # The same validation and codecs as a worker, no cluster: fast.
    assert run_local(str(HERE), "mean", {{"values": [1, 2, 3]}}) == {{"mean": 2.0, "count": 3}}
    with pytest.raises(InputError, match="values"):
        run_local(str(HERE), "mean", {{"values": []}})


def test_mean_through_brass():
    # A real local Brass (Valkey, gateway, a worker started on demand) and the proxy.
    with serve(HERE) as service:
        assert service.mean([1.0, 2.0, 6.0]) == (3.0, 3)
        with pytest.raises(InputError, match="values"):
            service.mean("not numbers")
'''


def _class_name(name: str) -> str:
    base = name.split("/", 1)[1]
    cls = "".join(part[:1].upper() + part[1:] for part in re.split(r"[^A-Za-z0-9]+", base))
    if not cls or not cls[0].isalpha():
        cls = "S" + cls
    return cls


def scaffold(name: str, folder: Path | None = None, force: bool = False) -> Path:
    """Write a service folder for ``name`` (``ns/Name``) at ``folder`` (default
    ``services/<name>``); refuses to overwrite files unless ``force``. Returns the folder."""
    check_name(name, "name")
    folder = Path(folder) if folder is not None else Path("services") / name.split("/")[1].lower()
    cls = _class_name(name)
    context = {
        "name": name,
        "cls": cls,
        "folder": folder.as_posix(),
        "parent": folder.parent.as_posix(),
    }
    files = {
        "service.py": _SERVICE.format(**context),
        MANIFEST: _MANIFEST.format(**context),
        "test_service.py": _TEST.format(**context),
        "Dockerfile": _DOCKERFILE.read_text(),
    }
    existing = [f for f in files if (folder / f).exists()]
    if existing and not force:
        raise FileExistsError(
            f"{folder} already has {', '.join(existing)}: choose another --dir, or --force"
        )
    folder.mkdir(parents=True, exist_ok=True)
    for file, text in files.items():
        (folder / file).write_text(text)
    return folder
