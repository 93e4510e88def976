"""Warm latency of ``partpose serve`` (default estimator) on the bundled real RGB-D frame, and the server's memory.

Starts the service on loopback, POSTs the bundled LM-O frame (RGB + depth + camera) ``--requests`` times one after
another, and prints per request: wall latency, the estimate's own time, the confident poses; then the server's
peak RSS (VmHWM). The first request is the cold one (model caches, viewpoint models, compiled loops).

    .venv/bin/python benchmarks/bench_serve_depth.py [--requests 5] [--port 8093]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import requests

REPO = Path(__file__).resolve().parents[1]
SCENE = REPO / "examples" / "lmo_mini" / "test" / "000002"


def rss_mb(pid: int) -> tuple[float, float]:
    """(current, peak) resident memory of ``pid`` in MB (Linux /proc)."""
    st = {k: v for k, v in (ln.split(":", 1) for ln in Path(f"/proc/{pid}/status").read_text().splitlines())}
    return float(st["VmRSS"].split()[0]) / 1024, float(st["VmHWM"].split()[0]) / 1024


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=5)
    ap.add_argument("--port", type=int, default=8093)
    a = ap.parse_args()
    url = f"http://127.0.0.1:{a.port}"
    cmd = [sys.executable, "-m", "partpose.cli.main", "serve", "--port", str(a.port), "--no-twin"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.perf_counter()
        while True:
            try:
                requests.get(url + "/v1/health", timeout=2)
                break
            except requests.ConnectionError:
                if proc.poll() is not None or time.perf_counter() - t0 > 120:
                    print("server did not start", file=sys.stderr)
                    return 1
                time.sleep(0.3)
        print(f"server up in {time.perf_counter() - t0:.1f} s, RSS {rss_mb(proc.pid)[0]:.0f} MB; load "
              f"{os.getloadavg()[0]:.1f}")
        camera = (REPO / "examples" / "lmo_mini" / "camera.json").read_text()
        rgb, depth = (SCENE / "rgb" / "000003.png").read_bytes(), (SCENE / "depth" / "000003.png").read_bytes()
        walls = []
        for k in range(a.requests):
            t1 = time.perf_counter()
            r = requests.post(url + "/v1/estimate", files={"image": ("rgb.png", rgb, "image/png"),
                                                          "depth": ("depth.png", depth, "image/png")},
                              data={"camera": camera}, timeout=300)
            wall = time.perf_counter() - t1
            walls.append(wall)
            body = r.json()
            poses = body.get("poses", [])
            took = body.get("timing_ms", {})
            conf = [p.get("obj_id") for p in poses if p.get("score", 0) >= body.get("min_score", 0.0)]
            print(f"request {k}: HTTP {r.status_code}, {wall:.2f} s wall (server timings ms: "
                  f"{ {k: round(v) for k, v in took.items()} }), confident {conf}; server RSS "
                  f"{rss_mb(proc.pid)[0]:.0f} MB; load {os.getloadavg()[0]:.1f}", flush=True)
        cur, peak = rss_mb(proc.pid)
        warm = sorted(walls[1:])
        print(json.dumps({"cold_s": round(walls[0], 2), "warm_median_s": round(warm[len(warm) // 2], 2) if warm else None,
                          "rss_mb": round(cur), "peak_rss_mb": round(peak)}))
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
