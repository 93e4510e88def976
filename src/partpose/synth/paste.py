"""Cut-and-paste augmentation with exact pose labels (seed 000, "image stitching").

Object crops (rendered, or real image + mask files with a known pose) are pasted onto backgrounds. The label of a
pasted crop stays exact because every placement is a **rotation of the object about the camera centre**: rotating
a scene point ``p`` by ``Rc`` moves its image from ``x`` to ``K_t Rc K_s^-1 x`` (a homography) whatever its depth,
so warping the crop with ``H = K_t Rc K_s^-1`` and setting the pose to ``Rc @ cam_from_obj`` renders the model
exactly onto the warped mask (up to resampling of the boundary, < 1 px). ``Rc`` takes the ray through the crop's
centre to the ray through a random target pixel (position anywhere in the image) and spins about that ray
(in-plane rotation). Source and target intrinsics may differ (``K_s`` != ``K_t``).

Scale is the one approximate part: moving the object along its centre ray to ``1/s`` of its depth scales its
image by ``s`` only up to perspective effects (near and far parts scale differently). Each sampled scale is
accepted only if the model's points land within ``max_scale_error_px`` (0.5 px) of the similarity-warped crop,
otherwise it is halved (in log) towards 1, so scale never costs more than half a pixel of label error.

Pastes are layered far to near; each crop's ``mask`` is its full warped silhouette (``px_count_all`` /
``bbox_obj`` include the part outside the image), ``mask_visib`` what later (nearer) pastes leave of it.
Blending: ``none`` (hard mask), ``gaussian`` (alpha feathered inwards with a Gaussian) or ``poisson``
(``cv2.seamlessClone`` blended into the crop only on a band of ``poisson_band_px`` inside the boundary). Labels
are the hard masks in every case.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose

BLENDS = ("none", "gaussian", "poisson")


@dataclass
class Crop:
    """One object crop. ``rgb`` (h, w, 3) uint8 and ``mask`` (h, w) bool (the whole, unoccluded silhouette) are
    the window ``[x0, x0 + w) x [y0, y0 + h)`` of a source image taken by intrinsics ``K`` with the object at
    ``pose`` (cam_from_obj, mm). ``depth``: (h, w) float32 z mm or None (real crops). ``points`` (N, 3): model
    points (object frame) that bound the scale error; without them scale is not used (s = 1)."""

    obj_id: int
    rgb: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    pose: Pose
    x0: int = 0
    y0: int = 0
    depth: np.ndarray | None = None
    points: np.ndarray | None = None
    center_obj: np.ndarray = field(default_factory=lambda: np.zeros(3))  # object-frame centre (scale pivot)


@dataclass(frozen=True)
class PasteConfig:
    scale: tuple[float, float] = (0.8, 1.25)
    max_scale_error_px: float = 0.5
    inplane_deg: float = 180.0  # uniform in-plane spin about the crop's ray in [-x, x]
    margin: float = 0.05  # crop centres within [margin, 1 - margin] of the image size
    blends: tuple[str, ...] = BLENDS  # chosen uniformly per paste
    feather_sigma: tuple[float, float] = (0.6, 1.5)
    poisson_band_px: float = 4.0

    def validate(self) -> None:
        bad = [b for b in self.blends if b not in BLENDS]
        if bad or not self.blends:
            raise InputError(f"paste blends must be among {', '.join(BLENDS)}, got {list(self.blends)}")
        if not (0 < self.scale[0] <= self.scale[1]):
            raise InputError(f"paste scale range must be positive and ordered, got {self.scale}")


@dataclass
class Placement:
    H: np.ndarray  # (3, 3) source image px -> target image px
    pose: Pose  # new cam_from_obj in the target camera
    scale: float
    R: np.ndarray  # the rotation about the camera centre
    shift: np.ndarray  # (3,) translation (source frame) of the scaling step


@dataclass
class PasteResult:
    rgb: np.ndarray
    depth: np.ndarray  # float32 z mm, 0 = unknown (background / real crops)
    instances: list  # [(obj_id, Pose)] in paste order (far to near)
    masks_amodal: list  # (H, W) bool, full silhouettes clipped to the image
    masks_visib: list
    gt_info: list  # scene_gt_info entries
    blends: list  # the blend mode of each paste


# ---- geometry --------------------------------------------------------------------------------------------------
def _rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation taking unit vector a to unit vector b (smallest angle)."""
    import cv2

    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(np.dot(a, b))
    if s < 1e-12:
        return np.eye(3)  # (a == -b cannot happen for rays in front of a camera)
    rv = v / s * np.arctan2(s, c)
    return cv2.Rodrigues(rv.reshape(3, 1))[0]


def _ray(K: np.ndarray, u: float, v: float) -> np.ndarray:
    d = np.linalg.solve(K, [u, v, 1.0])
    return d / np.linalg.norm(d)


def _project(K, p):
    q = p @ np.asarray(K).T
    return q[:, :2] / q[:, 2:3]


def _apply_h(H, uv):
    q = np.c_[uv, np.ones(len(uv))] @ np.asarray(H).T
    return q[:, :2] / q[:, 2:3]


def placement(crop: Crop, K_t: np.ndarray, target_uv, inplane_rad: float = 0.0, scale: float = 1.0) -> Placement:
    """The exact placement moving the crop's centre to pixel ``target_uv`` of camera ``K_t``, spun by
    ``inplane_rad`` about its ray and (approximately, see module doc) scaled by ``scale``."""
    import cv2

    K_s, K_t = np.asarray(crop.K, np.float64), np.asarray(K_t, np.float64)
    q = crop.pose.R @ np.asarray(crop.center_obj, np.float64) + crop.pose.t  # object centre, source camera
    c = _project(K_s, q[None])[0]
    s = float(scale)
    shift = (1.0 / s - 1.0) * q  # move the object along its centre ray to 1/s of its depth
    S = np.array([[s, 0, (1 - s) * c[0]], [0, s, (1 - s) * c[1]], [0, 0, 1.0]])
    d_t = _ray(K_t, *target_uv)
    R = cv2.Rodrigues((d_t * float(inplane_rad)).reshape(3, 1))[0] @ _rot_between(_ray(K_s, *c), d_t)
    H = K_t @ R @ np.linalg.inv(K_s) @ S
    pose = Pose(R @ crop.pose.R, R @ (crop.pose.t + shift))
    return Placement(H, pose, s, R, shift)


def scale_error_px(crop: Crop, K_t, pl: Placement) -> float:
    """Largest distance (target px) between the model points under the new pose and the warped crop."""
    if crop.points is None or len(crop.points) == 0:
        return 0.0 if pl.scale == 1.0 else float("inf")
    p = crop.points @ crop.pose.R.T + crop.pose.t
    a = _project(K_t, crop.points @ pl.pose.R.T + pl.pose.t)
    b = _apply_h(pl.H, _project(crop.K, p))
    return float(np.abs(a - b).max())


def sample_placement(crop: Crop, camera: Camera, rng: np.random.Generator, cfg: PasteConfig,
                     uv=None) -> Placement:
    """Random placement: centre at ``uv`` (default uniform within the margins), spin, scale (limited to
    ``cfg.max_scale_error_px`` of label error)."""
    W, H = camera.width, camera.height
    m = cfg.margin
    if uv is None:
        uv = (rng.uniform(m, 1 - m) * (W - 1), rng.uniform(m, 1 - m) * (H - 1))
    ang = np.radians(rng.uniform(-cfg.inplane_deg, cfg.inplane_deg))
    log_s = rng.uniform(np.log(cfg.scale[0]), np.log(cfg.scale[1])) if crop.points is not None else 0.0
    for _ in range(8):
        pl = placement(crop, camera.K, uv, ang, float(np.exp(log_s)))
        if log_s == 0.0 or scale_error_px(crop, camera.K, pl) <= cfg.max_scale_error_px:
            return pl
        log_s *= 0.5
    return placement(crop, camera.K, uv, ang, 1.0)


# ---- warping ---------------------------------------------------------------------------------------------------
@dataclass
class WarpedCrop:
    x0: int  # patch offset in the target image (may be negative / beyond the image)
    y0: int
    rgb: np.ndarray  # (ph, pw, 3) uint8
    mask: np.ndarray  # (ph, pw) bool
    depth: np.ndarray | None


def warp_crop(crop: Crop, pl: Placement, camera: Camera, max_factor: float = 3.0) -> WarpedCrop:
    """The crop warped by the placement into a patch of the target image (the whole silhouette, also what falls
    outside the image, clipped to ``max_factor`` times the image like bop_toolkit's enlarged canvas)."""
    import cv2

    h, w = crop.mask.shape
    Tsrc = np.array([[1.0, 0, crop.x0], [0, 1, crop.y0], [0, 0, 1]])
    Hc = pl.H @ Tsrc  # crop px -> target px
    corners = _apply_h(Hc, np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]))
    W, Hh = camera.width, camera.height
    pad_x, pad_y = (max_factor - 1) / 2 * W, (max_factor - 1) / 2 * Hh
    x0 = int(np.floor(np.clip(corners[:, 0].min(), -pad_x, W + pad_x)))
    y0 = int(np.floor(np.clip(corners[:, 1].min(), -pad_y, Hh + pad_y)))
    x1 = int(np.ceil(np.clip(corners[:, 0].max(), -pad_x, W + pad_x)))
    y1 = int(np.ceil(np.clip(corners[:, 1].max(), -pad_y, Hh + pad_y)))
    pw, ph = max(1, x1 - x0 + 1), max(1, y1 - y0 + 1)
    Hp = np.array([[1.0, 0, -x0], [0, 1, -y0], [0, 0, 1]]) @ Hc
    m = crop.mask.astype(np.float32)
    # premultiplied resampling: no dark fringe from the pixels outside the mask
    src = np.concatenate([crop.rgb.astype(np.float32) * m[..., None], m[..., None]], axis=2)
    warped = cv2.warpPerspective(src, Hp, (pw, ph), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    a = warped[..., 3]
    mask = a >= 0.5
    rgb = np.zeros((ph, pw, 3), np.uint8)
    rgb[mask] = np.clip(warped[mask, :3] / a[mask, None] + 0.5, 0, 255).astype(np.uint8)
    depth = None
    if crop.depth is not None:
        # depth of each source point after the move (shift, then rotation): exact per surface point
        vv, uu = np.mgrid[0:h, 0:w]
        z = crop.depth.astype(np.float64)
        Kinv = np.linalg.inv(crop.K)
        rays = np.stack([uu + crop.x0, vv + crop.y0, np.ones_like(uu)], -1) @ Kinv.T
        p = rays * z[..., None] + pl.shift
        zn = (p @ pl.R.T)[..., 2].astype(np.float32)
        zn[~crop.mask | (crop.depth <= 0)] = 0.0
        depth = cv2.warpPerspective(zn, Hp, (pw, ph), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        depth[~mask] = 0.0
    return WarpedCrop(x0, y0, rgb, mask, depth)


def _clip(wc: WarpedCrop, W: int, H: int):
    """(image slice, patch slice) of the part of the patch inside the image, or None."""
    ix0, iy0 = max(wc.x0, 0), max(wc.y0, 0)
    ix1, iy1 = min(wc.x0 + wc.mask.shape[1], W), min(wc.y0 + wc.mask.shape[0], H)
    if ix1 <= ix0 or iy1 <= iy0:
        return None
    return (slice(iy0, iy1), slice(ix0, ix1)), (slice(iy0 - wc.y0, iy1 - wc.y0), slice(ix0 - wc.x0, ix1 - wc.x0))


def _blend(canvas: np.ndarray, wc: WarpedCrop, mode: str, rng, cfg: PasteConfig) -> str:
    """Composite one warped crop onto ``canvas`` in place; returns the mode used (poisson falls back to
    gaussian where the crop touches the image border)."""
    import cv2

    Himg, Wimg = canvas.shape[:2]
    sl = _clip(wc, Wimg, Himg)
    if sl is None:
        return mode
    (iy, ix), (py, px) = sl
    m = wc.mask[py, px]
    src = wc.rgb[py, px]
    if mode == "poisson":
        ys, xs = np.nonzero(m)
        if len(ys) < 16:
            mode = "gaussian"
        else:
            bx0, by0 = xs.min() + ix.start, ys.min() + iy.start
            bx1, by1 = xs.max() + ix.start, ys.max() + iy.start
            if bx0 < 2 or by0 < 2 or bx1 > Wimg - 3 or by1 > Himg - 3:
                mode = "gaussian"
    if mode == "none":
        canvas[iy, ix][m] = src[m]
        return mode
    if mode == "gaussian":
        sigma = float(rng.uniform(*cfg.feather_sigma))
        alpha = cv2.GaussianBlur(m.astype(np.float32), (0, 0), sigma) * m  # feathered inwards only
        dst = canvas[iy, ix].astype(np.float32)
        canvas[iy, ix] = np.clip(dst + alpha[..., None] * (src.astype(np.float32) - dst) + 0.5, 0, 255).astype(np.uint8)
        return mode
    # poisson: seamless clone of the whole crop, kept only on a band inside the boundary
    full_src = np.zeros_like(canvas)
    full_src[iy, ix] = src
    full_m = np.zeros(canvas.shape[:2], np.uint8)
    full_m[iy, ix] = m.view(np.uint8) * 255
    bw, bh = bx1 - bx0 + 1, by1 - by0 + 1
    cloned = cv2.seamlessClone(full_src, canvas, full_m, (int(bx0 + bw // 2), int(by0 + bh // 2)), cv2.NORMAL_CLONE)
    dist = cv2.distanceTransform(np.pad(m.view(np.uint8), 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
    wgt = np.clip(dist / max(cfg.poisson_band_px, 1e-3), 0, 1)[..., None]
    out = wgt * src.astype(np.float32) + (1 - wgt) * cloned[iy, ix].astype(np.float32)
    region = canvas[iy, ix]
    region[m] = np.clip(out[m] + 0.5, 0, 255).astype(np.uint8)
    return mode


def paste(background: np.ndarray, crops: list[Crop], camera: Camera, rng: np.random.Generator,
          cfg: PasteConfig = PasteConfig(), placements: list[Placement] | None = None,
          depth: np.ndarray | None = None) -> PasteResult:
    """Paste ``crops`` onto ``background`` (H, W, 3) uint8 seen by ``camera`` (online augmentation for training
    or the ``--scene paste`` generator). Placements are sampled (or given), the crops layered far to near.
    ``depth``: optional background depth (mm) that pasted crops overwrite. Returns images and exact labels."""
    from partpose.synth.annotate import count, mask_bbox

    cfg.validate()
    W, H = camera.width, camera.height
    bg = np.asarray(background)
    if bg.shape != (H, W, 3) or bg.dtype != np.uint8:
        raise InputError(f"background must be ({H}, {W}, 3) uint8, got {bg.shape} {bg.dtype}")
    if placements is None:
        placements = [sample_placement(c, camera, rng, cfg) for c in crops]
    modes = [cfg.blends[int(rng.integers(len(cfg.blends)))] for _ in crops]
    order = sorted(range(len(crops)), key=lambda i: -float(placements[i].pose.t[2]))  # far to near, stable
    canvas = bg.copy()
    out_depth = np.zeros((H, W), np.float32) if depth is None else np.asarray(depth, np.float32).copy()
    amodal, full_counts, full_boxes, used, inst = [], [], [], [], []
    for i in order:
        wc = warp_crop(crops[i], placements[i], camera)
        used.append(_blend(canvas, wc, modes[i], rng, cfg))
        mi = np.zeros((H, W), bool)
        sl = _clip(wc, W, H)
        if sl is not None:
            (iy, ix), (py, px) = sl
            mi[iy, ix] = wc.mask[py, px]
            d = wc.depth[py, px] if wc.depth is not None else np.zeros(mi[iy, ix].shape, np.float32)
            region = out_depth[iy, ix]
            region[wc.mask[py, px]] = d[wc.mask[py, px]]
        amodal.append(mi)
        full_counts.append(count(wc.mask))
        full_boxes.append(mask_bbox(wc.mask, wc.x0, wc.y0))
        inst.append((int(crops[i].obj_id), placements[i].pose))
    visib = []
    cover = np.zeros((H, W), bool)
    for m in reversed(amodal):  # nearest first
        visib.append(m & ~cover)
        cover |= m
    visib.reverse()
    infos = []
    for m, v, n_all, box in zip(amodal, visib, full_counts, full_boxes):
        n_vis = count(v)
        infos.append({"bbox_obj": box, "bbox_visib": mask_bbox(v), "px_count_all": int(n_all),
                      "px_count_valid": count(m & (out_depth > 0)), "px_count_visib": n_vis,
                      "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0})
    return PasteResult(canvas, out_depth, inst, amodal, visib, infos, used)


# ---- crop sources ----------------------------------------------------------------------------------------------
def crop_from_render(obj_id: int, rgb, mask, K, pose: Pose, depth=None, points=None, center_obj=None,
                     pad: int = 2) -> Crop | None:
    """Cut the masked object out of a full image (rendered alone, or a real image with its mask). None if the
    mask is empty or touches the image border (a truncated silhouette would give a wrong label)."""
    from partpose.synth.annotate import mask_bbox, touches_border

    mask = np.asarray(mask).astype(bool)
    if not mask.any() or touches_border(mask):
        return None
    x, y, w, h = mask_bbox(mask)
    H, W = mask.shape
    x0, y0 = max(0, x - pad), max(0, y - pad)
    x1, y1 = min(W, x + w + pad), min(H, y + h + pad)
    win = (slice(y0, y1), slice(x0, x1))
    d = None if depth is None else np.asarray(depth, np.float32)[win].copy()
    c = np.zeros(3) if center_obj is None else np.asarray(center_obj, np.float64)
    return Crop(int(obj_id), np.ascontiguousarray(np.asarray(rgb)[win]), mask[win].copy(), np.asarray(K, np.float64),
                pose, x0, y0, d, None if points is None else np.asarray(points, np.float64), c)


def model_points(model, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """(points, centre) of a model for scale limiting: up to ``n`` vertices (evenly strided) and the bbox centre."""
    v = np.asarray(model.vertices, np.float64)
    step = max(1, len(v) // n)
    return v[::step], (v.min(0) + v.max(0)) / 2


def load_crops(path, catalog=None) -> list[Crop]:
    """Real crops from a JSON list: ``[{"rgb": "a.png", "mask": "a_mask.png", "obj_id": 1, "cam_K": [9],
    "cam_R_m2c": [9], "cam_t_m2c": [3]}, ...]`` (paths relative to the JSON file; BOP pose conventions, mm). The
    mask is the object's whole silhouette (unoccluded, not cut by the image border); entries whose mask touches
    the border are refused. ``catalog`` (the parts' models) enables scale augmentation."""
    from partpose.data.io import read_image

    path = Path(path)
    try:
        entries = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: crops file not found") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{path}: expected a non-empty JSON list of crops")
    out = []
    for i, e in enumerate(entries):
        try:
            rgb = read_image(path.parent / e["rgb"], "color")
            mask = read_image(path.parent / e["mask"], "unchanged")
            pose = Pose(np.asarray(e["cam_R_m2c"], np.float64).reshape(3, 3), np.asarray(e["cam_t_m2c"], np.float64))
            K = np.asarray(e["cam_K"], np.float64).reshape(3, 3)
            obj_id = int(e["obj_id"])
        except KeyError as k:
            raise InputError(f"{path}: crop {i} is missing field {k.args[0]!r}") from None
        except (TypeError, ValueError) as err:
            raise InputError(f"{path}: crop {i} has a bad value ({err})") from None
        if mask.ndim == 3:
            mask = mask[..., 0]
        if mask.shape != rgb.shape[:2]:
            raise InputError(f"{path}: crop {i}: mask {mask.shape} and image {rgb.shape[:2]} differ in size")
        pts = ctr = None
        if catalog is not None and obj_id in catalog:
            pts, ctr = model_points(catalog[obj_id])
        c = crop_from_render(obj_id, rgb, mask > 0, K, pose, None, pts, ctr)
        if c is None:
            raise InputError(f"{path}: crop {i}: mask is empty or touches the image border (truncated object)")
        out.append(c)
    return out
