"""Shared fixtures of the registration tests: an asymmetric test part, a dict catalog, ADD via partpose.eval."""

import numpy as np
import trimesh

from partpose.data.catalog import ObjectModel, compute_model_info
from partpose.eval.pose_error import add


def l_part(obj_id: int = 1, rgb=None) -> ObjectModel:
    """An asymmetric L-shaped bracket with a boss (~90 mm), so that its pose is unique; ``rgb`` colours it."""
    a = trimesh.creation.box((80, 30, 20))
    b = trimesh.creation.box((20, 30, 60))
    b.apply_translation((30, 0, 20))
    c = trimesh.creation.cylinder(radius=8, height=20)
    c.apply_translation((-25, 0, 18))
    m = trimesh.util.concatenate([a, b, c])
    v = np.asarray(m.vertices, np.float32)
    colors = None if rgb is None else np.tile(np.array([rgb], np.uint8), (len(v), 1))
    return ObjectModel(obj_id, v, np.asarray(m.faces, np.int32), np.asarray(m.vertex_normals, np.float32),
                       colors=colors, info=compute_model_info(v))


class DictCatalog(dict):
    @property
    def obj_ids(self):
        return sorted(self)


def add_error(est, gt, pts) -> float:
    """ADD (mm) between two Poses on points ``pts`` (bop_toolkit ``add``)."""
    return float(add(est.R, est.t, gt.R, gt.t, np.asarray(pts, np.float64)))
