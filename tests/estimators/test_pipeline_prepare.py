"""``Pipeline.prepare``: the model-side work of every stage done before the first frame (a service's start)."""

from pathlib import Path

import numpy as np

from partpose.data.bop import BopDataset
from partpose.data.catalog import Catalog
from partpose.estimators.base import Observation
from partpose.estimators.presets import make_pipeline

MINI = Path(__file__).resolve().parents[2] / "examples" / "lmo_mini"


def test_prepare_loads_every_part_then_the_first_frame_gives_the_same_poses():
    cat = Catalog.from_dir(MINI / "models").subset([5, 9])
    ds = BopDataset(MINI, "test")
    obs = Observation(ds.rgb(2, 3), ds.camera(2, 3), ds.depth(2, 3))
    pipe = make_pipeline("rgbd-registration+refine", cat)
    assert pipe.prepare(cat) > 0
    reg = pipe.coarse.get()
    assert sorted(reg.maskfree._ppf) == [5, 9] and sorted(reg.models._data) == [5, 9]
    assert sorted(k[0] for k in pipe.refiners[0].views._models) == [5, 9]
    assert sorted(k[0] for k in pipe.verifier._rival_pts) == [5, 9]
    prepared = pipe.estimate(obs, cat)
    fresh = make_pipeline("rgbd-registration+refine", cat).estimate(obs, cat)
    assert len(prepared) == len(fresh) == 2
    for a, b in zip(prepared.poses, fresh.poses):
        assert np.allclose(a.matrix, b.matrix, atol=1e-9)
    assert np.allclose(prepared.scores, fresh.scores, atol=1e-12)
    # the can (5) and the driller (9) are found and confident on the real frame
    assert all(e["confident"] for e in prepared.extras)
