"""Training samples for the dense-correspondence network (seed 003): one zoomed-in object crop per sample.

Reuses the keypoint training set (image/GT loading, the same photometric augmentation); differs in the crop and
the targets:

- crop: the object's visible box (what a detector returns), made square with ``pad_scale`` and jittered by
  dynamic zoom-in (CDPN/GDR-Net: centre shift and scale), no in-plane rotation (it would change the camera);
- targets at the output resolution, exact: one ray per output cell is cast (Open3D) against the object's mesh in
  its GT pose; the first hit gives the amodal mask and the model coordinates (visible or hidden), the instance's
  visible mask (and the random-erasing occluders) gives the visible mask;
- symmetric objects: the GT pose is replaced by the symmetric equivalent whose allocentric rotation is closest
  to the identity, so that one appearance has one target (GDR-Net).
"""

from __future__ import annotations

import math

import numpy as np

from partpose.train.data import AugmentConfig, KeypointTrainSet, photometric


class _RayCaster:
    """Open3D ray casting of one object mesh in its own frame (built lazily, one per worker process)."""

    def __init__(self, model):
        import open3d as o3d

        self.scene = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(np.asarray(model.vertices, np.float32))
        mesh.triangle.indices = o3d.core.Tensor(np.asarray(model.faces, np.int32))
        self.scene.add_triangles(mesh)

    def cast(self, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``origin`` (3,), ``dirs`` (N, 3) in the object frame -> (hit (N,) bool, points (N, 3) mm)."""
        import open3d as o3d

        rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], 1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        pts = origin[None] + dirs * np.where(hit, t, 0)[:, None]
        return hit, pts


def canonical_symmetric_pose(cam_from_obj, symmetries):
    """The symmetric equivalent ``cam_from_obj @ S`` whose allocentric rotation is closest to the identity."""
    if len(symmetries) <= 1:
        return cam_from_obj
    import torch

    from partpose.models.dense import view_rotation

    Rv = view_rotation(torch.tensor(np.asarray(cam_from_obj.t, np.float64)).view(1, 3))[0].numpy()
    best, best_tr = cam_from_obj, -np.inf
    for S in symmetries:
        cand = cam_from_obj @ S
        tr = float(np.trace(Rv.T @ cand.R))  # larger trace = smaller angle to the identity
        if tr > best_tr + 1e-9:
            best, best_tr = cand, tr
    return best


class DenseTrainSet(KeypointTrainSet):
    """``__getitem__`` -> dict of numpy arrays: ``image`` (3, S, S) uint8, ``obj_idx`` int64, ``mask_vis`` /
    ``mask_amo`` (h, w) float32, ``xyz`` (3, h, w) float32 normalised, ``R`` (3, 3) / ``t`` (3,) mm GT pose (canonical
    for symmetric objects), ``K`` (3, 3), ``box`` (3,) = crop centre and side in full-image pixels."""

    def __init__(self, root, catalog, config, split: str = "train_synth", augment: AugmentConfig | None = None,
                 seed: int = 0, items=None, min_visible_px: int = 40):
        from partpose.geometry.symmetry import symmetry_transforms

        super().__init__(root, catalog.obj_ids, {o: np.zeros((1, 3)) for o in catalog.obj_ids}, 1.0,
                         (config.input_size, config.input_size), config.out_stride, split=split, augment=augment,
                         seed=seed, items=items)
        self.catalog = catalog
        self.cfg = config
        self.min_visible_px = int(min_visible_px)
        self._casters: dict[int, _RayCaster] = {}
        self._norm = {}
        self._syms = {}
        for oid in catalog.obj_ids:
            info = catalog[oid].info
            self._norm[oid] = (np.array([info["min_x"], info["min_y"], info["min_z"]], np.float64),
                               np.array([info["size_x"], info["size_y"], info["size_z"]], np.float64))
            self._syms[oid] = symmetry_transforms(info, max_sym_disc_step=0.05)[: config.max_symmetries]

    def caster(self, oid: int) -> _RayCaster:
        if oid not in self._casters:
            self._casters[oid] = _RayCaster(self.catalog[oid])
        return self._casters[oid]

    def __getstate__(self):  # Open3D scenes do not pickle: rebuilt in each worker
        d = dict(self.__dict__)
        d["_casters"] = {}
        d.pop("_cache", None)
        d.pop("_cache_key", None)
        return d

    def targets(self, cam_from_obj, oid: int, K: np.ndarray, box, inst_vis: np.ndarray | None = None):
        """Ray-cast targets of one object for a crop ``box`` -> (mask_amo (h, w) bool, xyz (3, h, w) normalised,
        pixels (2, h, w)); ``inst_vis`` (H, W) bool marks the object's visible pixels -> also mask_vis."""
        n = self.cfg.out_size
        cx, cy, s = box
        g = (np.arange(n) + 0.5) / n - 0.5
        u = cx + s * g[None, :].repeat(n, 0)
        v = cy + s * g[:, None].repeat(n, 1)
        d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        R, t = np.asarray(cam_from_obj.R), np.asarray(cam_from_obj.t)
        origin = -R.T @ t
        hit, pts = self.caster(oid).cast(origin, d_cam @ R)  # R^T d for every row
        mn, size = self._norm[oid]
        xyz = ((pts - mn) / size).T.reshape(3, n, n).astype(np.float32)
        mask_amo = hit.reshape(n, n)
        xyz[:, ~mask_amo] = 0
        out = {"mask_amo": mask_amo, "xyz": xyz, "pix": np.stack([u, v])}
        if inst_vis is not None:
            H, W = inst_vis.shape
            ui, vi = np.round(u).astype(int), np.round(v).astype(int)
            inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
            vis = np.zeros((n, n), bool)
            vis[inside] = inst_vis[vi[inside], ui[inside]]
            out["mask_vis"] = vis & mask_amo
        return out

    def _sample(self, sid: int, im: int, rng: np.random.Generator) -> dict:
        import cv2

        rgb, cam, gts, inst = self._load_cached(sid, im)
        k = self._pick_visible(sid, im, gts, inst, self.min_visible_px, rng)
        g = gts[k]
        ys, xs = np.nonzero(inst == k + 1)
        x0, x1, y0, y1 = xs.min() - 0.5, xs.max() + 0.5, ys.min() - 0.5, ys.max() + 0.5
        c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        wh = np.array([x1 - x0, y1 - y0])
        side = float(wh.max() * self.cfg.pad_scale)
        a = self.aug
        if a.enabled:  # dynamic zoom-in
            c = c + rng.uniform(-self.cfg.dzi_shift, self.cfg.dzi_shift, 2) * wh
            side *= rng.uniform(1 - self.cfg.dzi_scale, 1 + self.cfg.dzi_scale)
        box = (float(c[0]), float(c[1]), side)
        from partpose.models.dense import crop_affine

        S = self.cfg.input_size
        A = crop_affine(box, S)
        img = cv2.warpAffine(rgb, A, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        pose = canonical_symmetric_pose(g.cam_from_obj, self._syms[g.obj_id])
        K = np.asarray(cam.K, np.float64)
        tg = self.targets(pose, g.obj_id, K, box, inst_vis=inst == k + 1)
        mask_vis = tg["mask_vis"]
        if a.enabled:
            H, W = rgb.shape[:2]
            fg = cv2.warpAffine((inst > 0).astype(np.uint8), A, (S, S), flags=cv2.INTER_NEAREST) > 0
            inside = cv2.warpAffine(np.ones((H, W), np.uint8), A, (S, S), flags=cv2.INTER_NEAREST) > 0
            img, erased = photometric(img, fg, inside, a, rng)
            st = self.cfg.out_stride
            for ex0, ey0, ew, eh in erased:  # erased cells become occluded: hidden, still amodal
                ox0, oy0 = int(math.ceil((ex0 + 0.5) / st - 0.5)), int(math.ceil((ey0 + 0.5) / st - 0.5))
                ox1 = int(math.floor((ex0 + ew - 0.5) / st - 0.5)) + 1
                oy1 = int(math.floor((ey0 + eh - 0.5) / st - 0.5)) + 1
                mask_vis[max(oy0, 0):max(oy1, 0), max(ox0, 0):max(ox1, 0)] = False
        return {"image": np.ascontiguousarray(img.transpose(2, 0, 1)),
                "obj_idx": np.int64(self.obj_ids.index(g.obj_id)),
                "mask_vis": mask_vis.astype(np.float32), "mask_amo": tg["mask_amo"].astype(np.float32),
                "xyz": tg["xyz"], "R": np.asarray(pose.R, np.float32), "t": np.asarray(pose.t, np.float32),
                "K": K.astype(np.float32), "box": np.asarray(box, np.float32)}
