"""``partpose calibrate handeye|intrinsics|example``: hand-eye and camera calibration from ChArUco images."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import add_subverbs, arg

HELP = "Calibrate the robot cell: hand-eye (eye-in-hand / eye-to-hand), camera intrinsics, example data."


@dataclass(frozen=True)
class HandEyeConfig:
    images: Path = arg(help="folder of board images named in --robot-poses")
    robot_poses: Path = arg(help='JSON list of {"image": "000.png", "base_from_gripper": 16 numbers row-major, mm}')
    board: Path = arg(help='board JSON {"type": "charuco", "squares_x", "squares_y", "square_mm", "marker_mm", '
                      '"dictionary"}')
    out: Path = arg(help="output HANDEYE.json (written atomically)")
    camera: Path | None = arg(None, help="camera JSON {cam_K, width, height, dist}; omitted: calibrated from the images")
    setup: str = arg("eye-in-hand", help="where the camera is mounted", choices=["eye-in-hand", "eye-to-hand"])
    skip_missing: bool = arg(False, help="drop images where the board is not found instead of failing")
    corner_noise_px: float = arg(0.0, help="add Gaussian noise (px) to detected corners (synthetic experiments)")
    seed: int = arg(0, help="seed for --corner-noise-px")


@dataclass(frozen=True)
class IntrinsicsConfig:
    images: Path = arg(help="folder of board images")
    board: Path = arg(help="board JSON")
    out: Path = arg(help="output CAMERA.json")


@dataclass(frozen=True)
class ExampleConfig:
    out: Path = arg(help="folder to write images/, poses.json, board.json, camera.json, truth.json")
    setup: str = arg("eye-in-hand", help="set-up to simulate", choices=["eye-in-hand", "eye-to-hand"])
    views: int = arg(15, help="number of views")
    seed: int = arg(0, help="random seed")
    hard: bool = arg(False, help="the benchmark's hard conditions: lens distortion, motion blur 2-6 px, board "
                     "towards the image corners, 2 wrong robot poses (listed in truth.json)")
    dist: tuple[float, ...] | None = arg(None, help="lens distortion k1 k2 p1 p2 [k3] to render with (default: "
                                          "none, or the --hard lens)", metavar="K")
    blur_px: float | None = arg(None, help="longest motion blur in px (default: none, or 6 with --hard)")
    bad_poses: int | None = arg(None, help="robot poses to perturb by 2-6 mm / 0.5-2 deg (default: 0, or 2 with "
                                "--hard)")


def main_handeye(config: HandEyeConfig) -> int:
    from rich.console import Console
    from rich.table import Table

    from partpose.data.io import write_json_atomic
    from partpose.robot.handeye import calibrate_from_files, pose_error

    res = calibrate_from_files(config.images, config.robot_poses, config.board, config.camera, config.setup,
                               config.skip_missing, config.corner_noise_px, config.seed)
    d = res.to_dict()
    write_json_atomic(config.out, d)
    con = Console()
    t = Table(title=f"hand-eye {res.setup}: {res.x_name} ({res.method}, {res.seconds:.1f} s)")
    for c in ("image", "corners", "reproj px", "loop px", "loop mm", "loop deg", "outlier"):
        t.add_column(c)
    for p in res.per_image:
        t.add_row(p["image"], str(p["n_corners"]), f"{p['reproj_rms_px']:.3f}", f"{p['loop_px']:.3f}",
                  f"{p['residual_mm']:.3f}", f"{p['residual_deg']:.4f}", "yes" if p["outlier"] else "")
    con.print(t)
    for s in res.skipped:
        con.print(f"skipped {s['image']}: {s['reason']}")
    for k, (X, _) in res.initial.items():
        mm, deg = pose_error(X, res.X)
        con.print(f"  {k:>10}: differs from the refined result by {mm:.3f} mm / {deg:.4f} deg")
    con.print(f"residual {res.residual_mm:.3f} mm / {res.residual_deg:.4f} deg, reprojection {res.reproj_rms_px:.3f} px"
              f" -> {config.out}")
    return 0


def main_intrinsics(config: IntrinsicsConfig) -> int:
    from partpose.data.io import read_image, write_json_atomic
    from partpose.errors import InputError
    from partpose.robot.board import BoardSpec, calibrate_intrinsics, detect_charuco
    from partpose.robot.handeye import IMAGE_SUFFIXES

    board = BoardSpec.from_json(config.board)
    if not config.images.is_dir():
        raise InputError(f"{config.images}: images folder not found")
    files = sorted(p for p in config.images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    dets, shape = [], None
    for f in files:
        im = read_image(f, flags="gray")
        shape = shape or im.shape
        dets.append(detect_charuco(im, board))
    if shape is None:
        raise InputError(f"{config.images}: no images")
    cam, rms = calibrate_intrinsics(dets, shape[1], shape[0])
    d = cam.to_dict()
    d["rms_px"] = rms
    write_json_atomic(config.out, d)
    print(f"fx={cam.fx:.2f} fy={cam.fy:.2f} cx={cam.cx:.2f} cy={cam.cy:.2f} dist={cam.dist.round(5).tolist()} "
          f"rms={rms:.3f} px -> {config.out}")
    return 0


def main_example(config: ExampleConfig) -> int:
    import dataclasses

    from partpose.errors import InputError
    from partpose.robot.synthetic import Conditions, make_set, write_set

    cond = Conditions.hard() if config.hard else Conditions()
    if config.dist is not None:
        if len(config.dist) not in (4, 5):
            raise InputError(f"--dist takes 4 or 5 numbers (k1 k2 p1 p2 [k3]), got {len(config.dist)}")
        cond = dataclasses.replace(cond, dist=tuple(config.dist))
    if config.blur_px is not None:
        cond = dataclasses.replace(cond, blur_px=(min(2.0, config.blur_px), config.blur_px))
    if config.bad_poses is not None:
        if not 0 <= config.bad_poses <= config.views - 3:
            raise InputError(f"--bad-poses must be in 0..{config.views - 3} for {config.views} views")
        cond = dataclasses.replace(cond, bad_poses=config.bad_poses)
    s = make_set(config.setup, config.views, seed=config.seed, conditions=cond)
    write_set(s, config.out)
    bad = f"; wrong robot poses: {', '.join(s.names[i] for i in s.bad_views)}" if s.bad_views else ""
    print(f"wrote {config.views} {config.setup} views to {config.out} (truth in truth.json{bad}); try:\n"
          f"  partpose calibrate handeye --images {config.out}/images --robot-poses {config.out}/poses.json "
          f"--board {config.out}/board.json --camera {config.out}/camera.json --setup {config.setup} "
          f"--out {config.out}/handeye.json")
    return 0


def add_subcommands(parser: argparse.ArgumentParser) -> None:
    add_subverbs(parser, (
        ("handeye", HandEyeConfig, main_handeye, "hand-eye calibration from ChArUco images and robot poses"),
        ("intrinsics", IntrinsicsConfig, main_intrinsics, "camera intrinsics from ChArUco images"),
        ("example", ExampleConfig, main_example, "write a synthetic calibration set with known answer"),
    ))
