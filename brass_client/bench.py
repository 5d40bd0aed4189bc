"""``brass bench``: one method over a set of inputs, on several versions of a service (or
several services with the same method), side by side.

    brass bench example/Grasping analyzeShapeUncertainty --inputs parts.jsonl \\
        --versions 1,2 --quality best.quality --plot out.svg

Inputs come from a JSON Lines file (one object of inputs per line), a JSON file (one object, or
a list of them), a local folder of ``.json`` files, or a dataset (``ns/name[@v]``: its ``.json``
files), each an object of inputs by name. Every target gets every input ``--repeat`` times;
the report gives, per target, calls, errors by type, latency percentiles and, with a quality
figure (an output, or a dotted path into one; by default the method's only ``Float`` output),
its distribution; ``--plot`` draws latency and quality as box plots (``.svg`` or ``.png``).
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from brass.errors import BrassError, InputError
from brass.names import parse_ref

__all__ = ["Run", "bench", "load_inputs", "plot", "quality_path", "table"]


@dataclass
class Run:
    """What one target did with the inputs."""

    target: str
    seconds: list[float] = field(default_factory=list)
    errors: Counter[str] = field(default_factory=Counter)
    quality: list[float] = field(default_factory=list)

    @property
    def calls(self) -> int:
        return len(self.seconds) + sum(self.errors.values())

    def summary(self) -> dict[str, Any]:
        ms = np.array(self.seconds) * 1000
        q = np.array(self.quality)
        return {
            "target": self.target,
            "calls": self.calls,
            "errors": dict(self.errors),
            "latency_ms": _stats(ms, (50, 90, 99)),
            "quality": _stats(q, (50,)) if q.size else None,
        }


def _stats(values: np.ndarray, percentiles: Sequence[int]) -> dict[str, float] | None:
    if not values.size:
        return None
    found = {f"p{p}": float(np.percentile(values, p)) for p in percentiles}
    return {**found, "mean": float(values.mean()), "min": float(values.min()),
            "max": float(values.max())}  # fmt: skip


# --- inputs -----------------------------------------------------------------------------


def load_inputs(source: str, dataset: Callable[[str], Any] | None = None) -> list[dict[str, Any]]:
    """The input objects ``source`` holds (see the module docstring); ``dataset(name)`` gives
    a ``DatasetClient`` for a dataset source."""
    path = Path(source)
    if path.is_dir():
        found = [_one(json.loads(f.read_text()), str(f)) for f in sorted(path.glob("*.json"))]
    elif path.is_file():
        text = path.read_text()
        if path.suffix == ".jsonl":
            found = [
                _one(json.loads(line), f"{source}:{n}")
                for n, line in enumerate(text.splitlines(), 1)
                if line.strip()
            ]
        else:
            loaded = json.loads(text)
            items = loaded if isinstance(loaded, list) else [loaded]
            found = [_one(item, f"{source}[{n}]") for n, item in enumerate(items)]
    elif dataset is not None and "/" in source:
        name, version = parse_ref(source, "inputs")
        client = dataset(name)
        files = client.list(version or "latest")
        found = [
            _one(json.loads(client.get(f["path"], version or "latest")), f"{source}{f['path']}")
            for f in files
            if f["path"].endswith(".json")
        ]
    else:
        raise InputError("inputs", f"{source!r} is no file, folder or dataset")
    if not found:
        raise InputError("inputs", f"{source} holds no inputs")
    return found


def _one(item: Any, where: str) -> dict[str, Any]:
    if not isinstance(item, dict):
        raise InputError("inputs", f"{where}: each input must be an object of inputs by name")
    return item


# --- running ----------------------------------------------------------------------------


def quality_path(method: Any, given: str | None) -> list[str] | None:
    """The output (and keys into it) whose value is the quality figure: ``given``
    (``best.quality``), else the method's only ``Float`` output, else none."""
    if given:
        path = given.split(".")
        if path[0] not in {o.name for o in method.outputs}:
            names = ", ".join(o.name for o in method.outputs) or "none"
            raise InputError("quality", f"{method.name} has no output {path[0]!r} ({names})")
        return path
    floats = [o.name for o in method.outputs if getattr(o.type, "kind", "") == "float"]
    return floats if len(floats) == 1 else None


def _figure(outputs: dict[str, Any], path: list[str]) -> float:
    value: Any = outputs
    for key in path:
        value = value[int(key)] if isinstance(value, list) else value[key]
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"the quality figure is {number}")
    return number


def bench(
    call: Callable[[dict[str, Any]], dict[str, Any]],
    target: str,
    inputs: list[dict[str, Any]],
    repeat: int = 1,
    concurrency: int = 1,
    quality: list[str] | None = None,
    progress: Callable[[int], None] | None = None,
) -> Run:
    """Call ``call(inputs)`` for every input, ``repeat`` times, ``concurrency`` at once."""
    run = Run(target)

    def one(item: dict[str, Any]) -> None:
        began = time.perf_counter()
        try:
            outputs = call(item)
        except BrassError as exc:
            run.errors[type(exc).__name__] += 1
        else:
            run.seconds.append(time.perf_counter() - began)
            if quality is not None:
                try:
                    run.quality.append(_figure(outputs, quality))
                except (KeyError, IndexError, TypeError, ValueError):
                    run.errors["NoQualityFigure"] += 1
        if progress is not None:
            progress(1)

    work = [item for _ in range(repeat) for item in inputs]
    with ThreadPoolExecutor(max(1, concurrency)) as pool:
        list(pool.map(one, work))
    return run


# --- reporting --------------------------------------------------------------------------


def table(runs: list[Run]) -> list[list[str]]:
    """Rows of the report: a header, then one row per target."""
    rows = [["target", "calls", "errors", "p50 ms", "p90 ms", "p99 ms", "quality p50 [min, max]"]]
    for run in runs:
        s = run.summary()
        lat = s["latency_ms"] or {}
        q = s["quality"]
        rows.append(
            [
                run.target,
                str(s["calls"]),
                ", ".join(f"{k} {v}" for k, v in sorted(run.errors.items())) or "0",
                *(f"{lat[k]:.2f}" if lat else "—" for k in ("p50", "p90", "p99")),
                f"{q['p50']:.4g} [{q['min']:.4g}, {q['max']:.4g}]" if q else "—",
            ]
        )
    return rows


def plot(runs: list[Run], path: Path) -> None:
    """Box plots of latency (and quality, where there is one) per target: SVG or PNG."""
    panels = [("latency (ms)", [list(np.array(r.seconds) * 1000) for r in runs])]
    if any(r.quality for r in runs):
        panels.append(("quality", [r.quality for r in runs]))
    svg = _svg(panels, [r.target for r in runs])
    if path.suffix == ".svg":
        path.write_text(svg)
    elif path.suffix == ".png":
        _png(panels, [r.target for r in runs], path)
    else:
        raise InputError("plot", f"write .svg or .png, not {path.suffix or 'no suffix'}")


_W, _ROW, _LEFT, _TOP = 640, 36, 220, 40


def _boxes(values: list[float]) -> tuple[float, float, float, float, float] | None:
    if not values:
        return None
    q = np.percentile(values, [0, 25, 50, 75, 100])
    return float(q[0]), float(q[1]), float(q[2]), float(q[3]), float(q[4])


def _layout(panels: list[tuple[str, list[list[float]]]], targets: list[str]) -> Any:
    """Per panel: its title, y offset, and per target the x positions of min, q1, median, q3,
    max (or None), scaled to the panel's range."""
    y = _TOP
    laid = []
    for title, series in panels:
        flat = [v for values in series for v in values]
        low, high = (min(flat), max(flat)) if flat else (0.0, 1.0)
        span = (high - low) or 1.0
        scale = (_W - _LEFT - 30) / span
        rows = []
        for values in series:
            box = _boxes(values)
            rows.append(None if box is None else [_LEFT + (v - low) * scale for v in box])
        laid.append((title, y, rows, low, high))
        y += _ROW * len(targets) + 60
    return laid, y


def _svg(panels: list[tuple[str, list[list[float]]]], targets: list[str]) -> str:
    laid, height = _layout(panels, targets)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{_W}" height="{height}" '
           'font-family="sans-serif" font-size="12">']  # fmt: skip
    for title, y, rows, low, high in laid:
        out.append(f'<text x="10" y="{y - 15}" font-weight="bold">{_escape(title)}</text>')
        out.append(f'<text x="{_LEFT}" y="{y - 15}">{low:.4g}</text>')
        out.append(f'<text x="{_W - 30}" y="{y - 15}" text-anchor="end">{high:.4g}</text>')
        for i, (target, box) in enumerate(zip(targets, rows, strict=True)):
            mid = y + i * _ROW + _ROW / 2
            out.append(f'<text x="10" y="{mid + 4}">{_escape(target)}</text>')
            if box is None:
                continue
            lo, q1, med, q3, hi = box
            out.append(f'<line x1="{lo:.1f}" y1="{mid}" x2="{hi:.1f}" y2="{mid}" stroke="#555"/>')
            out.append(
                f'<rect class="box" x="{q1:.1f}" y="{mid - 10}" width="{max(q3 - q1, 1):.1f}" '
                f'height="20" fill="#9ecae1" stroke="#08519c"/>'
            )
            out.append(
                f'<line x1="{med:.1f}" y1="{mid - 10}" x2="{med:.1f}" y2="{mid + 10}" '
                'stroke="#08306b" stroke-width="2"/>'
            )
    out.append("</svg>")
    return "\n".join(out)


def _png(panels: list[tuple[str, list[list[float]]]], targets: list[str], path: Path) -> None:
    from PIL import Image, ImageDraw

    laid, height = _layout(panels, targets)
    image = Image.new("RGB", (_W, int(height)), "white")
    draw = ImageDraw.Draw(image)
    for title, y, rows, low, high in laid:
        draw.text((10, y - 25), title, fill="black")
        draw.text((_LEFT, y - 25), f"{low:.4g}", fill="black")
        draw.text((_W - 80, y - 25), f"{high:.4g}", fill="black")
        for i, (target, box) in enumerate(zip(targets, rows, strict=True)):
            mid = y + i * _ROW + _ROW / 2
            draw.text((10, mid - 6), target, fill="black")
            if box is None:
                continue
            lo, q1, med, q3, hi = box
            draw.line([(lo, mid), (hi, mid)], fill="#555555")
            draw.rectangle([(q1, mid - 10), (max(q3, q1 + 1), mid + 10)], "#9ecae1", "#08519c")
            draw.line([(med, mid - 10), (med, mid + 10)], fill="#08306b", width=2)
    image.save(path)


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
