"""The twin draws a result (with and without a cell) without a browser: nodes for the camera, cloud, parts,
labels and grasps appear, and stale ones from the previous result are removed."""

import numpy as np
from serve_helpers import MINI, REPO, free_port

from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose
from partpose.serve.estimator import Detection
from partpose.serve.service import EstimateResult


def _result(n_parts, base_from_cam=None, grasps=None):
    cam = Camera.from_json(REPO / "examples" / "camera_lmo.json")
    rgb = np.full((480, 640, 3), 90, np.uint8)
    depth = np.full((480, 640), 1000.0, np.float32)
    dets = [Detection(oid, 0.9 - 0.1 * i, Pose(np.eye(3), [50.0 * i, 0, 1000.0]))
            for i, oid in enumerate([1, 5, 6][:n_parts])]
    return EstimateResult(dets, base_from_cam, grasps, {}, rgb, depth, cam)


def _names(twin):
    return {n.name for n in twin._nodes}


def test_twin_draws_and_replaces(mini_catalog):
    from partpose.viewer.twin import DigitalTwin

    twin = DigitalTwin(mini_catalog, cell=None, port=free_port(), min_interval_s=0.0)
    try:
        twin.update(_result(3))
        assert twin.wait_revision(1, 60) and twin.last_error is None, twin.last_error
        names = _names(twin)
        assert {"/camera", "/cloud", "/parts/0", "/parts/2", "/labels/1"} <= names
        twin.update(_result(1))
        assert twin.wait_revision(2, 60) and twin.last_error is None, twin.last_error
        assert "/parts/2" not in _names(twin) and "/parts/0" in _names(twin)
    finally:
        twin.close()


def test_twin_with_cell_draws_grasps(mini_catalog, tmp_path):
    from lmo_cell import write_lmo_cell

    from partpose.serve.cell import CellAdapter
    from partpose.viewer.twin import DigitalTwin

    cell = CellAdapter.from_json(write_lmo_cell(tmp_path / "cell.json", MINI / "models",
                                                REPO / "examples" / "camera_lmo.json",
                                                MINI / "test" / "000002" / "depth" / "000003.png"))
    twin = DigitalTwin(mini_catalog, cell=cell, port=free_port(), min_interval_s=0.0)
    try:
        bfc = cell.base_from_cam()
        res = _result(2, bfc)
        res.grasps = cell.plan(res.detections)
        assert res.grasps
        twin.update(res)
        assert twin.wait_revision(1, 60) and twin.last_error is None, twin.last_error
        assert {"/grasps/0", "/grasps/approach", "/parts/1"} <= _names(twin)
    finally:
        twin.close()
