"""Convex decomposition of collision meshes: the pieces cover the mesh (they stay
conservative), fit a concave mesh far tighter than its hull, and round-trip through the file a
robot dataset ships."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

sys.path[:0] = [str(Path(__file__).resolve().parent)]
import decomposition  # noqa: E402

# A U, 3 x 3 in plan with a 1 x 2 slot, 1 deep: the outline's corners, counter-clockwise.
OUTLINE = [(0, 0), (3, 0), (3, 3), (2, 3), (2, 1), (1, 1), (1, 3), (0, 3)]
CAP = [(0, 1, 4), (1, 2, 4), (2, 3, 4), (0, 4, 5), (0, 5, 7), (5, 6, 7)]


def _u_mesh() -> tuple[np.ndarray, np.ndarray]:
    n = len(OUTLINE)
    vertices = np.array([(x, y, z) for z in (0.0, 1.0) for x, y in OUTLINE], dtype=float)
    triangles = [(c, b, a) for a, b, c in CAP] + [(a + n, b + n, c + n) for a, b, c in CAP]
    for i in range(n):
        j = (i + 1) % n
        triangles += [(i, j, j + n), (i, j + n, i + n)]
    return vertices * 0.1, np.array(triangles)  # 30 cm across


def _inside(points: np.ndarray, piece: np.ndarray, tolerance: float = 1e-9) -> np.ndarray:
    planes = ConvexHull(piece).equations
    out: np.ndarray = (points @ planes[:, :3].T + planes[:, 3]).max(axis=1) <= tolerance
    return out


def test_the_pieces_cover_every_triangle_and_leave_the_slot_empty():
    vertices, triangles = _u_mesh()
    assert decomposition._closed_fill(vertices, triangles) == pytest.approx(7 / 9)
    pieces = decomposition.decompose(vertices, triangles)
    assert 2 <= len(pieces) <= decomposition.MAX_PIECES
    # Points all over the surface (each triangle sampled), each inside some piece.
    rng = np.random.default_rng(0)
    weights = rng.dirichlet(np.ones(3), size=(len(triangles), 40))
    surface = np.einsum("tkc,tcd->tkd", weights, vertices[triangles]).reshape(-1, 3)
    covered = np.zeros(len(surface), dtype=bool)
    for piece in pieces:
        covered |= _inside(surface, piece)
    assert covered.all()
    # The slot's middle is inside the hull but in no piece: the pieces fit the concavity.
    slot = np.array([[0.15, 0.25, 0.05]])
    assert _inside(slot, vertices)[0]
    assert not any(_inside(slot, piece)[0] for piece in pieces)


def test_a_convex_mesh_stays_one_piece():
    corners = np.array(np.meshgrid([0, 1], [0, 1], [0, 1])).reshape(3, -1).T.astype(float)
    hull = ConvexHull(corners)
    pieces = decomposition.decompose(corners, hull.simplices)
    assert len(pieces) == 1 and np.array_equal(pieces[0], corners)


def test_pieces_round_trip_through_the_shipped_file(tmp_path: Path):
    vertices, triangles = _u_mesh()
    key = decomposition.mesh_key(vertices, triangles)
    pieces = {key: decomposition.decompose(vertices, triangles)}
    path = tmp_path / "collision"
    path.write_bytes(decomposition.save(pieces))
    loaded = decomposition.load(path)
    assert list(loaded) == [key]
    assert all(np.array_equal(a, b) for a, b in zip(loaded[key], pieces[key], strict=True))
    # The key is the mesh's content: another mesh does not find these pieces.
    assert decomposition.mesh_key(vertices * 2, triangles) != key
    path.write_bytes(b"not an archive")
    with pytest.raises(ValueError):
        decomposition.load(path)
