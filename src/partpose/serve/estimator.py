"""What the service serves: a ``base.PoseEstimator`` (``estimate(observation, catalog, detections=None) ->
PoseEstimates``), normally a preset pipeline.

``load_estimator(spec, catalog)``: ``spec`` is ``"auto"`` (as ``partpose predict``: ``rgbd-registration+refine`` for a
request with depth, ``rgb-dense+refine`` without), a preset name (``partpose.estimators.presets.list_presets()``), or
``"package.module:Factory"`` / ``"path/to/file.py:Factory"`` -- ``Factory`` is called with ``catalog=`` when it
accepts it, else with no argument, and must return a ``PoseEstimator``.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import sys
from dataclasses import dataclass
from pathlib import Path

from partpose.errors import InputError
from partpose.estimators.base import Detection2D, Observation, PoseEstimates, PoseEstimator
from partpose.geometry.pose import Pose


@dataclass(frozen=True, eq=False)
class Detection:
    """One pose in a service answer: ``obj_id``, ``score``, ``cam_from_obj`` (mm); ``confident``: the score reaches
    the service's min_score (only confident poses get grasps)."""

    obj_id: int
    score: float
    cam_from_obj: Pose
    confident: bool = True


class ByModality:
    """A ``PoseEstimator`` that runs ``with_depth`` on observations with depth and ``rgb_only`` on the others."""

    def __init__(self, with_depth: PoseEstimator, rgb_only: PoseEstimator, name: str = "auto"):
        self.with_depth, self.rgb_only, self.name = with_depth, rgb_only, name

    def pick(self, observation: Observation) -> PoseEstimator:
        return self.with_depth if observation.has_depth else self.rgb_only

    def prepare(self, catalog=None) -> None:
        """Both estimators' model-side work (``Pipeline.prepare``), where they have it."""
        for est in (self.with_depth, self.rgb_only):
            if hasattr(est, "prepare"):
                est.prepare(catalog)

    def estimate(self, observation: Observation, catalog=None,
                 detections: list[Detection2D] | None = None) -> PoseEstimates:
        return self.pick(observation).estimate(observation, catalog, detections)


def estimator_name(est) -> str:
    return str(getattr(est, "name", None) or type(est).__name__)


def confidence_threshold(est, observation: Observation | None = None) -> float:
    """The score below which ``est``'s poses are not confident: its ``min_score`` (a ``Pipeline``'s verifier
    threshold; 0 for a pipeline without a verifier or an estimator without the attribute); for ``ByModality`` the
    estimator that runs on ``observation`` (the stricter of the two without one)."""
    if isinstance(est, ByModality):
        if observation is None:
            return max(confidence_threshold(est.with_depth), confidence_threshold(est.rgb_only))
        est = est.pick(observation)
    v = getattr(est, "min_score", 0.0)
    return float(v) if isinstance(v, (int, float)) else 0.0


def _load_attr(spec: str):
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


def load_estimator(spec: str = "auto", catalog=None, threads: int | None = None) -> PoseEstimator:
    """Build the estimator named by ``spec`` (see the module doc)."""
    from partpose.estimators.presets import RETIRED, default_preset, get_preset, list_presets, make_pipeline

    if spec == "auto":
        return ByModality(make_pipeline(default_preset(True), catalog, threads=threads),
                          make_pipeline(default_preset(False), catalog, threads=threads),
                          name=f"auto ({default_preset(True)} with depth, else {default_preset(False)})")
    if ":" not in spec:
        if spec in list_presets():
            return make_pipeline(spec, catalog, threads=threads)
        if spec in RETIRED:
            get_preset(spec)  # the InputError naming its new name
        raise InputError(f"estimator {spec!r}: not a preset ({', '.join(list_presets())}) nor "
                         "'package.module:Name' / 'file.py:Name'")
    factory = _load_attr(spec)
    if not inspect.isclass(factory) and (not callable(factory) or isinstance(factory, PoseEstimator)):
        est = factory  # an estimator object itself
    else:
        try:
            params = inspect.signature(factory).parameters
        except (TypeError, ValueError):
            params = {}
        est = factory(catalog=catalog) if "catalog" in params else factory()
    if inspect.isclass(est) or not isinstance(est, PoseEstimator):
        raise InputError(f"{spec}: {type(est).__name__} has no estimate(observation, catalog, detections=None) method")
    return est
