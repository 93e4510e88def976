"""Robot-side client of ``partpose serve`` (plain ``requests``): send one image (+ depth) and the camera, get the
part poses and, when the server has a cell, the best grasp in the robot base frame.

    partpose serve --cell examples/cell.json &          # on the vision PC
    python examples/client.py examples/lmo_mini/test/000002/rgb/000003.png \\
        --camera examples/camera_lmo.json --depth examples/lmo_mini/test/000002/depth/000003.png

A 503 means the server is at capacity: wait ``Retry-After`` seconds and try again (bounded); any other 4xx is a
bad request and is not retried; its JSON ``detail`` says why.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import requests


def estimate(url: str, image: Path, camera: dict, depth: Path | None = None, base_from_gripper=None,
             retries: int = 5, timeout_s: float = 30.0, session: requests.Session | None = None) -> dict:
    """POST /v1/estimate; returns the JSON answer. Raises RuntimeError with the server's message on a 4xx/5xx."""
    s = session or requests.Session()
    ctype = "image/jpeg" if image.suffix.lower() in (".jpg", ".jpeg") else "image/png"
    data = {"camera": json.dumps(camera)}
    if base_from_gripper is not None:  # eye-in-hand: the robot pose when the image was taken (16 numbers, mm)
        data["base_from_gripper"] = json.dumps([float(x) for x in base_from_gripper])
    for attempt in range(retries + 1):
        files = {"image": (image.name, image.read_bytes(), ctype)}
        if depth is not None:
            files["depth"] = (depth.name, depth.read_bytes(), "image/png")
        r = s.post(url.rstrip("/") + "/v1/estimate", files=files, data=data, timeout=timeout_s)
        if r.status_code == 200:
            return r.json()
        if r.status_code == 503 and attempt < retries:
            time.sleep(float(r.headers.get("Retry-After", "1")))
            continue
        try:
            detail = r.json().get("detail", r.text)
        except ValueError:
            detail = r.text
        raise RuntimeError(f"HTTP {r.status_code}: {detail}")
    raise RuntimeError("server stayed busy")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("image", type=Path)
    ap.add_argument("--camera", type=Path, required=True, help="camera JSON (cam_K or fx/fy/cx/cy, width, height)")
    ap.add_argument("--depth", type=Path)
    ap.add_argument("--url", default="http://127.0.0.1:8080")
    a = ap.parse_args()
    health = requests.get(a.url.rstrip("/") + "/v1/health", timeout=5).json()
    print(f"server: {health['estimator']}, {health['objects']} parts, cell={health['cell']}")
    try:
        out = estimate(a.url, a.image, json.loads(a.camera.read_text()), a.depth)
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for p in out["poses"]:
        T = p["cam_from_obj"]
        print(f"obj {p['obj_id']:3d}  score {p['score']:.3f}  t_cam = ({T[3]:.1f}, {T[7]:.1f}, {T[11]:.1f}) mm")
    if out.get("grasps"):
        g = out["grasps"][0]
        B = g["base_from_gripper"]
        print(f"best grasp: part #{g['instance']} (obj {g['obj_id']}), gripper {g['gripper']}, "
              f"TCP at ({B[3]:.1f}, {B[7]:.1f}, {B[11]:.1f}) mm in the base frame")
    print("timing ms:", {k: round(v, 1) for k, v in out["timing_ms"].items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
