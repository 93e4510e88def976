"""The synthetic data generator: scenes -> renders -> BOP files, in parallel worker processes, resumable.

Work is cut into *units*: one image for ``flying`` scenes, one physics arrangement seen from
``views_per_scene`` cameras for ``bin`` / ``table`` scenes. A unit is a pure function of (settings, seed, unit
index), so the dataset does not depend on the number of workers, on their scheduling or on interruptions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from partpose.errors import InputError, PartposeError
from partpose.geometry.camera import Camera
from partpose.geometry.pose import Pose

#: LM-O / Linemod Kinect intrinsics (the default camera).
LMO_CAMERA = {"fx": 572.4114, "fy": 573.57043, "cx": 325.2611, "cy": 242.04899, "width": 640, "height": 480}
SCENES = ("flying", "bin", "table", "paste")
#: Settings that exist only for ``scene="paste"`` (left out of other scenes' synth_config.json).
BANK_SUPERSAMPLE = 2  # paste crop bank: render crops at this multiple of the image resolution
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


@dataclass
class WorkerSpec:
    """What a worker process needs (pickled once per worker)."""

    settings: SynthSettings
    out: str
    models: list  # render copies (ObjectModel)
    hulls: dict  # obj_id -> convex hull (m), bin/table only
    models_dir: str


# ---------------------------------------------------------------------------------------------------------------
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

    # ---- scenes ------------------------------------------------------------------------------------
    def _flying(self, rng):
        """All parts once, random rotations, clustered in the image so that they overlap; 0-3 flying
        distractor primitives. Returns parts [(obj_id, cam_from_obj)] and others [(key, 4x4, rgb)]."""
        from partpose.synth.meshes import PRIMITIVES
        from partpose.synth.sampling import backproject_pixel, random_rotation

        cam = self.cam
        W, H = cam.width, cam.height
        d0, d1 = self.dist
        zc = rng.uniform(d0, d1)
        cu, cv = rng.uniform(0.3, 0.7) * W, rng.uniform(0.3, 0.7) * H
        spread = rng.uniform(0.06, 0.22)
        parts = []
        for o in rng.permutation(self.obj_ids):
            z = float(np.clip(zc + rng.normal(0, 0.15 * (d1 - d0)), d0, d1))
            u = float(np.clip(cu + rng.normal(0, spread * W), 0, W - 1))
            v = float(np.clip(cv + rng.normal(0, spread * H), 0, H - 1))
            parts.append((int(o), Pose(random_rotation(rng), backproject_pixel(cam, u, v, z))))
        others = []
        for _ in range(int(rng.integers(self.s.distractors[0], self.s.distractors[1] + 1))):
            key = PRIMITIVES[int(rng.integers(len(PRIMITIVES)))]
            size = self.dmed * rng.uniform(0.2, 0.8, size=3)
            if key != "_box":
                size[1] = size[0]
            if key == "_sphere":
                size[:] = size[0]
            if rng.random() < 0.5:  # an occluder in front of the cluster
                z = float(rng.uniform(d0, zc))
                u, v = cu + rng.normal(0, spread * W), cv + rng.normal(0, spread * H)
            else:
                z, u, v = float(rng.uniform(d0, d1)), rng.uniform(0, W), rng.uniform(0, H)
            T = Pose(random_rotation(rng), backproject_pixel(cam, u, v, z)).matrix
            others.append((key, T @ np.diag([*size, 1.0]), tuple(rng.uniform(0.1, 0.9, 3))))
        return parts, others

    def _arrangement(self, group: int):
        """Physics scene of unit ``group`` (bin/table): bodies in world coordinates + container."""
        from partpose.synth.meshes import PRIMITIVES
        from partpose.synth.physics import Container
        from partpose.synth.sampling import STREAM_SCENE, image_rng

        rng = image_rng(self.s.seed, group, STREAM_SCENE)
        n = self.s.parts_per_scene
        parts = [int(self.obj_ids[i % len(self.obj_ids)]) for i in rng.permutation(max(n, len(self.obj_ids)))[:n]]
        side = max(2.5 * max(self.diam.values()), np.sqrt(n) * self.dmed * 1.3)
        if self.s.scene == "bin":
            cont = Container("bin", side * rng.uniform(0.9, 1.1), side * rng.uniform(0.75, 0.95),
                             wall_h=self.dmed * rng.uniform(0.8, 1.3))
        else:
            cont = Container("table", side * 0.7, side * 0.6)
        distr = []
        for _ in range(int(rng.integers(self.s.distractors[0], self.s.distractors[1] + 1))):
            key = PRIMITIVES[int(rng.integers(len(PRIMITIVES)))]
            size = self.dmed * rng.uniform(0.2, 0.7, size=3)
            if key != "_box":
                size[1] = size[0]
            if key == "_sphere":
                size[:] = size[0]
            distr.append((key, size))
        bodies = self.physics.drop(rng, parts, cont, distr)
        look = {
            "floor": self.floor_keys[int(rng.integers(len(self.floor_keys)))],
            "floor_scale": float(rng.uniform(6.0, 12.0) * side),
            "bin_color": tuple(rng.uniform(0.1, 0.9, 3)),
            "distractor_colors": [tuple(rng.uniform(0.1, 0.9, 3)) for _ in distr],
        }
        return bodies, cont, look

    def _view(self, rng, bodies, cont, look):
        from partpose.synth.sampling import sample_hemisphere_camera

        el = (40.0, 89.0) if cont.kind == "bin" else (20.0, 89.0)
        target = np.array([0.0, 0.0, cont.wall_h * 0.3])
        world_from_cam = sample_hemisphere_camera(rng, target, self.dist, el, target_jitter_mm=0.1 * cont.inner_x)
        cam_from_world = world_from_cam.inverse()
        parts, others = [], []
        dcols = iter(look["distractor_colors"])
        for b in bodies:
            if b.scale is None:
                parts.append((b.key, cam_from_world @ b.world_from_obj))
            else:
                others.append((b.key, cam_from_world.matrix @ b.render_matrix(), next(dcols)))
        Cw = cam_from_world.matrix
        for c, sz in cont.wall_boxes():
            T = np.eye(4)
            T[:3, 3] = c
            others.append(("_box", Cw @ T @ np.diag([*sz, 1.0]), look["bin_color"]))
        fs = look["floor_scale"]
        Tf = np.diag([fs, fs, 1.0, 1.0])
        Tf[2, 3] = -cont.wall_t if cont.kind == "bin" else 0.0
        others.append((look["floor"], Cw @ Tf, None))
        return parts, others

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
                parts, others = self._flying(rng)
                recs.append(self.render_image(index, rng, parts, others))
            return recs
        bodies, cont, look = self._arrangement(unit)
        for index in todo:
            rng = image_rng(self.s.seed, index)
            parts, others = self._view(rng, bodies, cont, look)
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


# ---- worker process plumbing -------------------------------------------------------------------------------
_WORKER: Worker | None = None


def _init_worker(spec: WorkerSpec) -> None:
    global _WORKER
    import os

    with contextlib.suppress(OSError):
        os.nice(0)
    _WORKER = Worker(spec)


def _run_unit(job):
    unit, todo = job
    return _WORKER.make_unit(unit, todo)


def _as_completed_results(futures):
    """Yield worker results as they finish; a dead worker becomes a clear error (finished images are kept)."""
    try:
        for f in as_completed(futures):
            yield f.result()
    except BrokenProcessPool:
        raise PartposeError("a synth worker process died (out of memory or a crash in the GL driver?); "
                            "the images finished so far are kept; rerun the same command to resume") from None


def _terminate_pool(pool) -> None:
    """Stop now: cancel queued units and kill running workers (their half-made images are never visible, since
    every file is written atomically and JSON records only list finished images)."""
    procs = list(getattr(pool, "_processes", {}).values())  # no public API to kill running workers
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=5)


# ---- Ray (scaling past one machine) ----------------------------------------------------------------------------
class _RayWorker:
    """A Ray actor holding one Worker (GL context, models) for its lifetime; returns records + encoded files, so
    the cluster's machines need no shared file system (the driver writes everything)."""

    def __init__(self, spec: WorkerSpec):
        self.w = Worker(spec)

    def run(self, job):
        return self.w.make_unit_files(*job)


def ray_init(address: str, num_cpus: int):
    """Connect to Ray: ``local`` starts a private local instance with ``num_cpus`` CPUs; ``auto`` joins the
    cluster this machine belongs to (``ray start``) or else starts a local one; else ``host:port`` or
    ``ray://host:port``. Returns True when this call started Ray (the caller shuts it down)."""
    try:
        import ray
    except ImportError:
        raise InputError("--ray needs Ray: pip install 'ray==2.60.0'") from None
    if ray.is_initialized():
        return False
    kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    local = dict(num_cpus=max(1, int(num_cpus)), object_store_memory=256 * 1024**2, **kw)
    if address == "local":
        ray.init(**local)
    elif address == "auto":
        try:
            ray.init(address="auto", **kw)
        except ConnectionError:
            ray.init(**local)
    else:
        try:
            ray.init(address=address, **kw)
        except (ConnectionError, ValueError) as e:
            raise InputError(f"could not connect to Ray at {address!r} ({e})") from None
    return True


def _ray_results(spec: WorkerSpec, jobs, address: str, workers: int, out: Path):
    """Run the units on ``workers`` Ray actors (1 CPU each), at most 2 units in flight per actor; write each
    unit's files here and yield its records in completion order."""
    from partpose.synth.writer import write_files

    started = ray_init(address, workers)
    import ray

    actor_cls = ray.remote(num_cpus=1)(_RayWorker)
    spec_ref = ray.put(spec)
    actors = [actor_cls.remote(spec_ref) for _ in range(workers)]
    todo = iter(jobs)
    pending = {}

    def submit(actor):
        job = next(todo, None)
        if job is not None:
            pending[actor.run.remote(job)] = actor

    try:
        for a in actors:
            submit(a)
            submit(a)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            actor = pending.pop(done[0])
            recs, files = ray.get(done[0])
            write_files(out, files)
            submit(actor)
            yield recs
    finally:
        for a in actors:
            ray.kill(a)
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------------------------------------------
@dataclass
class SynthReport:
    made: int
    skipped: int
    seconds: float
    visib_fract: list = field(default_factory=list)
    setup_seconds: float = 0.0  # loading + decimating the models
    steady_images_per_s: float = 0.0  # after the first result (without worker start-up / model upload)

    @property
    def images_per_s(self) -> float:
        return self.made / self.seconds if self.seconds > 0 else 0.0


def prepare_models(models_dir, settings: SynthSettings, units: str = "mm", cache=None):
    """Render copies (decimated, cached on disk: ``synth.meshes.cached_render_copies``) and (bin/table) collision
    hulls."""
    from partpose.synth.meshes import cached_render_copies, convex_hull_m

    models = cached_render_copies(models_dir, settings.render_faces, units=units, cache=cache)
    hulls = {m.obj_id: convex_hull_m(m) for m in models} if settings.scene in ("bin", "table") else {}
    return models, hulls


def plan(settings: SynthSettings, n_images: int, records) -> list[tuple[int, list[int]]]:
    """Units still to make, each with its missing image indices."""
    u = settings.unit_size()
    jobs = []
    for unit in range((n_images + u - 1) // u):
        todo = [i for i in range(unit * u, min((unit + 1) * u, n_images)) if not records.done(i)]
        if todo:
            jobs.append((unit, todo))
    return jobs


def generate(models_dir, out, n_images: int, settings: SynthSettings = SynthSettings(), workers: int = 1,
             progress: bool = True, stop_after: int | None = None, flush_every: int = 50,
             prepared=None, ray_address: str | None = None) -> SynthReport:
    """Make (or complete) a dataset of ``n_images`` images in ``out``. ``stop_after``: stop after making that
    many images (tests of interruption). ``ray_address``: run the units on ``workers`` Ray actors instead of a
    local process pool (see ``ray_init``); the dataset is the same byte for byte. Returns counts, time and the
    visible fractions of the new images."""
    from partpose.synth.writer import (
        SceneRecords,
        SplitLayout,
        check_or_write_config,
        clean_temporaries,
        write_dataset_files,
    )

    settings.validate()
    if n_images <= 0:
        raise InputError("--images must be positive")
    out = Path(out)
    t_setup = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    check_or_write_config(out, settings.to_json())
    write_dataset_files(out, settings.camera_obj(), models_dir)
    layout = SplitLayout(out, settings.split, settings.images_per_scene, rgb_ext=settings.rgb_ext)
    extra = (["rgb_right"] if settings.stereo_baseline_mm > 0 else []) + (["depth_noisy"] if settings.depth_noise
                                                                          else [])
    records = SceneRecords(layout, extra)
    n_scenes = (n_images + settings.images_per_scene - 1) // settings.images_per_scene
    for sid in range(n_scenes):
        clean_temporaries(layout.scene_dir(sid))
    jobs = plan(settings, n_images, records)
    todo_n = sum(len(t) for _, t in jobs)
    skipped = n_images - todo_n
    for _, todo in jobs:  # drop stale partial entries of images that will be made again
        for i in todo:
            records.forget(i)
    report = SynthReport(0, skipped, 0.0)
    if not jobs:
        return report
    models, hulls = prepared if prepared is not None else prepare_models(models_dir, settings)
    spec = WorkerSpec(settings, str(out), models, hulls, str(models_dir))
    workers = max(1, min(int(workers), len(jobs)))
    pool = None
    if ray_address:
        results = _ray_results(spec, jobs, ray_address, workers, out)
    elif workers == 1:
        _init_worker(spec)
        results = (_run_unit(j) for j in jobs)
    else:
        # ProcessPoolExecutor rather than mp.Pool: a worker that dies (OOM, segfault in GL) raises
        # BrokenProcessPool here instead of hanging the run forever.
        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                                   initargs=(spec,))
        results = _as_completed_results([pool.submit(_run_unit, j) for j in jobs])
    t_start = time.perf_counter()
    report.setup_seconds = t_start - t_setup
    bar = _Progress(todo_n, skipped) if progress else None
    t0 = None
    first = 0
    since_flush = 0
    try:
        for recs in results:
            if t0 is None:  # first result: workers are up; steady-state throughput is measured from here
                t0 = time.perf_counter()
                first = len(recs)
            for r in recs:
                records.add(r)
                report.visib_fract += [g["visib_fract"] for g in r["gt_info"]]
            report.made += len(recs)
            since_flush += len(recs)
            if since_flush >= flush_every:
                records.flush()
                since_flush = 0
            if bar:
                bar.advance(len(recs))
            if stop_after is not None and report.made >= stop_after:
                break
    finally:
        records.flush()
        if bar:
            bar.close()
        if pool is not None:
            _terminate_pool(pool)
        if ray_address:
            results.close()
    t_end = time.perf_counter()
    report.seconds = t_end - t_start
    if t0 is not None and report.made > first:
        report.steady_images_per_s = (report.made - first) / max(t_end - t0, 1e-9)
    return report


class _Progress:
    def __init__(self, total: int, skipped: int):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.t0 = time.perf_counter()
        self.n = 0
        self.p = Progress(TextColumn("synth"), BarColumn(), MofNCompleteColumn(),
                          TextColumn("{task.fields[rate]} img/s"), TimeRemainingColumn(), transient=False)
        self.p.start()
        self.task = self.p.add_task("synth", total=total, rate="-")
        if skipped:
            self.p.console.print(f"resuming: {skipped} images already done")

    def advance(self, k: int) -> None:
        self.n += k
        rate = self.n / max(time.perf_counter() - self.t0, 1e-9)
        self.p.update(self.task, advance=k, rate=f"{rate:.1f}")

    def close(self) -> None:
        self.p.stop()
