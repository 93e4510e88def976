"""Object symmetries from BOP ``models_info.json``.

Follows bop_toolkit ``misc.get_symmetry_transformations``: discrete symmetries as given (4x4, mm),
continuous ones discretised so that a point at ``max_sym_disc_step * diameter`` from the axis moves by at
most that much per step; the discrete and continuous sets are combined by composition.
"""

from __future__ import annotations

import numpy as np

from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat


def symmetry_transforms(model_info: dict, max_sym_disc_step: float = 0.01) -> list[Pose]:
    """All ``obj_from_obj`` symmetry transforms of one object (identity first).

    ``model_info``: one entry of models_info.json (``diameter`` in mm, ``symmetries_discrete`` as lists of 16
    numbers row-major, ``symmetries_continuous`` as ``{"axis": [3], "offset": [3]}``).
    """
    discrete = [Pose.identity()]
    for sym in model_info.get("symmetries_discrete", []) or []:
        T = np.asarray(sym, dtype=np.float64).reshape(4, 4)
        discrete.append(Pose(T[:3, :3], T[:3, 3]))

    continuous = [Pose.identity()]
    syms_c = model_info.get("symmetries_continuous", []) or []
    if syms_c:
        diameter = float(model_info["diameter"])
        # Same step as bop_toolkit: the arc length at the model's rim is max_sym_disc_step * diameter.
        n_steps = int(np.ceil(np.pi / max_sym_disc_step))  # arc = (2*pi/n) * (d/2) <= step * d
        continuous = []
        for sym in syms_c:
            axis = np.asarray(sym["axis"], dtype=np.float64)
            axis = axis / np.linalg.norm(axis)
            offset = np.asarray(sym.get("offset", [0, 0, 0]), dtype=np.float64)
            for i in range(n_steps):
                R = axis_angle_to_rotmat(axis * (i * 2.0 * np.pi / n_steps))
                # Rotation about an axis through `offset`.
                continuous.append(Pose(R, offset - R @ offset))
        del diameter
    out = []
    for c in continuous:
        for d in discrete:
            out.append(c @ d)
    return out


def is_symmetric(model_info: dict) -> bool:
    """True when the object has any discrete or continuous symmetry (so ADD-S / adi applies)."""
    return bool(model_info.get("symmetries_discrete") or model_info.get("symmetries_continuous"))
