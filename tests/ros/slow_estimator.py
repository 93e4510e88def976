"""Test estimators for the node's shutdown: CPU-bound numpy work (the GIL released and taken back many times a
second, as in a real estimate) for a long time, in loading (``SlowLoad``) or in ``estimate`` (``SlowEstimate``).
Each prints a line when its slow part starts, so a test knows when to send the signal."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "serve"))
from blob_estimator import BlobEstimator  # noqa: E402

BUSY_S = 60.0  # far longer than the shutdown the tests allow (5 s)


def _busy(what: str) -> None:
    print(f"slow_estimator: {what} started", flush=True)
    a = np.random.default_rng(0).standard_normal((200, 200))
    t = time.monotonic()
    while time.monotonic() - t < BUSY_S:
        a = np.tanh(a @ a.T / 200.0)


class SlowEstimate(BlobEstimator):
    name = "slow-estimate-test"

    def estimate(self, observation, catalog, detections=None):
        _busy("estimate")
        return super().estimate(observation, catalog, detections)


class SlowLoad(BlobEstimator):
    name = "slow-load-test"

    def __init__(self, catalog=None):
        super().__init__(catalog)
        _busy("loading")
