"""Load benchmark of ``partpose serve`` on loopback: N concurrent clients POST the LM-O image for D seconds.

Prints throughput, p50/p99 latency of the 200s, the count of every status, and the server's RSS over time.
Fails (exit 1) on any 5xx other than 503, on a connection error, or when the server's memory keeps growing
(RSS of the last quarter more than --max-growth-mb above the RSS after the first quarter).

    .venv/bin/python benchmarks/bench_serve.py                       # 8 clients, 30 s, rgb-dense preset
    .venv/bin/python benchmarks/bench_serve.py --estimator rgb-keypoint  # any preset (partpose predict --help)
    .venv/bin/python benchmarks/bench_serve.py --estimator tests/serve/blob_estimator.py:BlobEstimator
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import requests

REPO = Path(__file__).resolve().parents[1]
MINI = REPO / "examples" / "lmo_mini"
LMO_RGB = REPO.parent / "shared" / "data" / "lmo" / "test" / "000002" / "rgb" / "000003.png"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def pct(x, k) -> float:
    return float(np.percentile(x, k)) if len(x) else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--estimator", default="rgb-dense", help="preset, 'auto' (rgbd-registration for --depth "
                    "requests, else rgb-dense) or MODULE:FACTORY")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--queue", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2, help="torch threads in the server")
    ap.add_argument("--depth", action="store_true", help="send the depth PNG too")
    ap.add_argument("--twin", action="store_true", help="run the digital twin too")
    ap.add_argument("--max-growth-mb", type=float, default=50.0)
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    a = ap.parse_args()

    image = (LMO_RGB if LMO_RGB.exists() else MINI / "test" / "000002" / "rgb" / "000003.png").read_bytes()
    depth = (MINI / "test" / "000002" / "depth" / "000003.png").read_bytes() if a.depth else None
    camera = (REPO / "examples" / "camera_lmo.json").read_text()
    port = free_port()
    cmd = [sys.executable, "-m", "partpose.cli.main", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--estimator", a.estimator, "--workers", str(a.workers), "--queue", str(a.queue),
           "--threads", str(a.threads), "--log-level", "warning", "--models", str(MINI / "models")]
    cmd += ["--twin-port", str(free_port())] if a.twin else ["--no-twin"]
    env = dict(os.environ, OMP_NUM_THREADS=str(a.threads))
    proc = subprocess.Popen(cmd, cwd=REPO, env=env)
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.time()
        while True:
            if proc.poll() is not None:
                print(f"server exited with {proc.returncode}", file=sys.stderr)
                return 1
            try:
                h = requests.get(url + "/v1/health", timeout=2).json()
                if h.get("warm"):
                    break
            except requests.RequestException:
                pass
            if time.time() - t0 > 180:
                print("server did not become ready in 180 s", file=sys.stderr)
                return 1
            time.sleep(0.3)
        print(f"server ready in {time.time() - t0:.1f} s: estimator={h['estimator']}, workers={h['workers']}, "
              f"capacity={h['capacity']}; {a.clients} clients x {a.duration:g} s, depth={a.depth}, twin={a.twin}")

        lock = threading.Lock()
        records: list[tuple[float, int, float]] = []  # (t_end, status, latency s)
        errors: list[str] = []
        stop_at = time.time() + a.duration
        rss: list[tuple[float, float]] = []

        def client(i: int) -> None:
            s = requests.Session()
            files = {"image": ("rgb.png", image, "image/png")}
            if depth is not None:
                files["depth"] = ("depth.png", depth, "image/png")
            while time.time() < stop_at:
                t = time.perf_counter()
                try:
                    r = s.post(url + "/v1/estimate", files=files, data={"camera": camera}, timeout=60)
                    st = r.status_code
                    if st == 503:  # back off as a robot client would (Retry-After is 1 s; use a short jitter)
                        time.sleep(0.05 + 0.05 * (i % 4))
                except requests.RequestException as e:
                    st = -1
                    with lock:
                        errors.append(f"{type(e).__name__}: {e}")
                with lock:
                    records.append((time.time(), st, time.perf_counter() - t))

        def sampler() -> None:
            while time.time() < stop_at + 0.5:
                rss.append((time.time(), rss_mb(proc.pid)))
                time.sleep(1.0)

        t_start = time.time()
        threads = [threading.Thread(target=client, args=(i,)) for i in range(a.clients)]
        threads.append(threading.Thread(target=sampler))
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.time() - t_start

        st = np.array([r[1] for r in records])
        lat = np.array([r[2] for r in records]) * 1000
        ok = st == 200
        counts = {int(k): int(v) for k, v in zip(*np.unique(st, return_counts=True), strict=True)}
        bad5xx = {k: v for k, v in counts.items() if k >= 500 and k != 503}
        r_mb = np.array([m for _, m in rss])
        q = max(1, len(r_mb) // 4)
        growth = float(np.median(r_mb[-q:]) - np.median(r_mb[q - 1: 2 * q])) if len(r_mb) >= 4 else 0.0
        fig = {
            "clients": a.clients, "duration_s": round(wall, 1), "estimator": h["estimator"],
            "requests": int(len(st)), "status_counts": counts,
            "throughput_ok_per_s": round(float(ok.sum()) / wall, 2),
            "throughput_all_per_s": round(len(st) / wall, 2),
            "latency_ok_ms": {"p50": round(pct(lat[ok], 50), 1), "p99": round(pct(lat[ok], 99), 1),
                              "max": round(float(lat[ok].max()) if ok.any() else float("nan"), 1)},
            "latency_503_ms": {"p50": round(pct(lat[st == 503], 50), 1), "p99": round(pct(lat[st == 503], 99), 1)},
            "rss_mb": {"start": round(float(r_mb[0]), 1), "after_first_quarter": round(float(np.median(r_mb[q - 1: 2 * q])), 1),
                       "end": round(float(r_mb[-1]), 1), "max": round(float(r_mb.max()), 1),
                       "growth_last_vs_second_quarter": round(growth, 1)},
            "connection_errors": len(errors),
        }
        print(json.dumps(fig, indent=1))
        health = requests.get(url + "/v1/health", timeout=5).json()
        print("server counters:", health["responses"], "in_flight after:", health["in_flight"])
        if a.json:
            a.json.write_text(json.dumps(fig, indent=1))
        failed = []
        if bad5xx:
            failed.append(f"5xx other than 503: {bad5xx}")
        if errors:
            failed.append(f"{len(errors)} connection errors, e.g. {errors[0]}")
        if growth > a.max_growth_mb:
            failed.append(f"server RSS grew by {growth:.1f} MB")
        if not ok.any():
            failed.append("no request succeeded")
        print("RESULT:", "FAIL: " + "; ".join(failed) if failed else "PASS (no 5xx but 503, no memory growth)")
        return 1 if failed else 0
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()


if __name__ == "__main__":
    sys.exit(main())
