"""pybullet scenes: parts (convex hulls of decimated meshes) and distractor primitives dropped into a bin or onto
a table. Physics runs in metres; poses come back as ``world_from_obj`` in mm (world z up, floor at z = 0).

Each ``drop`` resets the simulation, so a scene depends only on its arguments and generator (deterministic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.geometry.pose import Pose
from partpose.geometry.rotations import quat_to_rotmat, rotmat_to_quat
from partpose.synth.meshes import BOX, CYLINDER, SPHERE
from partpose.synth.sampling import random_rotation


@dataclass
class Body:
    """One dropped body: a part (``key`` = obj_id) or a distractor primitive (``key`` in PRIMITIVES) with
    ``scale`` (3,) mm; ``world_from_obj`` after settling (mm)."""

    key: object
    world_from_obj: Pose
    scale: np.ndarray | None = None

    def render_matrix(self) -> np.ndarray:
        T = self.world_from_obj.matrix
        if self.scale is not None:
            T = T @ np.diag([*self.scale, 1.0])
        return T


@dataclass
class Container:
    """``kind`` "bin" (floor + 4 walls) or "table" (floor only); inner size (mm)."""

    kind: str
    inner_x: float
    inner_y: float
    wall_h: float = 0.0
    wall_t: float = 12.0

    def wall_boxes(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(centre mm, full size mm) of the walls and the bin's floor slab."""
        if self.kind != "bin":
            return []
        x, y, h, t = self.inner_x, self.inner_y, self.wall_h, self.wall_t
        return [
            (np.array([0, 0, -t / 2]), np.array([x + 2 * t, y + 2 * t, t])),
            (np.array([(x + t) / 2, 0, h / 2]), np.array([t, y + 2 * t, h])),
            (np.array([-(x + t) / 2, 0, h / 2]), np.array([t, y + 2 * t, h])),
            (np.array([0, (y + t) / 2, h / 2]), np.array([x, t, h])),
            (np.array([0, -(y + t) / 2, h / 2]), np.array([x, t, h])),
        ]


class PhysicsScenes:
    """One pybullet DIRECT client; ``hulls``: obj_id -> convex hull vertices (m)."""

    def __init__(self, hulls: dict[int, np.ndarray], timestep: float = 1.0 / 240.0):
        import pybullet as p

        self.p = p
        self.cid = p.connect(p.DIRECT)
        self.hulls = hulls
        self.timestep = timestep

    def close(self) -> None:
        try:
            self.p.disconnect(self.cid)
        except Exception:  # noqa: BLE001
            pass

    def drop(self, rng: np.random.Generator, parts: list[int], container: Container,
             distractors: list[tuple[str, np.ndarray]] = (), max_seconds: float = 3.0) -> list[Body]:
        """Drop ``parts`` (obj_ids, repeats = instances) and ``distractors`` ([(primitive key, size mm)]) from
        random poses above the container; simulate until everything rests (or ``max_seconds``)."""
        p, cid = self.p, self.cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setTimeStep(self.timestep, physicsClientId=cid)
        p.setPhysicsEngineParameter(deterministicOverlappingPairs=1, physicsClientId=cid)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        p.createMultiBody(0, plane, physicsClientId=cid)
        for c, s in container.wall_boxes():
            sh = p.createCollisionShape(p.GEOM_BOX, halfExtents=(s / 2000.0).tolist(), physicsClientId=cid)
            p.createMultiBody(0, sh, basePosition=(c / 1000.0).tolist(), physicsClientId=cid)
        shapes = {}
        specs = [(int(o), None) for o in parts] + [(k, np.asarray(s, float)) for k, s in distractors]
        order = rng.permutation(len(specs))
        bodies = []
        z = max(container.wall_h, 0.0) + 60.0
        for i in order:
            key, size = specs[i]
            if size is None:
                if key not in shapes:
                    shapes[key] = p.createCollisionShape(p.GEOM_MESH, vertices=self.hulls[key].tolist(),
                                                         physicsClientId=cid)
                sh = shapes[key]
                extent = 2000.0 * float(np.abs(self.hulls[key]).max())
            elif key == BOX:
                sh = p.createCollisionShape(p.GEOM_BOX, halfExtents=(size / 2000.0).tolist(), physicsClientId=cid)
                extent = float(np.linalg.norm(size))
            elif key == CYLINDER:
                sh = p.createCollisionShape(p.GEOM_CYLINDER, radius=size[0] / 2000.0, height=size[2] / 1000.0,
                                            physicsClientId=cid)
                extent = float(np.hypot(size[0], size[2]))
            elif key == SPHERE:
                sh = p.createCollisionShape(p.GEOM_SPHERE, radius=size[0] / 2000.0, physicsClientId=cid)
                extent = float(size[0])
            else:
                raise ValueError(f"unknown body {key!r}")
            mx = max(container.inner_x / 2 - extent / 2, 1.0) * 0.9
            my = max(container.inner_y / 2 - extent / 2, 1.0) * 0.9
            pos = np.array([rng.uniform(-mx, mx), rng.uniform(-my, my), z + extent / 2])
            z += extent * 0.7
            q = rotmat_to_quat(random_rotation(rng))  # wxyz
            mass = 0.2 if size is None else 0.1
            b = p.createMultiBody(mass, sh, basePosition=(pos / 1000.0).tolist(),
                                  baseOrientation=[q[1], q[2], q[3], q[0]], physicsClientId=cid)
            p.changeDynamics(b, -1, lateralFriction=float(rng.uniform(0.4, 0.9)), restitution=0.1,
                             linearDamping=0.05, angularDamping=0.05, physicsClientId=cid)
            bodies.append((b, key, size))
        steps = int(max_seconds / self.timestep)
        for s in range(steps):
            p.stepSimulation(physicsClientId=cid)
            if s % 30 == 29 and s > 120:
                v = max(np.linalg.norm(p.getBaseVelocity(b, physicsClientId=cid)[0]) for b, _, _ in bodies)
                if v < 5e-3:
                    break
        out = []
        for b, key, size in bodies:
            pos, q = p.getBasePositionAndOrientation(b, physicsClientId=cid)
            R = quat_to_rotmat(np.array([q[3], q[0], q[1], q[2]]))
            out.append(Body(key, Pose(R, np.asarray(pos) * 1000.0), size))
        return out
