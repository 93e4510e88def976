"""Convex collision primitives and an exact separating-axis test with a clearance estimate (mm).

Every shape is a convex polytope given by its vertices and its edge directions: boxes, prisms approximating
cylinders, and shapes swept along a straight approach (the convex hull of the start and end shape, whose
edges are the shape's edges plus the sweep vector). For two convex polytopes, the candidate separating axes
are the face normals of both and the cross products of edge pairs; all of them are cross products of two edge
directions from the union of both edge sets, which is what ``separation`` tests. The test is exact for
"do they intersect"; the returned gap is the largest separation over these axes, a lower bound on the true
distance (equal to it for face-vertex and edge-edge contacts), used as the clearance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.geometry.pose import Pose


@dataclass(frozen=True, eq=False)
class Convex:
    vertices: np.ndarray  # (N, 3)
    edges: np.ndarray  # (E, 3) unit edge directions
    name: str = ""

    def transformed(self, pose: Pose) -> Convex:
        return Convex(pose.apply(self.vertices), self.edges @ pose.R.T, self.name)

    def swept(self, vector) -> Convex:
        """The convex hull of this shape and its copy moved by ``vector`` (a straight approach path)."""
        v = np.asarray(vector, dtype=np.float64)
        n = float(np.linalg.norm(v))
        if n < 1e-9:
            return self
        return Convex(np.vstack([self.vertices, self.vertices + v]), np.vstack([self.edges, v / n]), self.name)


def box(half_extents, pose: Pose | None = None, name: str = "") -> Convex:
    h = np.asarray(half_extents, dtype=np.float64)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    c = Convex(signs * h, np.eye(3), name)
    return c.transformed(pose) if pose is not None else c


def box_from_bounds(lo, hi, pose: Pose | None = None, name: str = "") -> Convex:
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    centre = Pose(np.eye(3), (lo + hi) / 2)
    return box((hi - lo) / 2, pose @ centre if pose is not None else centre, name)


def cylinder(radius: float, z0: float, z1: float, pose: Pose | None = None, sides: int = 12, name: str = "") -> Convex:
    """A prism circumscribing the cylinder of ``radius`` about z from ``z0`` to ``z1`` (conservative)."""
    r = radius / np.cos(np.pi / sides)
    a = 2 * np.pi * (np.arange(sides) + 0.5) / sides
    ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    verts = np.vstack([np.column_stack([ring, np.full(sides, z0)]), np.column_stack([ring, np.full(sides, z1)])])
    d = np.roll(ring, -1, axis=0) - ring
    d = d[: sides // 2] if sides % 2 == 0 else d
    edges = np.vstack([[0.0, 0.0, 1.0], np.column_stack([d / np.linalg.norm(d, axis=1, keepdims=True), np.zeros(len(d))])])
    c = Convex(verts, edges, name)
    return c.transformed(pose) if pose is not None else c


def separation(a: Convex, b: Convex) -> float:
    """Largest gap (mm) between ``a`` and ``b`` over all candidate axes; <= 0 means they intersect
    (its magnitude then is a penetration depth estimate)."""
    e = np.vstack([a.edges, b.edges])
    i, j = np.triu_indices(len(e), k=1)
    axes = np.cross(e[i], e[j])
    n = np.linalg.norm(axes, axis=1)
    axes = np.vstack([axes[n > 1e-6] / n[n > 1e-6, None], e])
    pa = a.vertices @ axes.T
    pb = b.vertices @ axes.T
    gap = np.maximum(pb.min(axis=0) - pa.max(axis=0), pa.min(axis=0) - pb.max(axis=0))
    return float(gap.max())
