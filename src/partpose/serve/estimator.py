"""The small estimator protocol the service is written against, so that any estimator plugs in.

An estimator is any object with ``estimate(observation, catalog)`` returning something with ``poses``
(list of ``Pose`` cam_from_obj, mm), ``obj_ids`` and ``scores`` (the ``PoseEstimates`` of
``partpose.estimators``); ``extras`` is ignored here. Optional hooks: ``warmup(catalog)`` (called once at start
instead of the default dummy call), ``make_observation(rgb, depth, camera)`` (when the estimator wants its own
observation type) and ``name``.

``load_estimator("package.module:Factory")`` or ``load_estimator("path/to/file.py:Factory")`` builds one from a
spec; ``Factory`` is called with ``catalog=`` when it accepts it, else with no argument.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from partpose.errors import InputError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose

#: Tried in order by ``load_estimator("auto")``: the shipped monocular keypoint estimator.
DEFAULT_ESTIMATOR_SPECS = ("partpose.estimators.keypoint:KeypointPoseEstimator.from_weights",)


@dataclass(frozen=True, eq=False)
class _FallbackObservation:
    """Same fields as ``partpose.estimators.base.Observation``, used only where that module is missing."""

    image: np.ndarray
    camera: Camera
    depth: np.ndarray | None = None


def observation_type():
    try:
        from partpose.estimators.base import Observation

        return Observation
    except ImportError:
        return _FallbackObservation


@runtime_checkable
class Estimator(Protocol):
    def estimate(self, observation: Any, catalog: Any) -> Any: ...


@dataclass(frozen=True, eq=False)
class Detection:
    obj_id: int
    score: float
    cam_from_obj: Pose


def estimator_name(est) -> str:
    return str(getattr(est, "name", None) or type(est).__name__)


def make_observation(est, rgb: np.ndarray, depth: np.ndarray | None, camera: Camera):
    hook = getattr(est, "make_observation", None)
    if callable(hook):
        return hook(rgb, depth, camera)
    return observation_type()(image=rgb, camera=camera, depth=depth)


def normalize_estimates(result, catalog=None) -> list[Detection]:
    """``PoseEstimates``-like (``poses``, ``obj_ids``, ``scores``) or a list of such per-detection objects ->
    finite ``Detection`` list sorted by score (best first). Non-finite poses/scores are dropped."""
    if result is None:
        return []
    if hasattr(result, "poses"):
        poses = list(result.poses)
        ids = list(getattr(result, "obj_ids", [0] * len(poses)))
        scores = getattr(result, "scores", None)
        scores = [1.0] * len(poses) if scores is None else list(np.asarray(scores, dtype=np.float64).reshape(-1))
        items = zip(ids, scores, poses, strict=False)
    else:  # iterable of objects/dicts with obj_id, score, cam_from_obj
        items = []
        for d in result:
            get = d.get if isinstance(d, dict) else lambda k, _d=d: getattr(_d, k)
            items.append((get("obj_id"), get("score"), get("cam_from_obj")))
    out = []
    for oid, score, pose in items:
        if pose is None:
            continue
        if not isinstance(pose, Pose):
            try:
                pose = Pose.from_matrix(np.asarray(pose, dtype=np.float64))
            except InputError:
                continue
        score = float(score)
        if not math.isfinite(score):
            continue
        out.append(Detection(int(oid), score, pose))
    out.sort(key=lambda d: -d.score)
    return out


def _load_attr(spec: str):
    if ":" not in spec:
        raise InputError(f"estimator spec {spec!r} must look like 'package.module:Name' or 'file.py:Name'")
    mod_name, attr = spec.rsplit(":", 1)
    if mod_name.endswith(".py"):
        path = Path(mod_name)
        if not path.is_file():
            raise InputError(f"estimator file {path} not found")
        name = f"partpose_user_estimator_{path.stem}"
        modspec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(modspec)
        sys.modules[name] = mod  # dataclasses and pickling look the module up by name
        modspec.loader.exec_module(mod)
    else:
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as e:
            raise InputError(f"estimator module {mod_name!r} not found ({e})") from None
    obj = mod
    for part in attr.split("."):  # "Class.from_weights" allowed
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise InputError(f"estimator module {mod_name!r} has no {attr!r}") from None
    return obj


def load_estimator(spec: str = "auto", catalog=None):
    """Build the estimator named by ``spec`` (see module doc); ``"auto"`` = the shipped keypoint estimator."""
    if spec == "auto":
        errors = []
        for s in DEFAULT_ESTIMATOR_SPECS:
            try:
                return load_estimator(s, catalog)
            except Exception as e:  # missing module or weights: report them all
                errors.append(f"{s}: {type(e).__name__}: {e}")
        raise InputError("no default estimator available (" + "; ".join(errors) + "); pass --estimator MODULE:NAME")
    factory = _load_attr(spec)
    if not callable(factory):
        est = factory
    else:
        try:
            params = inspect.signature(factory).parameters
        except (TypeError, ValueError):
            params = {}
        est = factory(catalog=catalog) if "catalog" in params else factory()
    if not callable(getattr(est, "estimate", None)):
        raise InputError(f"{spec}: {type(est).__name__} has no estimate(observation, catalog) method")
    return est
