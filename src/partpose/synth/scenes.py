"""Scene composition: which parts, distractors and containers an image shows, and where (camera frame, mm).

* ``flying``: every part once at a random rotation, clustered in the image so that they overlap, plus 0-3 flying
  distractor primitives;
* ``bin`` / ``table``: one physics arrangement per unit (``synth.physics``), seen from ``views_per_scene``
  hemisphere cameras.

Every random number comes from the generator passed in (``synth.sampling.image_rng`` of the image or unit), so
a scene does not depend on which worker made it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.synth.settings import SynthSettings


@dataclass
class SceneSampler:
    """Samples scenes for one dataset. ``parts``: [(obj_id, cam_from_obj Pose)]; ``others``: [(render key,
    (4, 4) cam_from_obj including the primitive's scale, rgb colour in [0, 1] or None)]."""

    settings: SynthSettings
    cam: Camera
    obj_ids: list  # the parts' obj_ids, sorted
    diam: dict  # obj_id -> diameter (mm)
    dmed: float  # median part diameter (mm): distractor and container sizes
    dist: tuple  # (near, far) camera distance range (mm)
    floor_keys: list  # render keys of the floor textures (bin/table)
    physics: object = None  # synth.physics.PhysicsScenes (bin/table only)

    def flying(self, rng):
        """All parts once, random rotations, clustered in the image so that they overlap; 0-3 flying
        distractor primitives. Returns parts [(obj_id, cam_from_obj)] and others [(key, 4x4, rgb)]."""
        from partpose.synth.meshes import PRIMITIVES
        from partpose.synth.sampling import backproject_pixel, random_rotation

        cam = self.cam
        W, H = cam.width, cam.height
        d0, d1 = self.dist
        zc = rng.uniform(d0, d1)
        cu, cv = rng.uniform(0.3, 0.7) * W, rng.uniform(0.3, 0.7) * H
        spread = rng.uniform(0.06, 0.22)
        parts = []
        for o in rng.permutation(self.obj_ids):
            z = float(np.clip(zc + rng.normal(0, 0.15 * (d1 - d0)), d0, d1))
            u = float(np.clip(cu + rng.normal(0, spread * W), 0, W - 1))
            v = float(np.clip(cv + rng.normal(0, spread * H), 0, H - 1))
            parts.append((int(o), Pose(random_rotation(rng), backproject_pixel(cam, u, v, z))))
        others = []
        for _ in range(int(rng.integers(self.settings.distractors[0], self.settings.distractors[1] + 1))):
            key = PRIMITIVES[int(rng.integers(len(PRIMITIVES)))]
            size = self.dmed * rng.uniform(0.2, 0.8, size=3)
            if key != "_box":
                size[1] = size[0]
            if key == "_sphere":
                size[:] = size[0]
            if rng.random() < 0.5:  # an occluder in front of the cluster
                z = float(rng.uniform(d0, zc))
                u, v = cu + rng.normal(0, spread * W), cv + rng.normal(0, spread * H)
            else:
                z, u, v = float(rng.uniform(d0, d1)), rng.uniform(0, W), rng.uniform(0, H)
            T = Pose(random_rotation(rng), backproject_pixel(cam, u, v, z)).matrix
            others.append((key, T @ np.diag([*size, 1.0]), tuple(rng.uniform(0.1, 0.9, 3))))
        return parts, others

    def arrangement(self, group: int):
        """Physics scene of unit ``group`` (bin/table): bodies in world coordinates + container."""
        from partpose.synth.meshes import PRIMITIVES
        from partpose.synth.physics import Container
        from partpose.synth.sampling import STREAM_SCENE, image_rng

        rng = image_rng(self.settings.seed, group, STREAM_SCENE)
        n = self.settings.parts_per_scene
        parts = [int(self.obj_ids[i % len(self.obj_ids)]) for i in rng.permutation(max(n, len(self.obj_ids)))[:n]]
        side = max(2.5 * max(self.diam.values()), np.sqrt(n) * self.dmed * 1.3)
        if self.settings.scene == "bin":
            cont = Container("bin", side * rng.uniform(0.9, 1.1), side * rng.uniform(0.75, 0.95),
                             wall_h=self.dmed * rng.uniform(0.8, 1.3))
        else:
            cont = Container("table", side * 0.7, side * 0.6)
        distr = []
        for _ in range(int(rng.integers(self.settings.distractors[0], self.settings.distractors[1] + 1))):
            key = PRIMITIVES[int(rng.integers(len(PRIMITIVES)))]
            size = self.dmed * rng.uniform(0.2, 0.7, size=3)
            if key != "_box":
                size[1] = size[0]
            if key == "_sphere":
                size[:] = size[0]
            distr.append((key, size))
        bodies = self.physics.drop(rng, parts, cont, distr)
        look = {
            "floor": self.floor_keys[int(rng.integers(len(self.floor_keys)))],
            "floor_scale": float(rng.uniform(6.0, 12.0) * side),
            "bin_color": tuple(rng.uniform(0.1, 0.9, 3)),
            "distractor_colors": [tuple(rng.uniform(0.1, 0.9, 3)) for _ in distr],
        }
        return bodies, cont, look

    def view(self, rng, bodies, cont, look):
        from partpose.synth.sampling import sample_hemisphere_camera

        el = (40.0, 89.0) if cont.kind == "bin" else (20.0, 89.0)
        target = np.array([0.0, 0.0, cont.wall_h * 0.3])
        world_from_cam = sample_hemisphere_camera(rng, target, self.dist, el, target_jitter_mm=0.1 * cont.inner_x)
        cam_from_world = world_from_cam.inverse()
        parts, others = [], []
        dcols = iter(look["distractor_colors"])
        for b in bodies:
            if b.scale is None:
                parts.append((b.key, cam_from_world @ b.world_from_obj))
            else:
                others.append((b.key, cam_from_world.matrix @ b.render_matrix(), next(dcols)))
        Cw = cam_from_world.matrix
        for c, sz in cont.wall_boxes():
            T = np.eye(4)
            T[:3, 3] = c
            others.append(("_box", Cw @ T @ np.diag([*sz, 1.0]), look["bin_color"]))
        fs = look["floor_scale"]
        Tf = np.diag([fs, fs, 1.0, 1.0])
        Tf[2, 3] = -cont.wall_t if cont.kind == "bin" else 0.0
        others.append((look["floor"], Cw @ Tf, None))
        return parts, others
