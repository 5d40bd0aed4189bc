"""Whisker diagrams (Figures 3.9 and 3.10 of the original dissertation), as SVG or PNG: the part,
its centre of mass, every candidate grasp as a whisker back along its approach line from its
contact point (length proportional to Q, colour by how the push aligns the jaw on the nominal
part), and the best grasp's two jaws where they first touch the part, outside it.

One list of drawing primitives is made in pixel coordinates, then written as SVG or painted
with Pillow, so the two pictures are the same."""

from __future__ import annotations

import io
from dataclasses import dataclass
from xml.sax.saxutils import escape

import numpy as np
from analysis import PUSH_MODES, Candidates, jaw_faces

__all__ = ["MODE_COLOURS", "Diagram", "diagram", "whisker_png", "whisker_svg"]

SIZE = 480  # pixels, the longer side
#: Whisker colours by push mode on the nominal part (PUSH_MODES order).
MODE_COLOURS = {
    "none": "#9e9e9e",
    "flush": "#1f77b4",
    "zero_slip": "#2ca02c",
    "conservative_slip": "#ff7f0e",
    "vertex": "#9467bd",
}
JAW_COLOURS = ("#2ca02c", "#d62728")  # first jaw, second jaw (the paper's Figure 3.3)


@dataclass(frozen=True)
class Diagram:
    """A whisker diagram in pixels (y down): the part's outline, the centre of mass, one
    whisker per candidate (start, end, colour), the two jaws of the best grasp as
    rectangles, the best whisker, and labels."""

    width: int
    height: int
    outline: list[tuple[float, float]]
    center: tuple[float, float]
    whiskers: list[tuple[tuple[float, float], tuple[float, float], str]]
    jaws: list[list[tuple[float, float]]]
    best: tuple[tuple[float, float], tuple[float, float]]
    label: str
    title: str
    legend: list[tuple[str, str]]


def diagram(
    points: np.ndarray,
    center: np.ndarray,
    grasps: Candidates,
    quality: np.ndarray,
    width: float,
    modes: np.ndarray,
    title: str = "",
) -> Diagram:
    """Lay the diagram out: ``modes`` are the candidates' push modes on the nominal part
    (codes into PUSH_MODES)."""
    diameter = float(np.max(np.linalg.norm(points[:, None] - points[None], axis=2)))
    whisker = 0.35 * diameter  # the length of a Q = 1 whisker
    stub = 0.02 * diameter  # a Q = 0 candidate still shows where it is
    lengths = np.maximum(quality * whisker, stub)
    tips = grasps.points - grasps.directions * lengths[:, None]
    best = int(np.argmax(quality))
    first, second = jaw_faces(grasps.subset(np.array([best])), points, width)
    thickness = 0.05 * diameter
    d = grasps.directions[best]
    jaws = []
    for face, outward in ((first[0], -d), (second[0], d)):
        if np.isfinite(face).all():
            jaws.append(
                np.array(
                    [face[0], face[1], face[1] + outward * thickness, face[0] + outward * thickness]
                )
            )
    everything = np.vstack([points, tips, *jaws])
    low = everything.min(axis=0) - 0.08 * diameter
    high = everything.max(axis=0) + 0.08 * diameter
    span = high - low
    scale = SIZE / span.max()
    size_w, size_h = (round(float(v)) for v in span * scale)
    top = 28 if title else 8  # room for the title above

    def px(p: np.ndarray) -> tuple[float, float]:
        return (float((p[0] - low[0]) * scale), float((high[1] - p[1]) * scale + top))

    order = np.argsort(quality, kind="stable")  # the best drawn last, on top
    return Diagram(
        width=size_w,
        height=size_h + top + 22,
        outline=[px(p) for p in points],
        center=px(center),
        whiskers=[
            (px(grasps.points[i]), px(tips[i]), MODE_COLOURS[PUSH_MODES[int(modes[i])]])
            for i in order
        ],
        jaws=[[px(p) for p in jaw] for jaw in jaws],
        best=(px(grasps.points[best]), px(tips[best])),
        label=f"Q* = {quality[best]:.3f}",
        title=title,
        legend=[(name.replace("_", " "), colour) for name, colour in MODE_COLOURS.items()],
    )


def _points(ps: list[tuple[float, float]]) -> str:
    return " ".join(f"{x:.1f},{y:.1f}" for x, y in ps)


def whisker_svg(diagram: Diagram) -> str:
    """The diagram as an SVG document (no script, no external references)."""
    w, h = diagram.width, diagram.height
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">',
        f'<rect width="{w}" height="{h}" fill="white"/>',
        f'<polygon class="part" points="{_points(diagram.outline)}" fill="#d9d9d9" '
        'stroke="black" stroke-width="1.5"/>',
    ]
    for (x1, y1), (x2, y2), colour in diagram.whiskers:
        out.append(
            f'<line class="whisker" x1="{x1:.1f}" y1="{y1:.1f}" x2="{x2:.1f}" y2="{y2:.1f}" '
            f'stroke="{colour}" stroke-width="1.2"/>'
        )
    for jaw, colour in zip(diagram.jaws, JAW_COLOURS, strict=False):
        out.append(
            f'<polygon class="jaw" points="{_points(jaw)}" fill="{colour}" fill-opacity="0.8" '
            'stroke="black" stroke-width="0.8"/>'
        )
    (x1, y1), (x2, y2) = diagram.best
    out.append(
        f'<line class="best" x1="{x1:.1f}" y1="{y1:.1f}" x2="{x2:.1f}" y2="{y2:.1f}" '
        'stroke="#d62728" stroke-width="3"/>'
    )
    cx, cy = diagram.center
    out.append(f'<circle class="com" cx="{cx:.1f}" cy="{cy:.1f}" r="4" fill="black"/>')
    out.append(
        f'<text x="{x2 + 4:.1f}" y="{y2:.1f}" font-family="sans-serif" font-size="14" '
        f'fill="#d62728">{escape(diagram.label)}</text>'
    )
    if diagram.title:
        out.append(
            f'<text x="8" y="18" font-family="sans-serif" font-size="14">'
            f"{escape(diagram.title)}</text>"
        )
    x = 8.0
    for name, colour in diagram.legend:
        out.append(
            f'<text x="{x:.0f}" y="{h - 6}" font-family="sans-serif" font-size="11" '
            f'fill="{colour}">{escape(name)}</text>'
        )
        x += 7 * len(name) + 14
    out.append("</svg>")
    return "\n".join(out)


def whisker_png(diagram: Diagram) -> bytes:
    """The same picture as a PNG, painted with Pillow."""
    from PIL import Image, ImageDraw  # only the PNG needs it

    image = Image.new("RGB", (diagram.width, diagram.height), "white")
    draw = ImageDraw.Draw(image)
    draw.polygon(diagram.outline, fill="#d9d9d9", outline="black", width=2)
    for start, end, colour in diagram.whiskers:
        draw.line([start, end], fill=colour, width=1)
    for jaw, colour in zip(diagram.jaws, JAW_COLOURS, strict=False):
        draw.polygon(jaw, fill=colour, outline="black")
    draw.line(list(diagram.best), fill="#d62728", width=3)
    cx, cy = diagram.center
    draw.ellipse([cx - 4, cy - 4, cx + 4, cy + 4], fill="black")
    x2, y2 = diagram.best[1]
    draw.text((x2 + 4, y2 - 12), diagram.label, fill="#d62728")
    if diagram.title:
        draw.text((8, 6), diagram.title, fill="black")
    x = 8.0
    for name, colour in diagram.legend:
        draw.text((x, diagram.height - 16), name, fill=colour)
        x += 7 * len(name) + 14
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()
