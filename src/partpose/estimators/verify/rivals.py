"""Rival hypotheses: two distinct poses of one part cannot both be right, so a pose is only as confident as it is
unrivalled.

- ``pose_distance_mm``: when two poses are distinct (BOP's MSSD, symmetry-aware);
- ``rivalled``: the rule that lowers a group's best by its best distinct rival -- ``product`` (P(best right and
  rival wrong), ``p (1 - r)``, the verifier's first rule) or ``exclusive`` (the same, conditioned on the one event
  that cannot happen, both right: ``p (1 - r) / (1 - p r)``). With saturated confidences the product refuses
  nearly every pose that has any plausible rival (0.99 with a 0.97 rival: 0.03); the exclusive rule keeps a pose
  that is clearly better (0.75) and refuses a tie (0.9 vs 0.9: 0.47);
- ``half_turn_rivals``: the near-symmetric flips of a pose -- the pose turned by 180 degrees about each model axis
  through the part's centre (``geometry.pose.half_turns_about``), the usual contour-alike twins of elongated, flat
  and near-symmetric parts (a bottle seen from above, a plate, a box with a small boss). Verified unrefined: a flip
  that fits the image and depth as well as the pose means the image cannot tell them apart, and the confidence drops.
"""

from __future__ import annotations

import numpy as np

from partpose.geometry.pose import half_turns_about

RIVAL_RULES = ("product", "exclusive")


def pose_distance_mm(a, b, pts: np.ndarray, syms) -> float:
    """Symmetry-aware maximum surface distance between two poses of one part (BOP's MSSD with ``b`` as the
    reference), mm. ``pts`` (N, 3) mm object points, ``syms``: symmetry transforms (``ObjectModel.symmetries``)."""
    pa = pts @ a.R.T + a.t
    best = np.inf
    for S in syms:
        pb = pts @ (b.R @ S.R).T + (b.R @ S.t + b.t)
        best = min(best, float(np.sqrt(((pa - pb) ** 2).sum(1)).max()))
    return best


def rivalled(conf: float, rival: float, rule: str = "product") -> float:
    """``conf`` (P(right) of the best pose) lowered by the confidence ``rival`` of a distinct pose of the same part
    (``RIVAL_RULES``, module docstring); ``rival`` 0 leaves it unchanged."""
    if rule == "product":
        return conf * (1.0 - rival)
    if rule == "exclusive":
        return conf * (1.0 - rival) / max(1.0 - conf * rival, 1e-12)
    raise ValueError(f"rival rule must be one of {RIVAL_RULES}, got {rule!r}")


def add_s_mm(a, b, pts: np.ndarray) -> float:
    """ADD-S between two poses of one part: mean distance from each point of ``b`` to the nearest of ``a``, mm
    (``pts`` (N, 3) mm object points): the error measure of symmetric parts."""
    from scipy.spatial import cKDTree

    return float(cKDTree(a.apply(pts)).query(b.apply(pts))[0].mean())


def best_distinct(pose, group, pts: np.ndarray, syms, tol_mm: float, same_add_s_mm: float | None = None) -> float:
    """The highest confidence among ``group`` [(pose, conf)] farther than ``tol_mm`` (``pose_distance_mm``) from
    ``pose`` -- and, with ``same_add_s_mm`` (symmetric parts), farther than that by ADD-S (``add_s_mm``): a turn
    that ADD-S counts as the same answer (the egg box's half-turns, 0.03 d) is no rival; 0 without one."""
    return max((c for p, c in group if pose_distance_mm(p, pose, pts, syms) > tol_mm
                and (same_add_s_mm is None or add_s_mm(p, pose, pts) > same_add_s_mm)), default=0.0)


def half_turn_rivals(score, vm, pose) -> list:
    """[(flipped pose, confidence)] of ``pose``'s three half-turns about the model axes through ``vm.centre``
    (object frame, mm); ``score(pose) -> confidence`` (0 for a refused pose)."""
    return [(q, float(score(q))) for q in half_turns_about(pose, vm.centre)]
