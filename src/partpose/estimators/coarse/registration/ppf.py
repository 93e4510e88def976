"""Point-pair-feature (PPF) voting (Drost, Ulrich, Navab and Ilic, "Model Globally, Match Locally: Efficient and
Robust 3D Object Recognition") -- the mask-free hypothesis generator of the registration estimator: every oriented model point pair ``(m1, m2)`` is hashed by ``F = (|d|, angle(n1, d), angle(n2, d),
angle(n1, n2))``; scene reference points pair up with their neighbours, look up the model pairs with the same
quantised ``F`` and vote for (model reference point, rotation ``alpha`` about the reference normal). Each scene
reference's vote peak is a pose ``T_s^-1 Rx(alpha) T_m``. Numpy only (vectorised, chunked), mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.data.cache import cache_paths, load_npz, save_npz
from partpose.estimators.coarse.registration.points import cloud
from partpose.geometry.pose import Pose


@dataclass(frozen=True)
class PpfConfig:
    """Quantisation and voting."""

    dist_step_frac_d: float = 0.05  # distance bin = this fraction of the diameter
    angle_bins: int = 15  # bins for the three angles in [0, pi] (12 degrees)
    alpha_bins: int = 30  # bins for the rotation about the reference normal (12 degrees)
    model_voxel_frac_d: float = 0.04  # model (and scene) sampling = this fraction of the diameter
    ref_step: int = 4  # every n-th scene point is a reference point
    max_dist_frac_d: float = 1.0  # pairs up to this fraction of the diameter
    chunk: int = 64  # scene references voted at once (memory)


def _align_to_x(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (N, 3, 3) taking each normal ``n`` to +x, and translations putting ``p`` at the origin."""
    x = np.array([1.0, 0.0, 0.0])
    axis = np.cross(n, x)
    s = np.linalg.norm(axis, axis=1)
    c = n @ x
    k = np.where(s[:, None] > 1e-9, axis / np.maximum(s, 1e-12)[:, None], np.array([0.0, 0.0, 1.0]))
    ang = np.arctan2(s, c)
    K = np.zeros((len(n), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    R = np.eye(3) + np.sin(ang)[:, None, None] * K + (1 - np.cos(ang))[:, None, None] * (K @ K)
    t = -np.einsum("nij,nj->ni", R, p)
    return R, t


def _features(p1, n1, p2, n2, d_step, a_bins):
    d = p2 - p1
    dn = np.linalg.norm(d, axis=1)
    du = d / np.maximum(dn, 1e-9)[:, None]

    def q(a):
        return np.minimum((np.arccos(np.clip(a, -1, 1)) / np.pi * a_bins).astype(np.int64), a_bins - 1)

    f1 = q(np.einsum("ij,ij->i", n1, du))
    f2 = q(np.einsum("ij,ij->i", n2, du))
    f3 = q(np.einsum("ij,ij->i", n1, n2))
    fd = (dn / d_step).astype(np.int64)
    return ((fd * a_bins + f1) * a_bins + f2) * a_bins + f3, dn


def _alpha(R, t, p2):
    """Angle about +x that brings the aligned partner point into the x-y half-plane y > 0."""
    u = np.einsum("nij,nj->ni", R, p2) + t
    return np.arctan2(-u[:, 2], u[:, 1])


class PpfModel:
    """The hashed pair table of one CAD model (points/normals in the object frame, mm)."""

    #: the arrays that make a table (``arrays`` / ``from_arrays``: the on-disk cache of ``maskfree.ppf_model``)
    ARRAYS = ("points", "normals", "R", "t", "keys", "ref", "alpha", "table_start")

    def __init__(self, points: np.ndarray, normals: np.ndarray, diameter: float, config: PpfConfig = PpfConfig(),
                 _arrays: dict | None = None):
        self.config = config
        self.diameter = float(diameter)
        self.d_step = config.dist_step_frac_d * self.diameter
        if _arrays is not None:
            for k in self.ARRAYS:
                setattr(self, k, _arrays[k])
            return
        self.points = np.asarray(points, np.float64)
        self.normals = np.asarray(normals, np.float64)
        n = len(self.points)
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        i, j = i.ravel(), j.ravel()
        keep = i != j
        i, j = i[keep], j[keep]
        key, dn = _features(self.points[i], self.normals[i], self.points[j], self.normals[j], self.d_step,
                            config.angle_bins)
        ok = dn <= config.max_dist_frac_d * self.diameter
        i, j, key = i[ok], j[ok], key[ok]
        self.R, self.t = _align_to_x(self.points, self.normals)
        alpha = _alpha(self.R[i], self.t[i], self.points[j])
        order = np.argsort(key, kind="stable")
        self.keys = key[order]
        self.ref = i[order].astype(np.int32)
        self.alpha = alpha[order]
        # dense key -> [start, end) of its pairs: O(1) look-ups in the compiled voting loop
        n_keys = int(self.keys[-1]) + 1 if len(self.keys) else 1
        self.table_start = np.searchsorted(self.keys, np.arange(n_keys + 1)).astype(np.int64)

    def vote_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The table as the voting loop reads it (``ppf_kernels.vote``), made once: per pair its reference's first
        accumulator cell (``ref`` x ``alpha_bins``, int64) and its angle in alpha bins (float64)."""
        if getattr(self, "_vote", None) is None:
            ab = self.config.alpha_bins
            self._vote = (self.ref.astype(np.int64) * ab, np.asarray(self.alpha, np.float64) * (ab / (2 * np.pi)))
        return self._vote

    def arrays(self) -> dict[str, np.ndarray]:
        """The table as named arrays (``ARRAYS``)."""
        return {k: getattr(self, k) for k in self.ARRAYS}

    @classmethod
    def from_arrays(cls, arrays: dict, diameter: float, config: PpfConfig = PpfConfig()) -> PpfModel:
        """The table ``arrays()`` returned, checked for consistency (a damaged cache raises ``ValueError``)."""
        a = {k: np.asarray(arrays[k]) for k in cls.ARRAYS}
        n, m = len(a["points"]), len(a["keys"])
        ok = (a["points"].shape == (n, 3) and a["normals"].shape == (n, 3) and a["R"].shape == (n, 3, 3)
              and a["t"].shape == (n, 3) and a["ref"].shape == (m,) and a["alpha"].shape == (m,)
              and a["table_start"].ndim == 1 and len(a["table_start"]) >= 2 and int(a["table_start"][-1]) == m
              and (m == 0 or (int(a["ref"].min()) >= 0 and int(a["ref"].max()) < n)))
        if not ok:
            raise ValueError("inconsistent PPF table arrays")
        return cls(None, None, diameter, config, _arrays=a)

    def match(self, scene_pts: np.ndarray, scene_nrm: np.ndarray, max_refs: int | None = None,
              rng: np.random.Generator | None = None) -> list[tuple[Pose, int]]:
        """Vote with every ``ref_step``-th scene point; one (cam_from_obj, votes) per reference, most votes first."""
        R, t, v = self.match_arrays(scene_pts, scene_nrm, max_refs, rng)
        return [(Pose(R[k], t[k]), int(v[k])) for k in range(len(v))]

    def match_arrays(self, scene_pts: np.ndarray, scene_nrm: np.ndarray, max_refs: int | None = None,
                     rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``match`` as arrays: cam_from_obj rotations (K, 3, 3), translations (K, 3) mm and votes (K,), most votes
        first (stable: reference order among equal votes); references with fewer than 3 votes are left out."""
        from partpose.estimators.coarse.registration.ppf_kernels import angle_lut, vote

        c = self.config
        S = np.ascontiguousarray(scene_pts, np.float64)
        N = np.ascontiguousarray(scene_nrm, np.float64)
        empty = (np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, np.int64))
        if len(S) < 3:
            return empty
        refs = np.arange(0, len(S), max(1, c.ref_step))
        if max_refs is not None and len(refs) > max_refs:
            rng = rng or np.random.default_rng(0)
            refs = np.sort(rng.choice(refs, max_refs, replace=False))
        radius = c.max_dist_frac_d * self.diameter
        cell_of, order, cell_start, dims, lo, cell = _grid(S, radius)
        Rs, ts = _align_to_x(S[refs], N[refs])
        m_cell, m_alpha = self.vote_arrays()
        m_idx, a_bin, votes = vote(S, N, refs.astype(np.int64), Rs, ts, cell_of, order, cell_start, dims, lo, cell,
                                   radius, self.d_step, c.angle_bins, self.table_start, m_cell, m_alpha,
                                   len(self.points), c.alpha_bins, min(len(refs), 8), angle_lut(c.angle_bins))
        ok = np.flatnonzero(votes >= 3)
        if len(ok) == 0:
            return empty
        ok = ok[np.argsort(-votes[ok], kind="stable")]
        ang = (a_bin[ok] + 0.5) / c.alpha_bins * 2 * np.pi
        Rx = np.zeros((len(ok), 3, 3))
        Rx[:, 0, 0] = 1.0
        Rx[:, 1, 1], Rx[:, 1, 2] = np.cos(ang), -np.sin(ang)
        Rx[:, 2, 1], Rx[:, 2, 2] = np.sin(ang), np.cos(ang)
        # cam_from_obj = T_s^-1 Rx T_m
        RsT = Rs[ok].transpose(0, 2, 1)
        Rm, tm = self.R[m_idx[ok]], self.t[m_idx[ok]]
        R = RsT @ Rx @ Rm
        t = np.einsum("nij,nj->ni", RsT, np.einsum("nij,nj->ni", Rx, tm) - ts[ok])
        return R, t, votes[ok]


def _grid(S: np.ndarray, radius: float, max_cells: int = 4_000_000):
    """The points (P, 3) mm bucketed in a dense grid of cells at least ``radius`` wide (so a ball of that radius
    lies in the 27 cells around its centre's): (cell of each point, points sorted by cell, cell starts (C + 1,),
    dims (3,), lower corner (3,), cell size mm)."""
    lo = S.min(axis=0) - 1e-6
    ext = S.max(axis=0) - lo
    cell = float(radius)
    while np.prod(np.floor(ext / cell) + 1) > max_cells:
        cell *= 1.5
    dims = (np.floor(ext / cell) + 1).astype(np.int64)
    ijk = np.minimum(((S - lo) / cell).astype(np.int64), dims - 1)
    cell_of = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(cell_of, kind="stable").astype(np.int64)
    cell_start = np.searchsorted(cell_of[order], np.arange(int(np.prod(dims)) + 1)).astype(np.int64)
    return cell_of, order, cell_start, dims, lo, cell


def cluster_poses(hyps, diameter: float, t_frac_d: float = 0.1, r_deg: float = 20.0,
                  max_clusters: int | None = None, symmetries=None) -> list[tuple[Pose, int]]:
    """Greedy pose clustering (Drost et al., as above): hypotheses (most votes first) join the first cluster whose
    seed is within ``t_frac_d * diameter`` and ``r_deg``; a cluster's weight is its members' summed votes. With
    ``symmetries`` (object-frame Poses ``S``, e.g. ``ObjectModel.symmetries``), a hypothesis also joins when it is
    that close to ``seed @ S``: the votes of symmetric equivalents add up instead of splitting. ``hyps``: a list of
    (Pose, votes) or ``PpfModel.match_arrays``' (R, t, votes). Returns (seed pose, weight), heaviest first."""
    from partpose.estimators.coarse.registration.ppf_kernels import cluster

    if isinstance(hyps, tuple):
        Rs, ts, v = (np.ascontiguousarray(a, np.float64) for a in hyps)
    else:
        if not hyps:
            return []
        Rs = np.array([p.R for p, _ in hyps], np.float64)
        ts = np.array([p.t for p, _ in hyps], np.float64)
        v = np.array([w for _, w in hyps], np.float64)
    if len(v) == 0:
        return []
    syms = [Pose.identity()] if not symmetries else list(symmetries)
    sym_R = np.array([S.R for S in syms], np.float64)
    sym_t = np.array([S.t for S in syms], np.float64).reshape(-1, 3)
    seeds, weight = cluster(Rs, ts, v, sym_R, sym_t, float(t_frac_d * diameter), float(np.cos(np.radians(r_deg))))
    order = np.argsort(-weight, kind="stable")
    if max_clusters is not None:
        order = order[:max_clusters]
    return [(Pose(Rs[seeds[k]], ts[seeds[k]]), int(weight[k])) for k in order]


def cached_table(model, surface_points: np.ndarray, surface_normals: np.ndarray, config: PpfConfig) -> PpfModel:
    """The ``PpfModel`` of ``model`` (an ``ObjectModel``) from its surface samples (N, 3) mm and unit normals,
    voxel-downsampled at ``model_voxel_frac_d`` x d; from the on-disk cache (``data/cache.py``, keyed by the
    geometry, the samples and ``config``: 0.1 s per LM-O part to build, a few ms to load), built and saved when
    absent or damaged."""
    import hashlib


    h = hashlib.sha1(np.ascontiguousarray(surface_points, np.float64).tobytes())
    h.update(f"{model.content_key}|{model.diameter!r}|{config!r}|1".encode())
    paths = cache_paths(getattr(model, "path", None), "ppf", f"obj_{int(model.obj_id):06d}.ppf-{h.hexdigest()[:16]}.npz")
    z = load_npz(paths, PpfModel.ARRAYS)
    if z is not None:
        try:
            return PpfModel.from_arrays(z, model.diameter, config)
        except ValueError:
            pass  # damaged: rebuilt and overwritten below
    pcd = cloud(surface_points, surface_normals).voxel_down_sample(config.model_voxel_frac_d * model.diameter)
    pcd.normalize_normals()
    pm = PpfModel(np.asarray(pcd.points), np.asarray(pcd.normals), model.diameter, config)
    save_npz(paths, **pm.arrays())
    return pm
