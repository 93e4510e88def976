"""PVNet-style monocular estimator: network -> per-class masks + vector fields -> instance separation by voted
centres -> RANSAC voting (mean + covariance) -> EPnP/SQPnP RANSAC -> covariance-weighted refinement -> score."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from partpose.estimators.base import Detection2D, Observation, PoseEstimates
from partpose.estimators.coarse.voting import ransac_vote, separate_instances
from partpose.estimators.common.pnp import solve_pnp

#: The model shipped in the repository (8 LM-O objects, trained on partpose renders only).
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "weights" / "keypointnet_lmo.pt"


@dataclass(frozen=True)
class VotingConfig:
    n_hyp: int = 128
    cos_thresh: float = 0.99
    min_pixels: int = 10  # instance needs this many mask pixels (output resolution)
    max_instances: int = 3  # per object and image
    max_pixels: int = 400  # subsample an instance's pixels above this
    min_prob: float = 0.0  # pixel belongs to a class when it is the argmax and its softmax prob >= this
    pnp: str = "epnp"  # or "sqpnp"
    pnp_reproj_px: float = 8.0
    refine: bool = True
    seed: int = 0


def object_generator(device, seed: int, obj_id: int, k: int = 0) -> torch.Generator:
    """A torch generator seeded by (seed, obj_id, instance k): an object's result does not depend on which other
    objects the catalog asks for."""
    return torch.Generator(device=device).manual_seed(int(seed) * 1_000_003 + int(obj_id) * 101 + int(k))


def preprocess(image: np.ndarray, scale: float, multiple: int = 32) -> tuple[torch.Tensor, tuple[int, int]]:
    """(H, W, 3) uint8 -> (1, 3, h', w') float tensor resized by ``scale`` and zero-padded; also (h, w) unpadded."""
    import cv2

    h, w = image.shape[:2]
    nw, nh = round(w * scale), round(h * scale)
    im = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA) if (nw, nh) != (w, h) else image
    ph, pw = (-nh) % multiple, (-nw) % multiple
    if ph or pw:
        im = np.pad(im, ((0, ph), (0, pw), (0, 0)))
    t = torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).unsqueeze(0).float()
    return t, (nh, nw)


class KeypointPoseEstimator:
    """A ``PoseEstimator`` and a ``Detector``: ``estimate(observation, catalog=None, detections=None)`` for every
    object the network knows; ``detect(observation, catalog=None) -> list[Detection2D]``.

    The network's keypoints (stored in the weights) define the object frame; ``catalog`` restricts the objects
    reported (ids not in the catalog are skipped). Each estimate's ``extras['source']`` is ``"keypoint"``.
    """

    source = "keypoint"

    def __init__(self, model, keypoints: dict[int, np.ndarray], voting: VotingConfig | None = None,
                 num_threads: int | None = None):
        self.model = model.eval()
        self.keypoints = {int(k): np.asarray(v, dtype=np.float64) for k, v in keypoints.items()}
        self.voting = voting or VotingConfig()
        if num_threads:
            torch.set_num_threads(num_threads)

    @classmethod
    def from_weights(cls, path=None, voting: VotingConfig | None = None, device=None) -> KeypointPoseEstimator:
        from partpose.models.pvnet import load_weights

        model, payload = load_weights(path or DEFAULT_WEIGHTS)
        if getattr(model.config, "zoom", False):
            from partpose.errors import InputError

            raise InputError(f"{path}: a zoom-in keypoint network (trained on detection crops): use --method "
                             "rgb-keypoint-zoom")
        if device is not None:
            model = model.to(device)
        model = model.to(memory_format=torch.channels_last)
        return cls(model, {int(k): np.asarray(v) for k, v in payload["keypoints"].items()}, voting)

    @property
    def device(self):
        return next(self.model.parameters()).device

    @torch.no_grad()
    def network(self, image: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, float]:
        """-> softmax probs (1 + n_obj, h, w), vectors (n_obj, K, 2, h, w), input scale."""
        scale = self.model.config.input_scale
        x, _ = preprocess(image, scale)
        x = x.to(self.device).contiguous(memory_format=torch.channels_last)
        out = self.model(x)
        return out["seg"][0].float().softmax(0), out["vec"][0].float(), scale

    @torch.no_grad()
    def instances(self, probs: torch.Tensor, vec: torch.Tensor, scale: float, camera, catalog=None) -> list:
        """Network outputs -> instances ``(class index, obj_id, pixels (N, 2) full-res, dirs (K, N, 2), probs (N,))``
        separated by their voted centres (at most ``max_instances`` per object)."""
        vc = self.voting
        stride = self.model.config.out_stride
        conf, label = probs.max(0)
        H, W = camera.height, camera.width
        found = []
        for ci, oid in enumerate(self.model.obj_ids):
            if catalog is not None and oid not in catalog:
                continue
            sel = (label == ci + 1) & (conf >= vc.min_prob)
            ys, xs = sel.nonzero(as_tuple=True)
            if ys.numel() < vc.min_pixels:
                continue
            # output pixel centre -> full-resolution pixel (pixel-centre convention)
            u = ((xs.float() * stride + (stride - 1) / 2) + 0.5) / scale - 0.5
            v = ((ys.float() * stride + (stride - 1) / 2) + 0.5) / scale - 0.5
            inside = (u < W) & (v < H)
            pix = torch.stack([u, v], 1)[inside]
            d = vec[ci][:, :, ys, xs].permute(0, 2, 1)[:, inside]  # (K, N, 2)
            p = conf[ys, xs][inside]
            gen = object_generator(probs.device, vc.seed, oid)
            groups = separate_instances(pix, d[-1], max_instances=vc.max_instances, min_pixels=vc.min_pixels,
                                        n_hyp=vc.n_hyp, cos_thresh=vc.cos_thresh, generator=gen)
            for g in groups:
                if g.numel() > vc.max_pixels:
                    g = g[torch.randperm(g.numel(), generator=gen, device=g.device)[: vc.max_pixels]]
                found.append((ci, oid, pix[g], d[:, g], p[g]))
        return found

    @torch.no_grad()
    def detect(self, observation: Observation, catalog=None) -> list[Detection2D]:
        """2D detections from the instance masks (``extras['n_pixels']``: the blob's output cells).

        The class map on real images has scattered false-positive cells, so the box is that of the instance's
        8-connected blob (on the output grid, each cell ``stride / input_scale`` pixels wide) with the largest
        probability mass, not of all its pixels; score = that blob's mean probability."""
        import cv2

        probs, vec, scale = self.network(observation.require_rgb("the keypoint network"))
        cell = self.model.config.out_stride / scale
        cam = observation.camera
        gh, gw = int(np.ceil(cam.height / cell)), int(np.ceil(cam.width / cell))
        dets = []
        for _ci, oid, pix, _d, p in self.instances(probs, vec, scale, cam, catalog):
            P = pix.cpu().numpy()
            pr = p.cpu().numpy()
            q = np.clip(np.floor((P + 0.5) / cell).astype(int), 0, [gw - 1, gh - 1])
            grid = np.zeros((gh, gw), np.uint8)
            grid[q[:, 1], q[:, 0]] = 1
            n, lab = cv2.connectedComponents(grid, connectivity=8)
            comp = lab[q[:, 1], q[:, 0]]
            mass = np.bincount(comp, weights=pr, minlength=n)
            mass[0] = 0
            k = int(np.argmax(mass))
            sel = comp == k
            lo, hi = P[sel].min(0) - cell / 2, P[sel].max(0) + cell / 2
            dets.append(Detection2D.from_xyxy(int(oid), (lo[0], lo[1], hi[0], hi[1]), float(pr[sel].mean()),
                                              n_pixels=int(sel.sum()), source=self.source))
        return dets

    def instances_in_boxes(self, probs, vec, scale: float, detections: list[Detection2D]) -> list:
        """Like :meth:`instances`, but one instance per given detection: the object's class pixels inside its box
        (boxes from another detector, or oracle boxes in ablations)."""
        vc = self.voting
        stride = self.model.config.out_stride
        conf, label = probs.max(0)
        found = []
        for k, d in enumerate(detections):
            oid = d.obj_id
            gen = object_generator(probs.device, vc.seed, oid, k)
            if oid not in self.model.obj_ids:
                continue
            ci = self.model.obj_ids.index(oid)
            ys, xs = ((label == ci + 1) & (conf >= vc.min_prob)).nonzero(as_tuple=True)
            u = ((xs.float() * stride + (stride - 1) / 2) + 0.5) / scale - 0.5
            v = ((ys.float() * stride + (stride - 1) / 2) + 0.5) / scale - 0.5
            x0, y0, x1, y1 = d.box_xyxy
            inside = (u >= x0) & (u <= x1) & (v >= y0) & (v <= y1)
            if int(inside.sum()) < vc.min_pixels:
                continue
            g = inside.nonzero(as_tuple=True)[0]
            if g.numel() > vc.max_pixels:
                g = g[torch.randperm(g.numel(), generator=gen, device=g.device)[: vc.max_pixels]]
            pix = torch.stack([u[g], v[g]], 1)
            found.append((ci, oid, pix, vec[ci][:, :, ys[g], xs[g]].permute(0, 2, 1), conf[ys[g], xs[g]]))
        return found

    @torch.no_grad()
    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        """``detections`` (optional): boxes replacing the network's instance separation (one instance each)."""
        t0 = time.perf_counter()
        probs, vec, scale = self.network(observation.require_rgb("the keypoint estimator"))
        t1 = time.perf_counter()
        res = PoseEstimates()
        vc = self.voting
        cam = observation.camera
        if detections is None:
            found = self.instances(probs, vec, scale, cam, catalog)
        else:
            found = self.instances_in_boxes(probs, vec, scale, [d for d in detections if catalog is None
                                                                or d.obj_id in catalog])
        t2 = time.perf_counter()
        t_vote = t_pnp = 0.0
        seen: dict[int, int] = {}
        for _ci, oid, pix, d, p in found:
            seen[oid] = seen.get(oid, -1) + 1
            gen = object_generator(probs.device, vc.seed + 1, oid, seen[oid])
            ta = time.perf_counter()
            r = ransac_vote(pix, d, n_hyp=vc.n_hyp, cos_thresh=vc.cos_thresh, generator=gen)
            mean, cov = r.mean.cpu().numpy().astype(np.float64), r.cov.cpu().numpy().astype(np.float64)
            tb = time.perf_counter()
            pose, info = solve_pnp(self.keypoints[oid], mean, cam.K, cov=cov, dist=cam.dist, method=vc.pnp,
                                   reproj_px=vc.pnp_reproj_px, refine=vc.refine)
            t_pnp += time.perf_counter() - tb
            t_vote += tb - ta
            if pose is None:
                continue
            inlier_ratio = float(r.inlier_ratio.mean())
            mask_conf = float(p.mean())
            n_inl = len(info["inliers"]) / len(mean)
            score = mask_conf * inlier_ratio * n_inl
            res.append(oid, pose, score, {"source": self.source, "keypoints_2d": mean, "keypoint_cov": cov,
                                          "inlier_ratio": r.inlier_ratio.cpu().numpy(), "mask_conf": mask_conf,
                                          "n_pixels": int(pix.shape[0]), "pnp_inliers": info["inliers"],
                                          "reproj_px": info["reproj_px"]})
        res.timings = {"network": t1 - t0, "instances": t2 - t1, "voting": t_vote, "pnp": t_pnp,
                       "total": time.perf_counter() - t0}
        return res
