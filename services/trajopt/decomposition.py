"""Convex decomposition of a robot's collision meshes, and the file a robot dataset ships it in.

One convex hull per link is cheap for GJK but loose on concave links: the PR2's base hull
swallows the space its own forearm passes through. CoACD (Wei et al., SIGGRAPH 2022) splits
each mesh into a few convex pieces instead. It is slow (seconds to a minute per mesh), so it
runs once per robot dataset version, when the dataset is made (``datasets/robots/recipe.py``
ships the result at ``/collision``), never per call.

Pieces must stay conservative: CoACD may remesh a mesh before it cuts it, so its pieces need
not cover the original surface exactly. After cutting, every triangle of the original mesh is
cut into small patches, each given to the piece nearest its centroid, and that piece grows to
the hull of its own points and the patch's corners, so every patch of the original surface lies
inside a piece. Anything that reaches the link's surface therefore reaches a piece first.

The file is an ``.npz`` with one array per piece, ``<mesh key>/<i>`` (vertices, N x 3, in the
mesh's frame after the URDF's scale), where the key hashes the mesh's vertices and triangles
as Pinocchio loads them: the same mesh at another path or on another machine finds its pieces.

    python services/trajopt/decomposition.py URDF --packages DIR --out FILE.npz
"""

from __future__ import annotations

import argparse
import hashlib
import io
import time
from pathlib import Path

import coal
import numpy as np
import pinocchio as pin
from scipy.spatial import ConvexHull

__all__ = ["MAX_PIECES", "build", "decompose", "load", "mesh_arrays", "mesh_key", "save"]

FORMAT = 1
THRESHOLD = 0.1  # CoACD's concavity bound, relative to the mesh's size
MAX_PIECES = 8  # per mesh
CONVEX_ENOUGH = 0.95  # a closed mesh filling this share of its hull stays one piece
PATCH = 0.02  # longest edge of the surface patches the pieces must cover, of the mesh's size


def mesh_arrays(shape: coal.BVHModelBase) -> tuple[np.ndarray, np.ndarray]:
    """A loaded mesh's vertices (N x 3) and triangles (M x 3)."""
    vertices = np.asarray(shape.vertices(), dtype=float).reshape(-1, 3)
    triangles = []
    for i in range(shape.num_tris):
        triangle = shape.tri_indices(i)
        triangles.append([triangle[0], triangle[1], triangle[2]])
    return vertices, np.asarray(triangles, dtype=np.int64).reshape(-1, 3)


def mesh_key(vertices: np.ndarray, triangles: np.ndarray) -> str:
    digest = hashlib.sha256(np.ascontiguousarray(vertices, dtype="<f8").tobytes())
    digest.update(np.ascontiguousarray(triangles, dtype="<i8").tobytes())
    return digest.hexdigest()[:24]


def decompose(vertices: np.ndarray, triangles: np.ndarray) -> list[np.ndarray]:
    """Convex pieces (each a point set) whose union holds every triangle of the mesh."""
    if _closed_fill(vertices, triangles) >= CONVEX_ENOUGH:
        return [vertices]
    try:
        import coacd
    except ImportError as exc:  # only the recipe and this CLI need it
        raise RuntimeError("convex decomposition needs coacd: pip install coacd") from exc
    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(vertices, triangles),
        threshold=THRESHOLD,
        max_convex_hull=MAX_PIECES,
        preprocess_mode="auto",
        seed=0,
    )
    pieces = [np.asarray(points, dtype=float) for points, _ in parts if len(points) >= 4]
    return _covering(pieces, vertices, triangles) if len(pieces) > 1 else [vertices]


def _closed_fill(vertices: np.ndarray, triangles: np.ndarray) -> float:
    """The mesh's volume over its hull's, for a closed mesh (every edge in two triangles);
    0 for an open one, whose volume means nothing."""
    edges = np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    if len(triangles) < 4 or not np.all(counts == 2):
        return 0.0
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    volume = abs(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6
    return float(volume / ConvexHull(vertices).volume)


def _covering(
    pieces: list[np.ndarray], vertices: np.ndarray, triangles: np.ndarray
) -> list[np.ndarray]:
    """Each piece grown by the corners of the original surface's patches whose centroids lie
    nearest it (by the hull's facet planes), so every patch, and so every triangle, ends inside
    a piece. Patches are the triangles bisected to at most ``PATCH`` of the mesh's size, so a
    long triangle (a tube's side) cannot stretch one piece across a concavity."""
    corners = vertices[triangles]  # (M, 3, 3)
    size = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    corners = _bisected(corners, PATCH * size)
    centroids = corners.mean(axis=1)
    outside = np.empty((len(corners), len(pieces)))
    for j, points in enumerate(pieces):
        planes = ConvexHull(points).equations  # n . x + d <= 0 inside
        outside[:, j] = (centroids @ planes[:, :3].T + planes[:, 3]).max(axis=1)
    owner = np.argmin(outside, axis=1)
    grown = []
    for j, points in enumerate(pieces):
        joined = np.vstack([points, corners[owner == j].reshape(-1, 3)])
        grown.append(joined[ConvexHull(joined).vertices])
    return grown


def _bisected(corners: np.ndarray, longest: float) -> np.ndarray:
    """Triangles (M, 3, 3) split at the midpoint of their longest edge until no edge is
    longer than ``longest``."""
    done = []
    while len(corners):
        edges = np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=2)  # edge i: i -> i+1
        long = edges.max(axis=1) > longest
        done.append(corners[~long])
        corners, edges = corners[long], edges[long]
        first = np.argmax(edges, axis=1)  # the longest edge runs corner first -> first + 1
        rows = np.arange(len(corners))
        a = corners[rows, first]
        b = corners[rows, (first + 1) % 3]
        c = corners[rows, (first + 2) % 3]
        middle = (a + b) / 2
        corners = np.concatenate([np.stack([a, middle, c], 1), np.stack([middle, b, c], 1)])
    return np.concatenate(done)


def build(geometry: pin.GeometryModel) -> dict[str, list[np.ndarray]]:
    """Pieces of every mesh in ``geometry`` (each distinct mesh once), by mesh key."""
    found: dict[str, list[np.ndarray]] = {}
    for obj in geometry.geometryObjects:
        if not isinstance(obj.geometry, coal.BVHModelBase):
            continue
        vertices, triangles = mesh_arrays(obj.geometry)
        key = mesh_key(vertices, triangles)
        if key not in found:
            found[key] = decompose(vertices, triangles)
    return found


def save(pieces: dict[str, list[np.ndarray]]) -> bytes:
    arrays = {f"{key}/{i}": p for key, parts in pieces.items() for i, p in enumerate(parts)}
    buffer = io.BytesIO()
    np.savez_compressed(buffer, format=np.array(FORMAT), **arrays)
    return buffer.getvalue()


def load(path: Path) -> dict[str, list[np.ndarray]]:
    """The pieces a dataset ships; ``ValueError`` for a file of another format."""
    with np.load(path) as archive:
        if int(archive.get("format", -1)) != FORMAT:
            raise ValueError(f"{path.name}: not a format-{FORMAT} decomposition")
        names = [n.split("/") for n in archive.files if "/" in n]
        pieces: dict[str, list[np.ndarray]] = {}
        for key, index in sorted(names, key=lambda n: (n[0], int(n[1]))):
            pieces.setdefault(key, []).append(np.asarray(archive[f"{key}/{index}"]))
    return pieces


def main() -> None:
    parser = argparse.ArgumentParser(description="Convex pieces of a URDF's collision meshes")
    parser.add_argument("urdf")
    parser.add_argument("--packages", action="append", default=[], help="package directory")
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args()
    model = pin.buildModelFromUrdf(args.urdf)
    geometry = pin.buildGeomFromUrdf(
        model, args.urdf, pin.GeometryType.COLLISION, package_dirs=args.packages
    )
    began = time.perf_counter()
    pieces = build(geometry)
    args.out.write_bytes(save(pieces))
    count = sum(len(p) for p in pieces.values())
    print(
        f"{len(pieces)} meshes -> {count} pieces in {time.perf_counter() - began:.1f} s: {args.out}"
    )


if __name__ == "__main__":
    main()
