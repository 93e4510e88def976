"""``partpose serve`` as a process on 127.0.0.1, called by the robot-side example client."""

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import requests
from serve_helpers import MINI, REPO, free_port


def _client_module():
    spec = importlib.util.spec_from_file_location("partpose_example_client", REPO / "examples" / "client.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_serve_cli_and_example_client():
    port = free_port()
    cmd = [sys.executable, "-m", "partpose.cli.main", "serve", "--port", str(port), "--no-twin",
           "--estimator", str(REPO / "tests" / "serve" / "blob_estimator.py") + ":BlobEstimator",
           "--models", str(MINI / "models"), "--log-level", "warning", "--threads", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.time()
        while True:
            assert proc.poll() is None, proc.stdout.read()
            try:
                if requests.get(url + "/v1/health", timeout=1).json()["warm"]:
                    break
            except requests.RequestException:
                pass
            assert time.time() - t0 < 90, "server did not start"
            time.sleep(0.2)
        client = _client_module()
        cam = json.loads((REPO / "examples" / "camera_lmo.json").read_text())
        out = client.estimate(url, MINI / "test" / "000002" / "rgb" / "000003.png", cam,
                              MINI / "test" / "000002" / "depth" / "000003.png")
        assert out["poses"] and len(out["poses"][0]["cam_from_obj"]) == 16
        with pytest.raises(RuntimeError, match="HTTP 422"):
            client.estimate(url, MINI / "test" / "000002" / "rgb" / "000003.png", dict(cam, fx=float("nan")))
        assert requests.get(url + "/v1/health", timeout=5).json()["status"] == "ok"
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(20)
    assert proc.returncode == 0


def test_cli_rejects_bad_options(capsys):
    from partpose.cli.main import main

    assert main(["serve", "--workers", "0", "--no-twin"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
    assert main(["serve", "--estimator", "no.such.module:X", "--no-twin"]) == 2
    assert "not found" in capsys.readouterr().err


def test_cli_timeout_defaults_per_estimator_and_min_score():
    """Registration takes ~24 s a frame: auto and rgbd-* get 90 s, the others 20 s; --timeout-s and --min-score
    reach the app and the service."""
    from serve_helpers import MINI

    from partpose.cli.serve import Config, build

    blob = str(REPO / "tests" / "serve" / "blob_estimator.py") + ":BlobEstimator"
    for spec, expect in (("auto", 90.0), ("rgbd-registration", 90.0), ("rgb-dense", 20.0), (blob, 20.0)):
        app, svc, _ = build(Config(estimator=spec, models=MINI / "models", twin=False))
        assert app.state.settings.timeout_s == expect and svc.min_score is None
    app, svc, _ = build(Config(estimator=blob, models=MINI / "models", twin=False, timeout_s=5.0, min_score=0.3))
    assert app.state.settings.timeout_s == 5.0 and svc.min_score == 0.3
