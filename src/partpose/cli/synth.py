"""``partpose synth --models DIR --out DIR --images N``: synthetic BOP training data from CAD models."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = "Render a BOP-format synthetic training set (flying / bin / table / cut-and-paste scenes, domain randomisation)."


@dataclass(frozen=True)
class Config:
    models: Path = arg(help="folder of part meshes in mm (e.g. a BOP models/ folder)")
    out: Path = arg(help="output dataset folder (created; an existing one is resumed)")
    images: int = arg(1000, help="number of images in total (a rerun makes only the missing ones)")
    seed: int = arg(0, help="random seed; the dataset is a function of the seed and the settings")
    scene: str = arg("flying", help="scene kind (paste: crops pasted on backgrounds, exact poses)",
                      choices=["flying", "bin", "table", "paste"])
    workers: int = arg(1, help="worker processes on this machine")
    camera: Path | None = arg(None, help="intrinsics JSON (BOP camera.json or cam_K/width/height); default LM-O")
    width: int = arg(0, help="image width (0: the camera's); the intrinsics are scaled")
    height: int = arg(0, help="image height (0: the camera's)")
    images_per_scene: int = arg(1000, help="images per BOP scene folder")
    views_per_scene: int = arg(10, help="bin/table: camera views of each physics arrangement")
    parts_per_scene: int = arg(10, help="bin/table: part instances dropped per arrangement")
    distractors: int = arg(3, help="up to this many distractor shapes per scene")
    render_faces: int = arg(3000, help="decimate parts to this many triangles for rendering (0: full meshes)")
    stereo_baseline: float = arg(0.0, help="> 0: also write a rectified right image rgb_right/ (baseline, mm)")
    depth_noise: bool = arg(False, help="also write depth_noisy/ with consumer RGB-D noise and dropouts")
    rgb_format: str = arg("jpg", help="rgb image format", choices=["jpg", "png"])
    backgrounds: Path | None = arg(None, help="folder of background photos (default: procedural backgrounds)")
    paste_bank: int = arg(16, help="paste: rendered crops per part in the crop bank")
    paste_scale: str = arg("0.8,1.25", help="paste: scale range MIN,MAX (limited to 0.5 px of label error)")
    paste_blend: str = arg("none,gaussian,poisson", help="paste: blend modes, chosen per crop")
    real_crops: Path | None = arg(None, help="paste: JSON list of real crops (rgb, mask, obj_id, cam_K, cam_R_m2c, "
                                            "cam_t_m2c; see docs/synth.md)")
    real_fraction: float = arg(0.5, help="paste: fraction of crops taken from --real-crops")
    ray: str | None = arg(None, help="Ray address: 'local' (start one here), 'auto' (join this machine's cluster "
                                     "or start one), host:port; --workers = number of Ray actors")
    sheet: bool = arg(True, help="write contact_sheet.png (first images with GT boxes) and print occlusion")


def settings_from(config: Config):
    from partpose.geometry.camera import Camera
    from partpose.synth.engine import LMO_CAMERA, SynthSettings

    cam = Camera.from_json(config.camera) if config.camera else Camera.from_dict(LMO_CAMERA)
    cam_d = {"cam_K": cam.K.reshape(-1).tolist(), "width": cam.width, "height": cam.height}
    return SynthSettings(
        scene=config.scene, seed=config.seed, width=config.width or cam.width, height=config.height or cam.height,
        camera=cam_d, images_per_scene=config.images_per_scene, views_per_scene=config.views_per_scene,
        parts_per_scene=config.parts_per_scene, distractors=(0, max(0, config.distractors)),
        render_faces=config.render_faces, stereo_baseline_mm=config.stereo_baseline, depth_noise=config.depth_noise,
        rgb_ext="." + config.rgb_format, backgrounds=str(config.backgrounds) if config.backgrounds else None,
        paste_bank=config.paste_bank, paste_scale=_pair(config.paste_scale, "--paste-scale"),
        paste_blends=tuple(b.strip() for b in config.paste_blend.split(",") if b.strip()),
        real_crops=str(Path(config.real_crops).resolve()) if config.real_crops else None,
        real_fraction=config.real_fraction,
    )


def _pair(text: str, name: str) -> tuple[float, float]:
    from partpose.errors import InputError

    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise InputError(f"{name} must be MIN,MAX, got {text!r}") from None
    return a, b


def main(config: Config) -> int:
    from rich.console import Console

    from partpose.synth.engine import generate
    from partpose.synth.report import contact_sheet, occlusion_histogram

    console = Console()
    settings = settings_from(config)
    rep = generate(config.models, config.out, config.images, settings, workers=config.workers,
                   ray_address=config.ray)
    console.print(f"made {rep.made} images ({rep.skipped} already there) in {rep.seconds:.1f} s: "
                  f"{rep.images_per_s:.2f} images/s ({rep.steady_images_per_s:.2f} after start-up); "
                  f"model preparation {rep.setup_seconds:.1f} s")
    if config.sheet:
        hist = occlusion_histogram(config.out, settings.split)
        console.print(hist)
        path = contact_sheet(config.out, settings.split)
        if path:
            console.print(f"contact sheet: {path}")
    return 0
