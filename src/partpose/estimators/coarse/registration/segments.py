"""A second hypothesis source for the mask-free search: point-pair-feature voting inside image segments.

The global PPF search (``maskfree``) votes with reference points spread over the whole scene, so a part whose
visible surface is small or half hidden gets few votes and no cluster near its pose (the LM-O egg box under a toy
car: none within 30 degrees of it among 64 clusters). Here the above-table pixels are cut into segments at depth and colour
edges (connected components of the pixels between edges), and the voting is repeated per segment with pairs inside
the segment only (instead of every scene point within d of the reference) -- each segment's heaviest clusters are
then refined and scored like the global ones. The segments come from edges of the RGB-D image, not a network; a
segmentation network's masks would go through the masked pipeline instead.

It only runs for the objects whose best mask-free score is weak (``below_score``), over the largest segments of a
plausible size that the confidently found objects do not already explain. All mm, camera frame; labels (H, W) int32
with 0 = no segment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.estimators.base import Observation
from partpose.geometry.camera import project


@dataclass(frozen=True)
class SegmentConfig:
    """Segment search (``MaskFreeConfig.segments``)."""

    enabled: bool = True
    below_score: float = 0.3  # objects whose best mask-free score is below this are searched per segment too ...
    explain_score: float = 0.3  # ... in segments not explained by the poses of objects scoring at least this
    explained_frac: float = 0.5  # a segment with this fraction of its pixels explained by such a pose is skipped
    colour_edge: float = 6.0  # CIE Lab difference between 4-neighbours (after a blur) that cuts segments
    depth_edge_frac: float = 0.012  # depth jump between 4-neighbours, as a fraction of the depth, that cuts them
    blur_px: int = 5  # Gaussian blur of the RGB image before the colour edges (Kinect noise)
    min_voxels: int = 6  # segments with fewer PPF voxels (0.07 d) are not searched
    max_extent_frac_d: float = 1.3  # ... nor those whose 5-95 % extent exceeds this x d (a larger surface)
    max_segments: int = 10  # the largest this many remaining segments per object
    clusters: int = 2  # heaviest pose clusters per segment refined by ICP and scored
    max_refs: int = 80  # reference points per segment


def above_table_mask(scene_points: np.ndarray, camera, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: pixels of the search-region points (N, 3) mm (the scene's points above the table), holes of the
    2 mm voxelisation closed."""
    import cv2

    h, w = shape
    m = np.zeros((h, w), np.uint8)
    if len(scene_points):
        uv = np.round(project(np.asarray(scene_points, np.float64), camera.K)).astype(np.int64)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        m[uv[ok, 1], uv[ok, 0]] = 1
    return cv2.morphologyEx(m, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)).astype(bool)


def segment_image(observation: Observation, region: np.ndarray, config: SegmentConfig = SegmentConfig()) -> np.ndarray:
    """Connected components (4-connected) of the ``region`` (H, W) bool pixels with depth that lie on no depth
    edge (jump > ``depth_edge_frac`` x depth) and, with RGB, no colour edge (Lab difference > ``colour_edge``).
    Returns labels (H, W) int32, 0 outside every segment."""
    import cv2

    z = np.asarray(observation.depth, np.float32)
    edge = np.zeros(z.shape, bool)
    for ax in (0, 1):
        dz = np.abs(np.diff(z, axis=ax, prepend=np.take(z, [0], axis=ax)))
        edge |= dz > config.depth_edge_frac * z
    if observation.image is not None:
        k = config.blur_px | 1
        img = cv2.GaussianBlur(observation.image, (k, k), 0).astype(np.float32) / 255.0
        lab = cv2.cvtColor(img, cv2.COLOR_RGB2Lab)
        for ax in (0, 1):
            dc = np.linalg.norm(np.diff(lab, axis=ax, prepend=np.take(lab, [0], axis=ax)), axis=-1)
            edge |= dc > config.colour_edge
    keep = region & (z > 0) & ~edge
    _, labels = cv2.connectedComponents(keep.astype(np.uint8), connectivity=4)
    return labels.astype(np.int32)


def point_labels(points: np.ndarray, labels: np.ndarray, camera) -> np.ndarray:
    """The segment label (N,) of each camera-frame point (N, 3) mm: its pixel's label, or, on a 1-px edge between
    segments, a neighbouring one (3 x 3 max); 0 outside the image or every segment."""
    import cv2

    filled = cv2.dilate(labels.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int32)
    filled = np.where(labels > 0, labels, filled)
    h, w = labels.shape
    uv = np.round(project(np.asarray(points, np.float64), camera.K)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    out = np.zeros(len(points), np.int32)
    out[ok] = filled[uv[ok, 1], uv[ok, 0]]
    return out


def explained_pixels(renderer, poses, depth: np.ndarray, camera, taus) -> np.ndarray:
    """(H, W) bool: pixels where one of ``poses`` [(key, cam_from_obj)] renders within its ``taus`` [mm] of the
    observed ``depth`` -- the surface those poses account for."""
    out = np.zeros(depth.shape, bool)
    for (key, pose), tau in zip(poses, taus):
        rd, roi = renderer.render_depth_roi(key, pose, camera, stride=1)
        if rd is None:
            continue
        u0, v0, w, h = roi
        obs = depth[v0 : v0 + h, u0 : u0 + w]
        hh, ww = obs.shape
        rd = rd[:hh, :ww]
        out[v0 : v0 + hh, u0 : u0 + ww] |= (rd > 0) & (obs > 0) & (np.abs(obs - rd) < tau)
    return out


def candidate_segments(points: np.ndarray, point_label: np.ndarray, labels: np.ndarray, explained: np.ndarray | None,
                       diameter: float, config: SegmentConfig = SegmentConfig()) -> list[np.ndarray]:
    """Indices into ``points`` (N, 3) of each segment worth a search for a part of ``diameter`` mm: at least
    ``min_voxels`` points, a 5-95 % extent up to ``max_extent_frac_d`` x d, less than ``explained_frac`` of its
    pixels ``explained`` (H, W) bool; the ``max_segments`` largest (by pixels), largest first."""
    found = []
    if not len(points):
        return found
    n_px = np.bincount(labels.ravel())
    n_ex = np.bincount(labels[explained], minlength=len(n_px)) if explained is not None else np.zeros_like(n_px)
    order = np.argsort(point_label, kind="stable")
    ls, starts = np.unique(point_label[order], return_index=True)
    for lab, idx in zip(ls, np.split(order, starts[1:])):
        if lab <= 0 or len(idx) < config.min_voxels or n_ex[lab] >= config.explained_frac * n_px[lab]:
            continue
        P = points[idx]
        if np.linalg.norm(np.percentile(P, 95, axis=0) - np.percentile(P, 5, axis=0)) > config.max_extent_frac_d * diameter:
            continue
        found.append((int(n_px[lab]), int(lab), idx))
    found.sort(key=lambda q: (-q[0], q[1]))
    return [idx for _, _, idx in found[: config.max_segments]]
