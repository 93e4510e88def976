"""Two-process ROS 2 test plumbing: a random ROS_DOMAIN_ID, localhost-only discovery, the ``partpose ros2`` node
and the plain-rclpy camera (``rclpy_client.py``) as subprocesses with bounded run times."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
MINI = REPO / "examples" / "lmo_mini"
SCENE = MINI / "test" / "000002"
CLIENT = Path(__file__).resolve().parent / "rclpy_client.py"


def ros_env(tmp_path: Path, shm: bool = False) -> dict:
    """The environment of both processes; ``shm``: Fast DDS shared-memory transport (examples/fastdds_shm.xml)
    instead of the wheels' default UDP loopback."""
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(random.SystemRandom().randint(1, 101)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               ROS_LOG_DIR=str(tmp_path / "roslog"), RCUTILS_COLORIZED_OUTPUT="0", PYTHONUNBUFFERED="1",
               PYTHONPATH=os.pathsep.join([str(REPO / "src"), env.get("PYTHONPATH", "")]))
    env.pop("ROS_LOCALHOST_ONLY", None)
    env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
    if shm:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(REPO / "examples" / "fastdds_shm.xml")
    return env


def start_node(env: dict, log: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "partpose.cli.main", "ros2", *args], cwd=REPO, env=env,
                            stdout=log.open("w"), stderr=subprocess.STDOUT)


def _client_cmd(out: Path, *args: str, im_id: int = 3) -> list[str]:
    return [sys.executable, str(CLIENT), "--rgb", str(SCENE / "rgb" / f"{im_id:06d}.png"),
            "--depth", str(SCENE / "depth" / f"{im_id:06d}.png"), "--camera", str(MINI / "camera.json"),
            "--out", str(out), *args]


def start_client(env: dict, out: Path, *args: str) -> subprocess.Popen:
    """The camera in the background (the test ends it)."""
    return subprocess.Popen(_client_cmd(out, *args), cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


def wait_for_line(log: Path, text: str, timeout: float = 60.0) -> float:
    """Seconds until ``text`` appears in ``log``; AssertionError after ``timeout``."""
    t = time.time()
    while time.time() - t < timeout:
        if log.exists() and text in log.read_text():
            return time.time() - t
        time.sleep(0.05)
    raise AssertionError(f"{text!r} not in {log} within {timeout:g} s:\n{log.read_text() if log.exists() else ''}")


def run_client(env: dict, out: Path, *args: str, im_id: int = 3, timeout: float = 400.0) -> tuple[int, dict]:
    cmd = _client_cmd(out, *args, im_id=im_id)
    p = subprocess.run(cmd, cwd=REPO, env=env, timeout=timeout, capture_output=True, text=True)
    doc = json.loads(out.read_text()) if out.exists() else {}
    return p.returncode, doc | {"_stderr": p.stderr[-3000:]}


def stop_node(proc: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 20.0) -> tuple[int, float]:
    """Send ``sig``; (exit code, seconds to exit). Kills the node if it does not exit within ``timeout``."""
    t = time.time()
    proc.send_signal(sig)
    try:
        rc = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = proc.wait()
    return rc, time.time() - t
