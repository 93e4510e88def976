"""``partpose serve --cell examples/lmo_mini/cell.json``: the twin shows the bundled frame's parts, the fitted
table and the grasps planned for the confident parts."""

import numpy as np
from serve_helpers import MINI, free_port

from partpose.data.bop import BopDataset
from partpose.serve.cell import CellAdapter
from partpose.serve.estimator import Detection
from partpose.serve.service import EstimateResult


def test_twin_with_the_lmo_cell_draws_table_parts_and_grasps(mini_catalog):
    from partpose.viewer.twin import DigitalTwin

    cell = CellAdapter.from_json(MINI / "cell.json")
    assert [ob.name for ob in cell.obstacles] == ["table"]
    dets = [Detection(g.obj_id, 0.9, g.cam_from_obj, confident=g.obj_id != 1) for g in BopDataset(MINI, "test").gt(2, 3)]
    grasps, why = cell.plan_with_reasons(dets, min_score=0.5)
    assert len({g["obj_id"] for g in grasps}) >= 4 and all(g["obj_id"] != 1 for g in grasps)
    assert "not confident" in why[[d.obj_id for d in dets].index(1)]
    cam = cell.cell.camera
    res = EstimateResult(dets, cell.base_from_cam(), grasps, {}, np.full((480, 640, 3), 90, np.uint8),
                         np.full((480, 640), 1000.0, np.float32), cam)
    twin = DigitalTwin(mini_catalog, cell=cell, port=free_port(), min_interval_s=0.0)
    try:
        twin.update(res)
        assert twin.wait_revision(1, 60) and twin.last_error is None, twin.last_error
        names = {n.name for n in twin._nodes}
        assert {"/grasps/0", "/grasps/approach", "/parts/7", "/camera"} <= names
    finally:
        twin.close()
