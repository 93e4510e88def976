"""Rendered annotation sequences with known answers (``partpose annotate example``, tests, the benchmark).

A static scene: a ChArUco board (world frame = board frame, mm, z into the board, so "up" is -z) with LM-O parts
standing on it, seen by a camera moving around it (azimuth all around, varied elevation and distance). Per frame:
the board image by the exact plane homography (``robot.synthetic.render_board_view``), the parts by the project
renderer composited over it, depth of parts + board plane from the renderer with the synth sensor noise model
(``synth.randomize.sensor_depth``). Written as an annotate input folder (``rgb/``, ``depth/``, ``camera.json``,
``board.json``) plus ``truth/`` (``scene_gt.json``, ``scene_camera.json`` with ``cam_R_w2c``/``cam_t_w2c``,
``world_from_obj.json``, ``results.csv``: the truth as a BOP results CSV).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat, look_at_rotmat
from partpose.robot.board import BoardSpec

#: 420 x 300 mm board: room for three LM-O parts with free corners around them
EXAMPLE_BOARD = BoardSpec(squares_x=14, squares_y=10, square_mm=30.0, marker_mm=22.0, dictionary="DICT_5X5_100")
LMO_MODELS = Path(__file__).resolve().parents[3] / "examples" / "lmo_mini" / "models"
WORLD_UP = np.array([0.0, 0.0, -1.0])  # board frame z points into the board


@dataclass(frozen=True)
class ExampleConfig:
    """One rendered sequence."""

    n_frames: int = 30
    width: int = 640
    height: int = 480
    f_px: float = 600.0  # focal length (px)
    obj_ids: tuple[int, ...] = (1, 5, 6)
    distance_mm: tuple[float, float] = (450.0, 700.0)  # camera to board centre
    elevation_deg: tuple[float, float] = (35.0, 75.0)  # above the board plane
    board: BoardSpec = EXAMPLE_BOARD
    depth: bool = True  # write depth/ (noisy)
    depth_noise: bool = True  # synth sensor noise model on the depth
    depth_scale: float = 0.1  # mm per depth PNG unit
    supersample: int = 2  # board render anti-aliasing
    image_noise: float = 1.0  # grey levels
    models_dir: Path = LMO_MODELS


@dataclass
class ExampleSequence:
    camera: Camera
    board: BoardSpec
    rgb: list[np.ndarray]  # (H, W, 3) uint8
    depth: list[np.ndarray] | None  # (H, W) float32 mm
    cam_from_world: list[Pose]
    world_from_obj: dict[int, Pose]
    masks_visib: list[list[np.ndarray]] = field(default_factory=list)  # per frame, per obj (obj_ids order)


def example_camera(cfg: ExampleConfig) -> Camera:
    w, h, f = cfg.width, cfg.height, cfg.f_px
    return Camera(np.array([[f, 0, (w - 1) / 2 + 3.1], [0, f, (h - 1) / 2 - 2.3], [0, 0, 1]]), w, h)


def place_parts(models: dict, board: BoardSpec, rng) -> dict[int, Pose]:
    """``world_from_obj`` per part: upright (model +z up, i.e. world -z), random yaw, resting on the board plane
    (its highest world z = 0), footprints apart and inside the board with a one-square margin."""
    w, h = board.size_mm
    placed: list[tuple[np.ndarray, float]] = []
    out = {}
    flip = np.diag([1.0, -1.0, -1.0])  # model +z -> world -z (up)
    for oid, m in models.items():
        v = np.asarray(m.vertices, np.float64)
        for _ in range(2000):
            R = axis_angle_to_rotmat(np.array([0, 0, rng.uniform(-np.pi, np.pi)])) @ flip
            vw = v @ R.T
            r = 0.5 * float(np.hypot(np.ptp(vw[:, 0]), np.ptp(vw[:, 1])))
            c = np.array([rng.uniform(board.square_mm + r, w - board.square_mm - r),
                          rng.uniform(board.square_mm + r, h - board.square_mm - r)]) if r < min(w, h) / 2 - \
                board.square_mm else np.array([w / 2, h / 2])
            if all(np.linalg.norm(c - c2) > r + r2 + 10.0 for c2, r2 in placed):
                break
        mid = 0.5 * (vw[:, :2].min(axis=0) + vw[:, :2].max(axis=0))
        t = np.array([c[0] - mid[0], c[1] - mid[1], -vw[:, 2].max()])
        placed.append((c, r))
        out[int(oid)] = Pose(R, t)
    return out


def camera_trajectory(cfg: ExampleConfig, rng) -> list[Pose]:
    """``cam_from_world`` per frame: a loop around the board centre, elevation and distance varied."""
    w, h = cfg.board.size_mm
    centre = np.array([w / 2, h / 2, 0.0])
    out = []
    n = cfg.n_frames
    for i in range(n):
        az = 2 * np.pi * i / n + rng.uniform(-0.15, 0.15)
        el = np.radians(cfg.elevation_deg[0] + (cfg.elevation_deg[1] - cfg.elevation_deg[0]) * (0.5 + 0.5 * np.sin(
            3 * 2 * np.pi * i / n + rng.uniform(-0.3, 0.3))))
        d = rng.uniform(*cfg.distance_mm)
        eye = centre + d * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), 0.0]) + d * np.sin(el) * WORLD_UP
        target = centre + np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), -30.0])
        R = look_at_rotmat(eye, target, up=WORLD_UP)
        out.append(Pose(R, eye).inverse())
    return out


def make_example(cfg: ExampleConfig = ExampleConfig(), seed: int = 0) -> ExampleSequence:
    """Render the sequence (needs the EGL renderer)."""
    from partpose.data.catalog import Catalog
    from partpose.render.renderer import Renderer
    from partpose.robot.synthetic import render_board_view
    from partpose.synth.depth_scenes import table_plane
    from partpose.synth.randomize import sensor_depth

    rng = np.random.default_rng(seed)
    cat = Catalog.from_dir(cfg.models_dir)
    models = {o: cat[o] for o in cfg.obj_ids}
    camera = example_camera(cfg)
    world_from_obj = place_parts(models, cfg.board, rng)
    traj = camera_trajectory(cfg, rng)
    board_img = cfg.board.image(10.0)
    rgbs, depths, masks = [], [] if cfg.depth else None, []
    with Renderer(cfg.width, cfg.height) as r:
        for oid, m in models.items():
            r.add_model(m, oid)
        r.add_model(table_plane(4000.0), "plane")
        for cam_from_world in traj:
            grey = render_board_view(cfg.board, camera, cam_from_world, supersample=cfg.supersample,
                                     image_noise=0.0, _board_img=board_img)
            bg = np.repeat(grey[..., None], 3, axis=2)
            inst = [(oid, cam_from_world @ world_from_obj[oid]) for oid in models]
            out = r.render(inst, camera, rgb=True, depth=False, masks=True, background=bg)
            img = out.rgb.astype(np.float64) + rng.normal(0, cfg.image_noise, out.rgb.shape)
            rgbs.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
            masks.append(list(out.masks_visib))
            if cfg.depth:
                d = r.render_depth(inst + [("plane", cam_from_world)], camera)
                depths.append(sensor_depth(d, rng) if cfg.depth_noise else d)
    return ExampleSequence(camera, cfg.board, rgbs, depths, traj, world_from_obj, masks)


def write_example(seq: ExampleSequence, out_dir, depth_scale: float = 0.1) -> Path:
    """Write the annotate input folder and ``truth/`` (see the module docstring)."""
    from partpose.data.bop import pose_to_bop
    from partpose.data.io import write_depth_atomic, write_image_atomic, write_json_atomic
    from partpose.data.results import PoseResult, write_results_csv

    out = Path(out_dir)
    for k, img in enumerate(seq.rgb):
        write_image_atomic(out / "rgb" / f"{k:06d}.png", img)
        if seq.depth is not None:
            write_depth_atomic(out / "depth" / f"{k:06d}.png", seq.depth[k], depth_scale)
    cam = seq.camera.to_dict()
    cam["depth_scale"] = depth_scale
    write_json_atomic(out / "camera.json", cam)
    write_json_atomic(out / "board.json", seq.board.to_dict())
    gt, cams, rows = {}, {}, []
    for k, cw in enumerate(seq.cam_from_world):
        gt[str(k)] = [{**pose_to_bop(cw @ p), "obj_id": o} for o, p in seq.world_from_obj.items()]
        cams[str(k)] = {"cam_K": cam["cam_K"], "depth_scale": depth_scale, "cam_R_w2c": cw.R.reshape(-1).tolist(),
                        "cam_t_w2c": cw.t.tolist()}
        rows += [PoseResult(1, k, o, 1.0, cw @ p) for o, p in seq.world_from_obj.items()]
    write_json_atomic(out / "truth" / "scene_gt.json", gt)
    write_json_atomic(out / "truth" / "scene_camera.json", cams)
    write_json_atomic(out / "truth" / "world_from_obj.json", {str(o): p.to_list16() for o, p in
                                                              seq.world_from_obj.items()})
    write_results_csv(out / "truth" / "results.csv", rows)
    return out
