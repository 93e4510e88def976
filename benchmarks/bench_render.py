"""Renderer throughput on LM-O: RGB+depth+masks and depth-only at 640x480, GT poses of a few test images.

Usage: .venv/bin/python benchmarks/bench_render.py [--root ../shared/data/lmo] [--images 5] [--frames 60]
Falls back to a synthetic scene (8 spheres, ~60k faces) when the LM-O folder is missing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from partpose.data.catalog import Catalog, ObjectModel  # noqa: E402
from partpose.geometry.camera import Camera  # noqa: E402
from partpose.geometry.pose import Pose  # noqa: E402
from partpose.render import Renderer  # noqa: E402


def lmo_scenes(root: Path, n_images: int, renderer: Renderer):
    from partpose.data.bop import BopDataset

    ds = BopDataset(root)
    cat = Catalog.from_dir(root / "models")
    t = time.perf_counter()
    for oid in cat.obj_ids:
        renderer.add_model(cat[oid])
    faces = sum(len(cat[o].faces) for o in cat.obj_ids)
    print(f"loaded+uploaded {len(cat)} LM-O models ({faces} faces) in {time.perf_counter() - t:.1f} s")
    scenes = []
    for scene in ds.scene_ids():
        for im in ds.image_ids(scene):
            gts = ds.gt(scene, im)
            if gts:
                scenes.append(([(g.obj_id, g.cam_from_obj) for g in gts], ds.camera(scene, im)))
            if len(scenes) >= n_images:
                return scenes
    return scenes


def synthetic_scenes(renderer: Renderer):
    import trimesh

    for k in range(8):
        s = trimesh.creation.icosphere(subdivisions=4, radius=40.0 + 5 * k)  # 5120 faces each
        c = np.tile(np.uint8([60 + 20 * k, 120, 200 - 20 * k]), (len(s.vertices), 1))
        renderer.add_model(ObjectModel(k + 1, s.vertices.astype(np.float32), s.faces.astype(np.int32),
                                       s.vertex_normals.astype(np.float32), c, info={"diameter": 80.0 + 10 * k}))
    cam = Camera(np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]]), 640, 480)
    inst = [(k + 1, Pose(np.eye(3), [(k % 4 - 1.5) * 110, (k // 4 - 0.5) * 120, 900.0 + 20 * k])) for k in range(8)]
    return [(inst, cam)]


def bench(fn, scenes, frames: int) -> float:
    for inst, cam in scenes[:2]:  # warm-up (shader compile, FBO creation)
        fn(inst, cam)
    t = time.perf_counter()
    for i in range(frames):
        inst, cam = scenes[i % len(scenes)]
        fn(inst, cam)
    return frames / (time.perf_counter() - t)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=REPO.parent / "shared" / "data" / "lmo")
    ap.add_argument("--images", type=int, default=5)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--synthetic", action="store_true", help="use the synthetic sphere scene even if LM-O exists")
    a = ap.parse_args()
    r = Renderer(640, 480)
    if (a.root / "models").is_dir() and not a.synthetic:
        scenes = lmo_scenes(a.root, a.images, r)
        what = f"LM-O, {len(scenes)} test images, {np.mean([len(s[0]) for s in scenes]):.1f} instances/image"
    else:
        if not a.synthetic:
            print(f"{a.root}/models not found: using a synthetic scene of 8 spheres instead")
        scenes = synthetic_scenes(r)
        what = "synthetic, 8 spheres, 40960 faces"
    r.render_depth(*scenes[0])  # creates the GL context
    print(f"GL renderer: {r.gl_info()['GL_RENDERER']}; scene: {what}; 640x480; {a.frames} frames each")
    tests = {
        "rgb+depth+masks (visib+amodal)": lambda i, c: r.render(i, c, rgb=True, depth=True, masks=True),
        "rgb+depth+inst (no amodal)": lambda i, c: r.render(i, c, rgb=True, depth=True, masks=False),
        "depth+masks (no rgb)": lambda i, c: r.render(i, c, rgb=False, depth=True, masks=True),
        "render_depth (depth only)": lambda i, c: r.render_depth(i, c),
    }
    for name, fn in tests.items():
        fps = bench(fn, scenes, a.frames)
        print(f"{name:34s} {fps:7.1f} fps  ({1000 / fps:6.1f} ms/frame)")
    r.release()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
