"""BOP ``scene_gt_info`` entries from rendered masks, as bop_toolkit ``calc_gt_info`` defines them.

``px_count_all`` and ``bbox_obj`` count the whole silhouette, also the part outside the image (bop_toolkit renders
into an enlarged image); ``px_count_valid`` the silhouette pixels inside the image with a depth measurement;
``px_count_visib`` / ``bbox_visib`` the visible mask; ``visib_fract = px_count_visib / px_count_all``.
Boxes are ``[x, y, w, h]`` (px), ``[-1, -1, -1, -1]`` when empty.
"""

from __future__ import annotations

import numpy as np

from partpose.geometry.camera import Camera, project

EMPTY_BOX = [-1, -1, -1, -1]


def mask_bbox(mask: np.ndarray, x0: int = 0, y0: int = 0) -> list[int]:
    """``[x, y, w, h]`` of a boolean mask (offset by x0, y0), EMPTY_BOX when empty."""
    import cv2

    m = np.asarray(mask)
    if m.dtype != np.uint8:
        m = m.view(np.uint8) if m.dtype == np.bool_ else m.astype(np.uint8)
    x, y, w, h = cv2.boundingRect(m)
    if w == 0 or h == 0:
        return list(EMPTY_BOX)
    return [int(x + x0), int(y + y0), int(w), int(h)]


def count(mask: np.ndarray) -> int:
    import cv2

    m = np.asarray(mask)
    return int(cv2.countNonZero(m.view(np.uint8) if m.dtype == np.bool_ else m.astype(np.uint8)))


def touches_border(mask: np.ndarray) -> bool:
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def enlarged_camera(camera: Camera, points_cam: np.ndarray, max_factor: float = 3.0) -> tuple[Camera, int, int]:
    """A camera whose image covers ``camera``'s image and the projection of ``points_cam`` (N, 3) (clipped to
    ``max_factor`` times the image, like bop_toolkit's 3x canvas). Returns (camera, x0, y0): pixel (u, v) of the
    big image is pixel (u + x0, v + y0) of the original."""
    W, H = camera.width, camera.height
    p = points_cam[points_cam[:, 2] > 1e-3]
    if len(p) == 0:
        return camera, 0, 0
    uv = project(p, camera.K)
    pad_x, pad_y = (max_factor - 1) / 2 * W, (max_factor - 1) / 2 * H
    x0 = int(np.floor(max(min(0.0, uv[:, 0].min() - 2), -pad_x)))
    y0 = int(np.floor(max(min(0.0, uv[:, 1].min() - 2), -pad_y)))
    x1 = int(np.ceil(min(max(W - 1.0, uv[:, 0].max() + 2), W - 1 + pad_x)))
    y1 = int(np.ceil(min(max(H - 1.0, uv[:, 1].max() + 2), H - 1 + pad_y)))
    return camera.cropped(x0, y0, x1 - x0 + 1, y1 - y0 + 1), x0, y0


def gt_info_entry(amodal: np.ndarray, visib: np.ndarray, depth: np.ndarray | None = None,
                  px_count_all: int | None = None, bbox_obj: list | None = None) -> dict:
    """One ``scene_gt_info`` entry. ``px_count_all`` / ``bbox_obj`` override the in-image values for truncated
    objects (computed on an enlarged render)."""
    n_all = count(amodal) if px_count_all is None else int(px_count_all)
    n_vis = count(visib)
    n_valid = count(amodal & (depth > 0)) if depth is not None else count(amodal)
    return {
        "bbox_obj": mask_bbox(amodal) if bbox_obj is None else [int(x) for x in bbox_obj],
        "bbox_visib": mask_bbox(visib),
        "px_count_all": n_all,
        "px_count_valid": n_valid,
        "px_count_visib": n_vis,
        "visib_fract": float(n_vis / n_all) if n_all > 0 else 0.0,
    }
