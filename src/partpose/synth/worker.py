"""One synthetic-data worker: renders, annotates and writes the images of a unit (one GL context per worker).

``Worker.make_unit`` makes the images of one unit (``synth.engine`` explains units): the scene from
``synth.scenes``, the render with random lighting and background, the BOP annotations (``synth.annotate``), the
sensor noise (``synth.randomize``) and the files (``synth.writer.SplitLayout``); ``scene="paste"`` pastes crops
of a per-worker crop bank (``synth.paste``) instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from partpose.errors import InputError
from partpose.geometry.pose import Pose
from partpose.synth.scenes import SceneSampler
from partpose.synth.settings import SynthSettings

BANK_SUPERSAMPLE = 2  # paste crop bank: render crops at this multiple of the image resolution


@dataclass
class WorkerSpec:
    """What a worker process needs (pickled once per worker)."""

    settings: SynthSettings
    out: str
    models: list  # render copies (ObjectModel)
    hulls: dict  # obj_id -> convex hull (m), bin/table only
    models_dir: str


class Worker:
    """Makes images: owns one Renderer (GL context) and, for bin/table, one pybullet client."""

    def __init__(self, spec: WorkerSpec):
        from partpose.render.renderer import Renderer
        from partpose.synth.meshes import floor_models, primitive_models
        from partpose.synth.randomize import NoiseBank, RandomizationConfig
        from partpose.synth.sampling import distance_range_for
        from partpose.synth.writer import SplitLayout

        s = spec.settings
        self.s = s
        self.cam = s.camera_obj()
        self.layout = SplitLayout(spec.out, s.split, s.images_per_scene, rgb_ext=s.rgb_ext)
        self.renderer = Renderer(s.width, s.height)
        self.sink = None  # dict: collect encoded files instead of writing them (Ray workers)
        self.models = {m.obj_id: m for m in spec.models}
        self.obj_ids = sorted(self.models)
        for m in spec.models:
            self.renderer.add_model(m)
        for k, m in {**primitive_models(), **(floor_models() if s.scene in ("bin", "table") else {})}.items():
            self.renderer.add_model(m, key=k)
        self.floor_keys = [k for k in self.renderer.keys if isinstance(k, str) and k.startswith("_floor")]
        self.diam = {o: float(m.info.get("diameter", 100.0)) for o, m in self.models.items()}
        self.dmed = float(np.median(list(self.diam.values())))
        self.dist = tuple(s.distance_mm) if s.distance_mm else distance_range_for(self.cam, list(self.diam.values()))
        self.noise = NoiseBank(s.width, s.height)
        self.rcfg = RandomizationConfig()
        self.physics = None
        self.bank: dict = {}
        self.real: dict = {}
        if s.scene == "paste":
            self.paste_cfg = s.paste_config()
            if s.real_crops:
                from partpose.synth.paste import load_crops

                for c in load_crops(s.real_crops, self.models):
                    self.real.setdefault(c.obj_id, []).append(c)
        if s.scene in ("bin", "table"):
            from partpose.synth.physics import PhysicsScenes

            self.physics = PhysicsScenes(spec.hulls)
        self.photos = None
        if s.backgrounds:
            from partpose.synth.backgrounds import PhotoBackgrounds

            self.photos = PhotoBackgrounds(s.backgrounds)
        self.scenes = SceneSampler(s, self.cam, self.obj_ids, self.diam, self.dmed, self.dist, self.floor_keys,
                                   self.physics)

    # ---- cut and paste -----------------------------------------------------------------------------
    def _bank_crop(self, obj_id: int, k: int):
        """Crop ``k`` of part ``obj_id`` in the crop bank: the part alone at a random rotation and distance on the
        optical axis, own random lighting (made on first use; a pure function of seed, part and k)."""
        from partpose.synth.paste import crop_from_render, model_points
        from partpose.synth.randomize import sample_lighting
        from partpose.synth.sampling import STREAM_CROP, image_rng, random_rotation

        key = (obj_id, k)
        if key not in self.bank:
            rng = image_rng(self.s.seed, obj_id * 1_000_003 + k, STREAM_CROP)
            R = random_rotation(rng)
            z = float(rng.uniform(*self.dist))
            light = sample_lighting(rng, 1, self.rcfg)
            pts, ctr = model_points(self.models[obj_id])
            crop = None
            # rendered at BANK_SUPERSAMPLE x the resolution (another camera: still exact), so that the pasted
            # mask, resampled once, is closer to the silhouette's pixel-centre coverage
            cam2 = self.cam.scaled(BANK_SUPERSAMPLE)
            for _ in range(6):  # too close to fit in the image: farther
                t = np.array([0.0, 0.0, z]) - R @ ctr
                out = self.renderer.render([(obj_id, Pose(R, t))], cam2, rgb=True, depth=True, masks=True,
                                           lights=light)
                crop = crop_from_render(obj_id, out.rgb, out.masks_amodal[0], cam2.K, Pose(R, t), out.depth,
                                        pts, ctr)
                if crop is not None:
                    break
                z *= 1.4
            if crop is None:
                raise InputError(f"part {obj_id} does not fit in a {self.s.width}x{self.s.height} image")
            self.bank[key] = crop
        return self.bank[key]

    def paste_image(self, index: int, rng) -> dict:
        from partpose.synth.backgrounds import background
        from partpose.synth.paste import paste, sample_placement
        from partpose.synth.randomize import sensor_depth, sensor_rgb

        s, cam = self.s, self.cam
        n = int(rng.integers(max(1, s.parts_per_scene // 2), s.parts_per_scene + 1))
        crops = []
        for o in rng.choice(self.obj_ids, size=n):
            o = int(o)
            real = self.real.get(o)
            if real and rng.random() < s.real_fraction:
                crops.append(real[int(rng.integers(len(real)))])
            else:
                crops.append(self._bank_crop(o, int(rng.integers(s.paste_bank))))
        bg = self.photos.sample(rng, s.width, s.height) if self.photos is not None and rng.random() < 0.7 else \
            background(rng, s.width, s.height)
        # centres clustered (random centre and spread, as flying scenes) so that pastes occlude each other
        m = self.paste_cfg.margin
        cu, cv = rng.uniform(0.3, 0.7) * cam.width, rng.uniform(0.3, 0.7) * cam.height
        spread = rng.uniform(0.06, 0.25)
        pls = []
        for c in crops:
            uv = (float(np.clip(cu + rng.normal(0, spread * cam.width), m * cam.width, (1 - m) * cam.width)),
                  float(np.clip(cv + rng.normal(0, spread * cam.height), m * cam.height, (1 - m) * cam.height)))
            pls.append(sample_placement(c, cam, rng, self.paste_cfg, uv))
        res = paste(bg, crops, cam, rng, self.paste_cfg, placements=pls)
        rgb = sensor_rgb(res.rgb, rng, self.noise, self.rcfg)
        extras = {"depth_noisy": sensor_depth(res.depth, rng, self.noise)} if s.depth_noise else {}
        sid, im = self.layout.ids(index)
        self.layout.write_image(sid, im, rgb, res.depth, res.masks_amodal, res.masks_visib, extras, sink=self.sink)
        return {
            "index": index, "scene_id": sid, "im_id": im, "cam_K": cam.K.tolist(), "width": cam.width,
            "height": cam.height, "camera_extra": {}, "gt_info": res.gt_info,
            "instances": [(int(k), p.R.reshape(-1).tolist(), p.t.tolist()) for k, p in res.instances],
        }

    # ---- one image ---------------------------------------------------------------------------------
    def _amodal_full(self, key, pose: Pose, mask: np.ndarray):
        """px_count_all and bbox_obj of a truncated object, from a render in an enlarged image."""
        from partpose.synth.annotate import count, enlarged_camera, mask_bbox

        m = self.models[key]
        big, x0, y0 = enlarged_camera(self.cam, pose.apply(m.vertices))
        if big is self.cam:
            return count(mask), mask_bbox(mask)
        full = self.renderer.render([(key, pose)], big, rgb=False, depth=False, masks=True).masks_amodal[0]
        return count(full), mask_bbox(full, x0, y0)

    def render_image(self, index: int, rng, parts, others) -> dict:
        from partpose.synth.annotate import gt_info_entry, touches_border
        from partpose.synth.backgrounds import background
        from partpose.synth.randomize import sample_lighting, sensor_depth, sensor_rgb

        s, cam = self.s, self.cam
        instances = list(parts) + [(k, T) for k, T, _ in others]
        light = sample_lighting(rng, len(instances), self.rcfg, n_parts=len(parts))
        cols = list(light.instance_colors or [None] * len(parts))[:len(parts)] + [c for _, _, c in others]
        light.instance_colors = cols
        bg = self.photos.sample(rng, s.width, s.height) if self.photos is not None and rng.random() < 0.7 else \
            background(rng, s.width, s.height)
        out = self.renderer.render(instances, cam, rgb=True, depth=True, masks=True, lights=light, background=bg)
        n = len(parts)
        amodal = out.masks_amodal[:n]
        visib = [out.masks_visib[i] & amodal[i] for i in range(n)]
        infos = []
        for i, (key, pose) in enumerate(parts):
            if touches_border(amodal[i]):
                n_all, box = self._amodal_full(key, pose, amodal[i])
                infos.append(gt_info_entry(amodal[i], visib[i], out.depth, n_all, box))
            else:
                infos.append(gt_info_entry(amodal[i], visib[i], out.depth))
        rgb = sensor_rgb(out.rgb, rng, self.noise, self.rcfg)
        extras = {}
        cam_extra = {}
        if s.stereo_baseline_mm > 0:
            b = float(s.stereo_baseline_mm)
            right_from_left = Pose(np.eye(3), [-b, 0.0, 0.0])
            inst_r = [(k, right_from_left.matrix @ (p.matrix if isinstance(p, Pose) else p)) for k, p in instances]
            for lt in light.lights:
                lt.position = tuple(np.asarray(lt.position) - [b, 0, 0])
            bg_r = np.roll(bg, -int(round(cam.fx * b / np.mean(self.dist))), axis=1)
            out_r = self.renderer.render(inst_r, cam, rgb=True, depth=False, masks=False, lights=light,
                                         background=bg_r)
            extras["rgb_right"] = sensor_rgb(out_r.rgb, rng, self.noise, self.rcfg)
            cam_extra["stereo_baseline_mm"] = b
        if s.depth_noise:
            extras["depth_noisy"] = sensor_depth(out.depth, rng, self.noise)
        sid, im = self.layout.ids(index)
        self.layout.write_image(sid, im, rgb, out.depth, amodal, visib, extras, sink=self.sink)
        return {
            "index": index, "scene_id": sid, "im_id": im, "cam_K": cam.K.tolist(), "width": cam.width,
            "height": cam.height, "camera_extra": cam_extra, "gt_info": infos,
            "instances": [(int(k), p.R.reshape(-1).tolist(), p.t.tolist()) for k, p in parts],
        }

    def make_unit(self, unit: int, todo: list[int]) -> list[dict]:
        """Images ``todo`` (dataset indices) of unit ``unit``."""
        from partpose.synth.sampling import image_rng

        recs = []
        if self.s.scene == "paste":
            return [self.paste_image(index, image_rng(self.s.seed, index)) for index in todo]
        if self.s.scene == "flying":
            for index in todo:
                rng = image_rng(self.s.seed, index)
                parts, others = self.scenes.flying(rng)
                recs.append(self.render_image(index, rng, parts, others))
            return recs
        bodies, cont, look = self.scenes.arrangement(unit)
        for index in todo:
            rng = image_rng(self.s.seed, index)
            parts, others = self.scenes.view(rng, bodies, cont, look)
            recs.append(self.render_image(index, rng, parts, others))
        return recs

    def make_unit_files(self, unit: int, todo: list[int]) -> tuple[list[dict], dict]:
        """Like ``make_unit`` but returns the encoded files ``{path relative to the dataset root: bytes}`` instead
        of writing them (workers without access to the output folder, e.g. Ray tasks on other machines)."""
        self.sink = {}
        try:
            recs = self.make_unit(unit, todo)
            return recs, self.sink
        finally:
            self.sink = None

