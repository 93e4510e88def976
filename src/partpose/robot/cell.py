"""The robot cell file: camera, hand-eye result, robot base, bin/table, grippers, parts with taught grasps.

See ``docs/robot.md`` and ``examples/cell.json``. Paths inside the file are relative to the file.
Frames: ``base`` (robot base), ``gripper`` (the tool centre point, TCP; +z of the TCP frame points out of the
flange towards the part), ``cam``, ``obj``, ``bin`` (origin at the centre of the inner floor, z up),
``table`` (top surface at z = 0, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.robot.collision import Convex, box_from_bounds, cylinder


def _pose(v, what: str) -> Pose:
    try:
        return Pose.from_matrix(np.asarray(v, dtype=np.float64)).orthonormalized()
    except (InputError, TypeError, ValueError) as e:
        raise InputError(f"{what}: expected 16 numbers row-major ({e})") from None


@dataclass(frozen=True)
class Gripper:
    """``two_finger``: fingers are boxes at x = +-(opening/2 .. opening/2 + finger_thickness), y = +-finger_width/2,
    z in [-finger_length, 0] (TCP between the finger tips), palm box above them. ``suction``: a cup cylinder
    z in [-cup_length, 0] (TCP at the cup lip) and a shaft cylinder above it."""

    name: str
    type: str
    finger_length_mm: float = 50.0
    finger_width_mm: float = 20.0
    finger_thickness_mm: float = 10.0
    max_opening_mm: float = 80.0
    palm_size_mm: tuple = (110.0, 40.0, 40.0)
    cup_radius_mm: float = 10.0
    cup_length_mm: float = 20.0
    shaft_radius_mm: float = 8.0
    shaft_length_mm: float = 100.0

    @classmethod
    def from_dict(cls, name: str, d: dict) -> Gripper:
        t = d.get("type")
        if t not in ("two_finger", "suction"):
            raise InputError(f"gripper {name!r}: type must be two_finger or suction, got {t!r}")
        known = {k for k in cls.__dataclass_fields__ if k not in ("name", "type")}
        unknown = set(d) - known - {"type"}
        if unknown:
            raise InputError(f"gripper {name!r}: unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
        kw = {k: (tuple(float(x) for x in v) if k == "palm_size_mm" else float(v)) for k, v in d.items() if k != "type"}
        return cls(name, t, **kw)

    def shapes(self, opening_mm: float | None = None) -> list[Convex]:
        """Collision shapes in the TCP frame."""
        if self.type == "suction":
            return [cylinder(self.cup_radius_mm, -self.cup_length_mm, 0.0, name="cup"),
                    cylinder(self.shaft_radius_mm, -self.cup_length_mm - self.shaft_length_mm, -self.cup_length_mm,
                             name="shaft")]
        o = self.max_opening_mm if opening_mm is None else float(opening_mm)
        if o > self.max_opening_mm + 1e-9:
            raise InputError(f"gripper {self.name!r}: opening {o} mm exceeds max_opening_mm {self.max_opening_mm}")
        L, w, th = self.finger_length_mm, self.finger_width_mm / 2, self.finger_thickness_mm
        px, py, pz = self.palm_size_mm
        return [box_from_bounds([o / 2, -w, -L], [o / 2 + th, w, 0.0], name="finger+"),
                box_from_bounds([-o / 2 - th, -w, -L], [-o / 2, w, 0.0], name="finger-"),
                box_from_bounds([-px / 2, -py / 2, -L - pz], [px / 2, py / 2, -L], name="palm")]


@dataclass(frozen=True)
class TaughtGrasp:
    gripper: str
    obj_from_grasp: Pose
    approach: np.ndarray  # unit vector in the grasp (TCP) frame along which the gripper moves in
    opening_mm: float | None = None


@dataclass
class PartSpec:
    obj_id: int
    bbox_min: np.ndarray
    bbox_size: np.ndarray
    symmetry_info: dict
    grasps: list[TaughtGrasp]

    def shape(self, base_from_obj: Pose, name: str = "") -> Convex:
        """The part's oriented bounding box in the base frame."""
        return box_from_bounds(self.bbox_min, self.bbox_min + self.bbox_size, base_from_obj, name)


@dataclass
class Planning:
    approach_distance_mm: float = 100.0
    min_clearance_mm: float = 2.0
    max_approach_angle_deg: float = 75.0
    preferred_approach: tuple = (0.0, 0.0, -1.0)  # in the base frame (top-down)
    clearance_cap_mm: float = 20.0
    w_score: float = 1.0
    w_clearance: float = 0.5
    w_angle: float = 0.5
    continuous_symmetry_steps: int = 12


@dataclass
class Cell:
    camera: Camera
    setup: str
    X: Pose  # gripper_from_cam (eye-in-hand) or base_from_cam (eye-to-hand)
    grippers: dict[str, Gripper]
    parts: dict[int, PartSpec]
    world_from_base: Pose = field(default_factory=Pose.identity)
    obstacles: list[Convex] = field(default_factory=list)
    planning: Planning = field(default_factory=Planning)
    path: Path | None = None

    def base_from_cam(self, base_from_gripper_capture: Pose | None = None) -> Pose:
        """Seed 000 Eq. 6: ``base_from_cam = base_from_gripper(capture) @ gripper_from_cam`` for eye-in-hand."""
        if self.setup == "eye-to-hand":
            return self.X
        if base_from_gripper_capture is None:
            raise InputError("eye-in-hand cell: the robot pose at capture (base_from_gripper) is needed to place "
                             "the detections in the base frame")
        return base_from_gripper_capture @ self.X

    @classmethod
    def from_json(cls, path) -> Cell:
        from partpose.data.io import read_json

        path = Path(path)
        d = read_json(path)
        try:
            return cls.from_dict(d, path.parent, path)
        except InputError as e:
            if str(e).startswith(str(path)):
                raise
            raise InputError(f"{path}: {e}") from None

    @classmethod
    def from_dict(cls, d: dict, root: Path = Path("."), path: Path | None = None) -> Cell:
        from partpose.data.io import read_json

        if not isinstance(d, dict):
            raise InputError("cell must be a JSON object")
        for k in ("camera", "handeye", "grippers", "parts"):
            if k not in d:
                raise InputError(f"cell is missing {k!r}")
        cam = d["camera"]
        camera = Camera.from_json(root / cam) if isinstance(cam, str) else Camera.from_dict(cam)
        he = d["handeye"]
        he = read_json(root / he) if isinstance(he, str) else he
        if "base_from_cam" in he:
            setup, X = "eye-to-hand", _pose(he["base_from_cam"], "handeye.base_from_cam")
        elif "gripper_from_cam" in he:
            setup, X = "eye-in-hand", _pose(he["gripper_from_cam"], "handeye.gripper_from_cam")
        else:
            raise InputError("handeye needs base_from_cam (eye-to-hand) or gripper_from_cam (eye-in-hand)")
        grippers = {n: Gripper.from_dict(n, g) for n, g in d["grippers"].items()}
        obstacles = []
        if "bin" in d:
            obstacles += bin_shapes(d["bin"])
        if "table" in d:
            t = d["table"]
            T = _pose(t.get("base_from_table", Pose.identity().to_list16()), "table.base_from_table")
            sx, sy = t.get("size_mm", [2000.0, 2000.0])
            obstacles.append(box_from_bounds([-sx / 2, -sy / 2, -20.0], [sx / 2, sy / 2, 0.0], T, "table"))
        infos = {}
        if "models_info" in d:
            infos = {int(k): v for k, v in read_json(root / d["models_info"]).items()}
        parts = {}
        for k, p in d["parts"].items():
            oid = int(k)
            info = dict(infos.get(oid, {}))
            if "model" in p:
                from partpose.data.catalog import load_mesh

                info.update({kk: vv for kk, vv in load_mesh(root / p["model"], oid).info.items() if kk not in info})
            info.update({kk: p[kk] for kk in ("symmetries_discrete", "symmetries_continuous", "diameter") if kk in p})
            if "bbox_min_mm" in p:
                lo, size = np.asarray(p["bbox_min_mm"], float), np.asarray(p["bbox_size_mm"], float)
            elif "min_x" in info:
                lo = np.array([info["min_x"], info["min_y"], info["min_z"]], float)
                size = np.array([info["size_x"], info["size_y"], info["size_z"]], float)
            else:
                raise InputError(f"part {oid}: give bbox_min_mm/bbox_size_mm, a model, or models_info")
            info.setdefault("diameter", float(np.linalg.norm(size)))
            grasps = []
            for gi, g in enumerate(p.get("grasps", [])):
                gname = g.get("gripper", next(iter(grippers)) if grippers else None)
                if gname not in grippers:
                    raise InputError(f"part {oid} grasp {gi}: unknown gripper {gname!r} (cell has {sorted(grippers)})")
                a = np.asarray(g.get("approach", [0.0, 0.0, 1.0]), float)
                if a.shape != (3,) or np.linalg.norm(a) < 1e-9:
                    raise InputError(f"part {oid} grasp {gi}: approach must be a non-zero 3-vector")
                grasps.append(TaughtGrasp(gname, _pose(g["obj_from_grasp"], f"part {oid} grasp {gi} obj_from_grasp"),
                                          a / np.linalg.norm(a), g.get("opening_mm")))
            parts[oid] = PartSpec(oid, lo, size, info, grasps)
        pl = Planning(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.get("planning", {}).items()})
        wfb = _pose(d["robot"]["world_from_base"], "robot.world_from_base") if "world_from_base" in d.get(
            "robot", {}) else Pose.identity()
        return cls(camera, setup, X, grippers, parts, wfb, obstacles, pl, path)


def bin_shapes(b: dict) -> list[Convex]:
    """Floor and four walls of a bin: ``{"base_from_bin": 16, "inner_size_mm": [x, y, height], "wall_mm": 5}``."""
    T = _pose(b.get("base_from_bin", Pose.identity().to_list16()), "bin.base_from_bin")
    x, y, h = (float(v) / (2 if i < 2 else 1) for i, v in enumerate(b["inner_size_mm"]))
    w = float(b.get("wall_mm", 5.0))
    return [
        box_from_bounds([-x - w, -y - w, -w], [x + w, y + w, 0.0], T, "bin floor"),
        box_from_bounds([x, -y - w, 0.0], [x + w, y + w, h], T, "bin wall +x"),
        box_from_bounds([-x - w, -y - w, 0.0], [-x, y + w, h], T, "bin wall -x"),
        box_from_bounds([-x, y, 0.0], [x, y + w, h], T, "bin wall +y"),
        box_from_bounds([-x, -y - w, 0.0], [x, -y, h], T, "bin wall -y"),
    ]
