"""Whisker diagrams (Figures 3.9 and 3.10 of the original dissertation) as SVG: the part, every
candidate grasp as a segment back along its approach line from its contact point, of length
proportional to its Q, and the best grasp labelled with its first jaw drawn."""

from __future__ import annotations

from xml.sax.saxutils import escape

import numpy as np
from analysis import Candidates

__all__ = ["whisker_svg"]

SIZE = 480  # pixels, the longer side


def whisker_svg(
    points: np.ndarray,
    center: np.ndarray,
    grasps: Candidates,
    quality: np.ndarray,
    width: float,
    title: str = "",
) -> str:
    diameter = float(np.max(np.linalg.norm(points[:, None] - points[None], axis=2)))
    whisker = 0.35 * diameter  # the length of a Q = 1 whisker
    tips = grasps.points - grasps.directions * (quality[:, None] * whisker)
    everything = np.vstack([points, tips])
    low, high = everything.min(axis=0) - 0.1 * diameter, everything.max(axis=0) + 0.1 * diameter
    span = high - low
    scale = SIZE / span.max()
    w, h = span * scale

    def xy(p: np.ndarray) -> str:
        # SVG's y grows downward: flip.
        return f"{(p[0] - low[0]) * scale:.1f},{(high[1] - p[1]) * scale:.1f}"

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0f}" height="{h:.0f}" '
        f'viewBox="0 0 {w:.0f} {h:.0f}">',
        f'<rect width="{w:.0f}" height="{h:.0f}" fill="white"/>',
        f'<polygon points="{" ".join(xy(p) for p in points)}" fill="#d9d9d9" stroke="black" '
        'stroke-width="1.5"/>',
    ]
    c = xy(center)
    cx, cy = c.split(",")
    parts.append(f'<circle cx="{cx}" cy="{cy}" r="4" fill="black"/>')
    for i in np.argsort(quality):
        color = "#1f77b4" if quality[i] > 0 else "#bbbbbb"
        parts.append(
            f'<line x1="{xy(grasps.points[i]).split(",")[0]}" '
            f'y1="{xy(grasps.points[i]).split(",")[1]}" x2="{xy(tips[i]).split(",")[0]}" '
            f'y2="{xy(tips[i]).split(",")[1]}" stroke="{color}" stroke-width="1"/>'
        )
    best = int(np.argmax(quality))
    d = grasps.directions[best]
    u = np.array([-d[1], d[0]])
    side = 1.0 if grasps.angles[best] >= 0 else -1.0
    corner = grasps.points[best]
    jaw = [corner, corner + side * width * u, corner + side * width * u - 0.04 * diameter * d,
           corner - 0.04 * diameter * d]  # fmt: skip
    parts.append(
        f'<polygon points="{" ".join(xy(p) for p in jaw)}" fill="#2ca02c" stroke="#145214"/>'
    )
    parts.append(
        f'<line x1="{xy(corner).split(",")[0]}" y1="{xy(corner).split(",")[1]}" '
        f'x2="{xy(tips[best]).split(",")[0]}" y2="{xy(tips[best]).split(",")[1]}" '
        'stroke="#d62728" stroke-width="3"/>'
    )
    label = xy(tips[best]).split(",")
    parts.append(
        f'<text x="{label[0]}" y="{label[1]}" font-family="sans-serif" font-size="14" '
        f'fill="#d62728">Q* = {quality[best]:.3f}</text>'
    )
    if title:
        parts.append(
            f'<text x="8" y="18" font-family="sans-serif" font-size="14">{escape(title)}</text>'
        )
    parts.append("</svg>")
    return "\n".join(parts)
