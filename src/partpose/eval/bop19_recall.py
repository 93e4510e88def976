"""BOP19 matching and recalls: bop_toolkit's greedy pose matching, recall over targets, the ADD-S AUC (VOCap).

Inputs are per-target error arrays (``bop19_errors``): ``errors[name]`` (E, G) or (E, G, k), estimates sorted by
decreasing score, ``inf`` where not computed.
"""

from __future__ import annotations

import numpy as np

AUC_MAX_MM = 100.0


def match_poses(errors, thresholds, gt_valid) -> np.ndarray:
    """bop_toolkit ``match_poses`` for estimates already sorted by decreasing score.

    ``errors``: (E, G, k) error elements of each estimate w.r.t. each GT; ``thresholds``: (k,). An estimate is
    matched to the unmatched valid GT whose error elements are all the lowest so far and below the thresholds.
    Returns (G,) the index of the matched estimate for each GT, -1 where none.
    """
    errors = np.asarray(errors, dtype=np.float64)
    if errors.ndim == 2:
        errors = errors[..., None]
    n_est, n_gt, k = errors.shape
    ths = np.asarray(thresholds, dtype=np.float64).reshape(k)
    matched = np.full(n_gt, -1, dtype=np.int64)
    valid = np.asarray(gt_valid, dtype=bool).reshape(n_gt)
    if k == 1:  # same result, vectorised over the GTs: the first GT with the lowest error below the threshold
        for i in range(n_est):
            e = np.where(valid & (matched < 0) & (errors[i, :, 0] < ths[0]), errors[i, :, 0], np.inf)
            if n_gt and np.isfinite(e).any():
                matched[int(np.argmin(e))] = i
        return matched
    for i in range(n_est):
        best_gt, best = -1, ths
        for g in range(n_gt):
            if not valid[g] or matched[g] >= 0:
                continue
            e = errors[i, g]
            if np.all(e < best):
                best_gt, best = g, e
        if best_gt >= 0:
            matched[best_gt] = i
    return matched


def vocap(dists, max_dist: float = AUC_MAX_MM) -> float:
    """Area under the accuracy-threshold curve as in PoseCNN / YCB-Video (``VOCap``), thresholds 0..max_dist.

    ``dists``: one error per target (mm), inf for a miss. Returns a value in [0, 1].
    """
    d = np.sort(np.asarray(dists, dtype=np.float64))
    n = len(d)
    if n == 0:
        return 0.0
    d[d > max_dist] = np.inf
    acc = np.cumsum(np.ones(n)) / n
    keep = np.isfinite(d)
    if not keep.any():
        return 0.0
    rec, prec = d[keep], acc[keep]
    mrec = np.concatenate(([0.0], rec, [max_dist]))
    mpre = np.concatenate(([0.0], prec, [prec[-1]]))
    for i in range(1, len(mpre)):
        mpre[i] = max(mpre[i], mpre[i - 1])
    i = np.nonzero(mrec[1:] != mrec[:-1])[0] + 1
    return float(np.sum((mrec[i] - mrec[i - 1]) * mpre[i]) / max_dist)


class Matcher:
    """Runs bop_toolkit matching over all groups for one normalised error and threshold(s)."""

    def __init__(self, groups, models):
        self.groups = groups
        self.models = models
        self.valid_idx = [np.nonzero(g.gt_valid)[0].tolist() for g in groups]
        self.obj = np.array([g.obj_id for g in groups for j in range(len(g.gt_ids)) if g.gt_valid[j]], dtype=int)

    def run(self, errfn, ths, subset=None):
        """-> (matched est index per valid GT (N,), -1 = miss, mask (N,) of GTs in ``subset``)."""
        out, mask = [], []
        ths = np.asarray(ths, dtype=np.float64).reshape(-1)
        single_pos, single_err = [], []  # one estimate, one GT (the common case): compared at once below
        for g, vidx in zip(self.groups, self.valid_idx):
            if not len(vidx):
                continue
            inside = subset is None or subset(g)
            mask += [inside] * len(vidx)
            if not (len(g.ests) and inside):
                out += [-1] * len(vidx)
                continue
            e = errfn(g)
            if e.shape[:2] == (1, 1):
                single_pos.append(len(out))
                single_err.append(e.reshape(-1))
                out.append(-1)
                continue
            m = match_poses(e, ths, g.gt_valid)
            out += [int(m[j]) for j in vidx]
        out = np.array(out, dtype=int)
        if single_pos:  # matched (index 0) when every error element is below its threshold
            hit = np.all(np.stack(single_err) < ths, axis=1)
            out[np.asarray(single_pos)[hit]] = 0
        return out, np.array(mask, dtype=bool)

    def recalls(self, errfn, ths, subset=None):
        """-> (total recall or None, {obj_id: recall or None})."""
        m, mask = self.run(errfn, ths, subset)
        hit = m >= 0
        tot = float(hit[mask].mean()) if mask.any() else None
        per = {}
        for o in sorted(set(self.obj.tolist())):
            sel = mask & (self.obj == o)
            per[o] = float(hit[sel].mean()) if sel.any() else None
        return tot, per


def mean_or_none(xs):
    """Mean of the values that are not None; None when there are none."""
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def matched_errors(groups, matched, errfn) -> np.ndarray:
    """(N,) error of the estimate matched to each valid GT (``matched`` from ``Matcher.run``), inf for a miss."""
    out, k = [], 0
    for g in groups:
        e = errfn(g) if len(g.ests) else None
        for j in range(len(g.gt_ids)):
            if not g.gt_valid[j]:
                continue
            i = matched[k]
            out.append(float(e[i, j]) if i >= 0 else np.inf)
            k += 1
    return np.array(out, dtype=np.float64)

