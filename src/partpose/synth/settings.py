"""What a synthetic dataset contains: :class:`SynthSettings` (recorded in ``synth_config.json``), the default camera.

A dataset is a pure function of its settings (and the models), so a run can be resumed and checked against
the recorded config (``synth.writer.check_or_write_config``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from partpose.errors import InputError
from partpose.geometry.camera import Camera

#: LM-O / Linemod Kinect intrinsics (the default camera).
LMO_CAMERA = {"fx": 572.4114, "fy": 573.57043, "cx": 325.2611, "cy": 242.04899, "width": 640, "height": 480}
SCENES = ("flying", "bin", "table", "paste")
#: Settings that exist only for ``scene="paste"`` (left out of other scenes' synth_config.json).
PASTE_FIELDS = ("paste_bank", "paste_scale", "paste_blends", "real_crops", "real_fraction")


@dataclass(frozen=True)
class SynthSettings:
    """Everything that defines the dataset's content (recorded in ``synth_config.json``)."""

    scene: str = "flying"
    seed: int = 0
    width: int = 640
    height: int = 480
    camera: dict = field(default_factory=lambda: dict(LMO_CAMERA))
    images_per_scene: int = 1000
    views_per_scene: int = 10  # bin/table: camera views per physics arrangement
    parts_per_scene: int = 10  # bin/table: part instances per arrangement (flying: each part once)
    distractors: tuple[int, int] = (0, 3)
    distance_mm: tuple[float, float] | None = None  # None: from the parts' size and the intrinsics
    render_faces: int = 3000  # decimate parts to this many triangles for rendering (0 = full meshes)
    stereo_baseline_mm: float = 0.0  # > 0: also write rgb_right/ (rectified pair, right camera at +x)
    depth_noise: bool = False  # also write depth_noisy/ (consumer RGB-D noise + dropouts)
    rgb_ext: str = ".jpg"
    backgrounds: str | None = None  # folder of photos; else procedural backgrounds
    split: str = "train_synth"
    # scene "paste": crops per part rendered for the crop bank, scale range, blend modes, real crops (JSON list,
    # see synth/paste.py load_crops) and the fraction of pastes taken from them
    paste_bank: int = 16
    paste_scale: tuple[float, float] = (0.8, 1.25)
    paste_blends: tuple[str, ...] = ("none", "gaussian", "poisson")
    real_crops: str | None = None
    real_fraction: float = 0.5

    def validate(self) -> None:
        if self.scene not in SCENES:
            raise InputError(f"--scene must be one of {', '.join(SCENES)}, got {self.scene!r}")
        if self.width < 16 or self.height < 16:
            raise InputError(f"image size {self.width}x{self.height} is too small")
        if self.rgb_ext not in (".jpg", ".png"):
            raise InputError("rgb format must be .jpg or .png")
        if self.views_per_scene <= 0 or self.parts_per_scene <= 0:
            raise InputError("views and parts per scene must be positive")
        if self.scene == "paste":
            self.paste_config().validate()
            if self.stereo_baseline_mm > 0:
                raise InputError("--scene paste makes no stereo pairs (a pasted crop has no right view)")
            if self.paste_bank <= 0:
                raise InputError("--paste-bank must be positive")

    def paste_config(self):
        from partpose.synth.paste import PasteConfig

        return PasteConfig(scale=tuple(self.paste_scale), blends=tuple(self.paste_blends))

    def camera_obj(self) -> Camera:
        cam = Camera.from_dict(self.camera)
        if (cam.width, cam.height) != (self.width, self.height):
            sx, sy = self.width / cam.width, self.height / cam.height
            cam = cam.scaled(sx, sy)
            cam = Camera(cam.K, self.width, self.height)
        return cam

    def unit_size(self) -> int:
        return 1 if self.scene in ("flying", "paste") else self.views_per_scene

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["distractors"] = list(self.distractors)
        d["distance_mm"] = list(self.distance_mm) if self.distance_mm else None
        if self.scene != "paste":  # keeps configs of datasets made before paste existed resumable
            for k in PASTE_FIELDS:
                d.pop(k)
        else:
            d["paste_scale"] = list(self.paste_scale)
            d["paste_blends"] = list(self.paste_blends)
        return d
