"""The one registry of named presets: each declares its stages, what it needs (depth, trained networks) and its
status measured on the dev set; ``partpose predict --help`` and ``partpose info --methods`` print
:func:`methods_table`.

A preset is a factory ``factory(catalog, weights=None, **overrides) -> Pipeline`` (``factories.py``);
:func:`make_pipeline` builds one by name. :func:`register_preset` adds a preset at run time (tests, plug-ins).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

from partpose.errors import InputError
from partpose.estimators.pipeline import Pipeline, WorkingRange
from partpose.estimators.presets import factories as f


@dataclass(frozen=True)
class Preset:
    """A named pipeline. ``factory(catalog, weights=None, **overrides) -> Pipeline``; ``needs_depth`` /
    ``needs_rgb``: what the observation must carry; ``known_answer``: the preset whose conformance-test fixture
    (tests/estimators/test_pipeline.py) this one is checked with (itself when empty), e.g. ``"rgb-dense"`` for a
    refined dense preset whose factory forwards the overrides (``network=``...) to the dense factory. ``stages``:
    detect -> coarse -> refine -> verify in words; ``networks``: the trained networks it runs (empty: none);
    ``shipped``: whether their weights come with partpose (else ``--weights``); ``status``: one line measured on
    the dev set (README, docs/)."""

    name: str
    factory: Callable[..., Pipeline]
    description: str
    needs_depth: bool = False
    needs_rgb: bool = True
    known_answer: str = ""
    stages: str = ""
    networks: tuple[str, ...] = ()
    shipped: bool = True
    status: str = ""

    @property
    def needs(self) -> str:
        """What to give the preset, in words: the image(s) and the networks' weights."""
        image = "depth" if self.needs_depth else "RGB"
        if not self.networks:
            return f"{image}, no network"
        return f"{image}, {' + '.join(self.networks)}" + ("" if self.shipped else " (--weights)")


_REFINE_RGB = "refine (region + edges) -> verify"
_NOTHING = "returns nothing confident today"
_WHERE = "its CPU-trained net learns where, not how a part is turned"
#: The method names of earlier releases: using one is an error that names its preset.
RETIRED = {"keypoint": "rgb-keypoint", "dense": "rgb-dense", "registration": "rgbd-registration"}
_BUILTIN = (
    Preset("rgbd-registration+refine", f.refined(f.rgbd_registration, verify_options=f.RGBD_VERIFY),
           "rgbd-registration, then region + depth refinement and verification", needs_depth=True, needs_rgb=False, known_answer="rgbd-registration",
           stages="CAD-to-depth registration (PPF + ICP) -> refine (region + depth) -> verify",
           status="frame: 7/8 right; 7 returned as confident, all right; 0 wrong returned"),
    Preset("rgbd-registration", f.rgbd_registration, "RGB-D: CAD-model registration on depth (PPF + ICP), no network",
           needs_depth=True, needs_rgb=False, stages="CAD-to-depth registration (PPF + ICP); no verifier",
           status="frame: 7/8 right; the miss is returned unmarked (no confidence)"),
    Preset("rgb-dense+refine", f.refined(f.rgb_dense, edges=True), "rgb-dense, then region refinement and "
           "verification", known_answer="rgb-dense", networks=("keypoint net", "dense net"),
           stages=f"keypoint-net boxes -> dense correspondences + Patch-PnP -> {_REFINE_RGB}",
           status=f"{_NOTHING} ({_WHERE}; dev 0.007)"),
    Preset("rgb-dense", f.rgb_dense, "RGB: keypoint-network boxes + dense-correspondence network (Patch-PnP)",
           networks=("keypoint net", "dense net"), stages="keypoint-net boxes -> dense correspondences + Patch-PnP",
           status="dev 0.011; unverified: poses 1-6 d off are returned as answers"),
    Preset("rgb-template+refine", f.rgb_template_refined, "RGB: keypoint-network boxes -> template search, top-k "
           "distinct rotations per box -> region refinement -> the verifier picks", known_answer="rgb-template",
           networks=("keypoint net",),
           stages=f"keypoint-net boxes -> template search (training-free) -> {_REFINE_RGB}",
           status=f"{_NOTHING} (dev 0.044, 4.2 s/image)"),
    Preset("rgb-template-detector+refine", f.rgb_template_detector_refined, "RGB: part-detector boxes -> template "
           "search, top-k distinct rotations per box -> region refinement -> the verifier picks",
           known_answer="rgb-template", networks=("part detector",),
           stages=f"part-detector boxes -> template search (training-free) -> {_REFINE_RGB}",
           status=f"{_NOTHING} (dev 0.014)"),
    Preset("rgb-template-both+refine", f.rgb_template_both_refined, "RGB: keypoint-network and part-detector boxes "
           "-> template search per box -> region refinement -> the verifier picks per box",
           known_answer="rgb-template", networks=("keypoint net", "part detector"),
           stages=f"both networks' boxes -> template search per box -> {_REFINE_RGB}",
           status="almost nothing confident today (1 pose, right; dev 0.061, 8.4 s/image)"),
    Preset("rgb-keypoint+refine", f.refined(f.rgb_keypoint, edges=True), "rgb-keypoint, then region refinement and "
           "verification", known_answer="rgb-keypoint", networks=("keypoint net",),
           stages=f"keypoint-net blobs -> keypoint voting + PnP -> {_REFINE_RGB}", status=f"{_NOTHING} ({_WHERE})"),
    Preset("rgb-keypoint", f.rgb_keypoint, "RGB: keypoint-voting network + PnP (shipped LM-O weights)",
           networks=("keypoint net",), stages="keypoint-net blobs -> keypoint voting (PVNet) + PnP",
           status=f"dev 0.000 ({_WHERE})"),
    Preset("yolo-keypoints+refine", f.refined(f.yolo_keypoints, edges=True), "yolo-keypoints, then region refinement "
           "and verification", known_answer="yolo-keypoints", networks=("part detector",),
           stages=f"part detector -> its surface keypoints + EPnP -> {_REFINE_RGB}",
           status="returns no pose today (as yolo-keypoints)"),
    Preset("yolo-keypoints", f.yolo_keypoints, "RGB: part detector with surface keypoints + EPnP (seed 000)",
           networks=("part detector",), stages="part detector -> its surface keypoints + EPnP (seed 000)",
           status="returns no pose today: its keypoint head has not learned (28 px off)"),
    Preset("rgb-keypoint-zoom+refine", f.refined(f.rgb_keypoint_zoom, edges=True), "rgb-keypoint-zoom, then region "
           "refinement and verification", known_answer="rgb-keypoint-zoom", networks=("part detector", "zoom net"),
           shipped=False, stages=f"part-detector boxes -> zoom-in crops -> keypoint voting + PnP -> {_REFINE_RGB}",
           status=f"none shipped; {_NOTHING} (64k-crop network)"),
    Preset("rgb-keypoint-zoom", f.rgb_keypoint_zoom, "RGB: part-detector boxes -> full-resolution zoom-in crops -> "
           "keypoint voting + PnP (no shipped weights yet: --weights)", networks=("part detector", "zoom net"),
           shipped=False, stages="part-detector boxes -> full-resolution zoom-in crops -> keypoint voting + PnP",
           status="none shipped; 64k-crop network: dev 0.000, no better than rgb-keypoint"),
)
_PRESETS: dict[str, Preset] = {p.name: p for p in _BUILTIN}


def register_preset(name: str, factory: Callable[..., Pipeline], description: str, *, needs_depth: bool = False,
                    needs_rgb: bool = True, known_answer: str = "", replace: bool = False, **fields) -> Preset:
    """Add a preset (``replace=True`` to overwrite one of the same name); ``fields``: the other :class:`Preset`
    fields (``stages``, ``networks``, ``shipped``, ``status``)."""
    if (name in _PRESETS and not replace) or name in RETIRED:
        raise ValueError(f"preset {name!r} is already registered or retired")
    p = Preset(name, factory, description, needs_depth, needs_rgb, known_answer, **fields)
    _PRESETS[name] = p
    return p


def list_presets() -> list[str]:
    """Names of every registered preset, sorted."""
    return sorted(_PRESETS)


def get_preset(name: str) -> Preset:
    if name in RETIRED:
        new = RETIRED[name]
        raise InputError(f"method {name!r} is gone: use {new!r} ({new}+refine adds refinement and a confidence)")
    if name not in _PRESETS:
        raise InputError(f"unknown method {name!r}; the presets are: {', '.join(sorted(_PRESETS))}")
    return _PRESETS[name]


def methods_table() -> str:
    """Every registered preset in its registry order: method, needs, status, and its stages below (plain text)."""
    rows = [("method", "needs", "status (dev set)")] + [(p.name, p.needs, p.status or "not measured")
                                                         for p in _PRESETS.values()]
    w0, w1 = (max(len(r[i]) for r in rows) for i in (0, 1))
    lines = [f"{rows[0][0]:<{w0}}  {rows[0][1]:<{w1}}  {rows[0][2]}"]
    for p, r in zip(_PRESETS.values(), rows[1:]):
        lines += [f"{r[0]:<{w0}}  {r[1]:<{w1}}  {r[2]}", f"{'':<{w0}}  stages: {p.stages or p.description}"]
    lines.append("frame: the bundled real LM-O RGB-D frame (examples/lmo_mini), right = ADD(-S) within 0.1 d; dev N: "
                 "ADD(-S) 0.1 d recall on the 40 LM-O dev images; networks are shipped unless --weights is named")
    return "\n".join(lines)


def default_preset(has_depth: bool) -> str:
    """The best measured preset for an observation with / without depth (README, docs/refine.md): the verified
    ones, whose confidence refuses the wrong poses that the unverified presets return unmarked (the bundled LM-O
    frame: same 6 of 8 right with depth, both wrong poses refused)."""
    return "rgbd-registration+refine" if has_depth else "rgb-dense+refine"


def set_threads(threads: int | None, torch_too: bool = True) -> None:
    """CPU threads of OpenCV and (``torch_too``, or when it is already imported) torch; None or 0: leave the
    libraries' defaults. A preset without a network does not import torch for this (1.9 s of a cold start)."""
    if threads:
        import sys

        import cv2

        cv2.setNumThreads(int(threads))
        if torch_too or "torch" in sys.modules:
            import torch

            torch.set_num_threads(int(threads))


def make_pipeline(name: str, catalog, weights=None, threads: int | None = None,
                  working_range: WorkingRange | None = None, **overrides) -> Pipeline:
    """The preset ``name`` built for ``catalog`` (weights load on first use); ``overrides`` go to its factory.
    ``working_range`` replaces the default :class:`WorkingRange` (0.1-3 m), the verifier's range included."""
    p = get_preset(name)
    set_threads(threads, torch_too=bool(p.networks))
    pipe = p.factory(catalog, weights=weights, **overrides)
    pipe.name = name
    if working_range is not None:
        pipe.working_range = working_range
        cfg = getattr(pipe.verifier, "config", None)
        if cfg is not None and hasattr(cfg, "min_depth_mm"):  # one range for the verifier's drop and the gate
            pipe.verifier.config = dataclasses.replace(cfg, min_depth_mm=working_range.min_depth_mm,
                                                       max_depth_mm=working_range.max_depth_mm)
    return pipe
