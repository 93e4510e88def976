"""Known-answer cases of the conformance suite (test_pipeline.py): networks replaced by fakes whose outputs are
computed from a ground-truth pose (no trained weights), and a rendered depth scene for registration.

A case is ``case(name) -> Case``: the preset's factory overrides (the fake networks), the observation, the catalog
and the ground-truth pose the pipeline must find. A preset is checked with the case of its ``known_answer`` name
(``Preset.known_answer``, default itself)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from partpose.estimators.base import Observation
from partpose.geometry.camera import Camera, project_points
from partpose.geometry.pose import Pose
from partpose.geometry.rotations import axis_angle_to_rotmat

K_LMO = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1.0]])
CAMERA = Camera(K_LMO, 640, 480)
GT = Pose(axis_angle_to_rotmat([0.3, -0.5, 0.2]), np.array([10.0, -5.0, 600.0]))
OBJ = 1


@dataclass
class Case:
    overrides: dict
    observation: Observation
    catalog: object
    obj_id: int
    gt: Pose
    tol_mm: float  # ADD of the estimate against ``gt``
    bare: object = None  # the same known answer for the bare estimator (no pipeline)
    extras: dict = field(default_factory=dict)


class FakeKeypointNet(torch.nn.Module):
    """The keypoint network's output for one object at ``pose``: its class inside a 30 px disc around the projected
    centre, unit vectors pointing at the projected keypoints (stride 4)."""

    class config:  # noqa: N801
        input_scale = 1.0
        out_stride = 4

    def __init__(self, obj_id: int, kp3d: np.ndarray, pose: Pose, camera: Camera):
        super().__init__()
        self.obj_ids = [obj_id]
        self.uv = project_points(kp3d, pose, camera)
        self.p = torch.nn.Parameter(torch.zeros(1))

    def forward(self, x):
        h, w = x.shape[-2] // 4, x.shape[-1] // 4
        ys, xs = np.mgrid[0:h, 0:w]
        u, v = xs * 4 + 1.5, ys * 4 + 1.5
        m = np.hypot(u - self.uv[-1, 0], v - self.uv[-1, 1]) < 30
        seg = torch.full((1, 2, h, w), -10.0)
        seg[0, 0][torch.tensor(~m)] = 10.0
        seg[0, 1][torch.tensor(m)] = 10.0
        d = np.stack([self.uv[:, 0, None, None] - u, self.uv[:, 1, None, None] - v], 1)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        return {"seg": seg, "vec": torch.tensor(d, dtype=torch.float32).view(1, 1, len(self.uv), 2, h, w)}


class FakeDenseNet(torch.nn.Module):
    """The dense network's output for a ball of radius 40 mm (centred at the object origin) at ``pose``: each output
    cell of the crop it is given gets the object coordinates where its pixel ray first meets the ball (amodal
    mask = the ball's silhouette)."""

    def __init__(self, obj_id: int, pose: Pose, K: np.ndarray):
        super().__init__()
        from types import SimpleNamespace

        self.config = SimpleNamespace(input_size=64, out_size=16, pad_scale=1.5)
        self.obj_ids = [obj_id]
        self.pose, self.K = pose, K
        self.p = torch.nn.Parameter(torch.zeros(1))

    def index_of(self, obj_id: int) -> int:
        return self.obj_ids.index(obj_id)

    def denormalise_xyz(self, xyz, obj_idx):
        return xyz

    def decode_pose(self, out, obj_idx, box, K):  # the Patch-PnP head: not used with pose="pnp" (a wrong answer)
        B = len(obj_idx)
        return torch.eye(3).expand(B, 3, 3), torch.tensor([[0.0, 0.0, 1000.0]]).expand(B, 3)

    def forward(self, x, oi, box, K):
        from partpose.models.dense import cell_pixels

        n = self.config.out_size
        pix = cell_pixels(box.double(), n).numpy()  # (B, 2, n, n)
        ray = np.linalg.inv(self.K) @ np.stack([pix[:, 0], pix[:, 1], np.ones_like(pix[:, 0])], 1).reshape(
            len(box), 3, -1)  # (B, 3, n*n) camera-frame directions
        c = self.pose.t  # |s ray - c| = r: a s^2 - 2 b s + (c.c - r^2) = 0, the nearer root
        a, b = (ray * ray).sum(1), np.einsum("i,bin->bn", c, ray)
        disc = b * b - a * (c @ c - 40.0**2)
        inside = disc > 0
        s = (b - np.sqrt(np.maximum(disc, 0))) / a
        X = np.einsum("ji,bjn->bin", self.pose.R, s[:, None] * ray - c[None, :, None])  # object frame
        logit = torch.tensor(np.where(inside, 10.0, -10.0).reshape(-1, n, n), dtype=torch.float32)
        return {"mask_vis": logit, "mask_amo": logit.clone(),
                "xyz_amo": torch.tensor(X.reshape(-1, 3, n, n), dtype=torch.float32)}


def _rgb_catalog():
    from reg_helpers import DictCatalog, l_part

    return DictCatalog({OBJ: l_part(OBJ)})


def case_rgb_keypoint() -> Case:
    from partpose.estimators.coarse.keypoint import KeypointPoseEstimator

    cat = _rgb_catalog()
    kp = np.asarray(cat[OBJ].keypoints, np.float64)
    net = FakeKeypointNet(OBJ, kp, GT, CAMERA)
    obs = Observation(np.zeros((480, 640, 3), np.uint8), CAMERA)
    return Case({"network": net, "keypoints": {OBJ: kp}}, obs, cat, OBJ, GT, 3.0,
                bare=KeypointPoseEstimator(net, {OBJ: kp}))


def case_rgb_dense() -> Case:
    from partpose.estimators.coarse.dense import DenseConfig, DensePoseEstimator
    from partpose.estimators.coarse.keypoint import KeypointPoseEstimator

    cat = _rgb_catalog()
    kp = np.asarray(cat[OBJ].keypoints, np.float64)
    detector = KeypointPoseEstimator(FakeKeypointNet(OBJ, kp, GT, CAMERA), {OBJ: kp})
    net = FakeDenseNet(OBJ, GT, K_LMO)
    cfg = DenseConfig(pose="pnp", pnp_reproj_px=1.0)
    obs = Observation(np.zeros((480, 640, 3), np.uint8), CAMERA)
    return Case({"network": net, "detector": detector, "dense": cfg}, obs, cat, OBJ, GT, 0.5,
                bare=DensePoseEstimator(net, detector, cfg))


def case_rgbd_registration() -> Case:
    from reg_helpers import DictCatalog, l_part

    from partpose.estimators.coarse.registration import RegistrationEstimator
    from partpose.synth.depth_scenes import NoiseConfig, make_scene

    part = l_part(OBJ, rgb=(200, 60, 40))
    sc = make_scene([part], np.random.default_rng(11), n_objects=1, distance_mm=600, spread_mm=40,
                    noise=NoiseConfig(sigma_mm=1.0))
    rgb = np.zeros(sc.depth.shape + (3,), np.uint8)
    rgb[...] = (40, 60, 200)
    rgb[sc.masks[0]] = (200, 60, 40)
    cat = DictCatalog({OBJ: part})
    return Case({}, Observation(rgb, sc.camera, sc.depth), cat, OBJ, sc.poses[0], 0.1 * part.diameter,
                bare=RegistrationEstimator(cat))


#: preset name -> its known-answer case. A new preset either names one of these in ``Preset.known_answer`` or
#: adds its own here.
class FakeDetectorNet(torch.nn.Module):
    """The part detector's output for one object at ``pose``: a heatmap peak at the centre of the projected model's
    box, the box size and the projected keypoints at that cell (``detector_head.draw_targets`` encoding)."""

    def __init__(self, obj_id: int, kp3d: np.ndarray, pose: Pose, camera: Camera, pts: np.ndarray):
        super().__init__()
        from partpose.models.detector import DetectorConfig

        self.cfg = DetectorConfig(pretrained=False, num_keypoints=len(kp3d))
        self.obj_ids = [obj_id]
        self.uv = project_points(kp3d, pose, camera)
        uvp = project_points(pts, pose, camera)
        self.box = np.array([*uvp.min(0), *uvp.max(0)])
        self.p = torch.nn.Parameter(torch.zeros(1))

    def forward(self, x):
        from partpose.models.detector_head import draw_targets

        s, st = self.cfg.input_scale, self.cfg.out_stride
        h, w = x.shape[-2] // st, x.shape[-1] // st
        t = draw_targets(self.cfg, 1, (h, w), self.box[None] * s, np.array([0]), self.uv[None] * s)
        out = {"heatmap": torch.where(torch.from_numpy(t["heatmap"])[None] == 1, 10.0, -10.0),
               "size": torch.zeros(1, 2, h, w), "offset": torch.zeros(1, 2, h, w),
               "keypoints": torch.zeros(1, 2 * self.cfg.num_keypoints, h, w)}
        iy, ix = divmod(int(t["ind"][0]), w)
        out["size"][0, :, iy, ix] = torch.from_numpy(t["size"][0])
        out["offset"][0, :, iy, ix] = torch.from_numpy(t["offset"][0])
        out["keypoints"][0, :, iy, ix] = torch.from_numpy(t["kps"][0])
        return out


def case_yolo_keypoints() -> Case:
    from partpose.estimators.detect.detector import KeypointDetectorStage

    cat = _rgb_catalog()
    kp = np.asarray(cat[OBJ].keypoints, np.float64)
    net = FakeDetectorNet(OBJ, kp, GT, CAMERA, np.asarray(cat[OBJ].vertices, np.float64)).eval()
    obs = Observation(np.zeros((480, 640, 3), np.uint8), CAMERA)
    return Case({"model": net, "keypoints": {OBJ: kp}}, obs, cat, OBJ, GT, 1.0,
                bare=KeypointDetectorStage(model=net, keypoints={OBJ: kp}))


def case_rgb_keypoint_zoom() -> Case:
    """Class-map boxes (FakeKeypointNet) -> zoom-in crops -> the fake zoom network (zoom_fakes.py), told each crop's
    geometry (keypoint_zoom.zoom_box / zoom_affine of the detector's boxes; test_keypoint_zoom.py checks that the
    estimator cuts exactly those crops)."""
    from zoom_fakes import FakeZoomKeypointNet

    from partpose.estimators.coarse.keypoint import KeypointPoseEstimator
    from partpose.estimators.coarse.keypoint_zoom import ZoomKeypointEstimator, zoom_affine, zoom_box

    cat = _rgb_catalog()
    kp = np.asarray(cat[OBJ].keypoints, np.float64)
    detector = KeypointPoseEstimator(FakeKeypointNet(OBJ, kp, GT, CAMERA), {OBJ: kp})
    obs = Observation(np.zeros((480, 640, 3), np.uint8), CAMERA)
    net = FakeZoomKeypointNet(OBJ, kp, GT, CAMERA)
    c = net.config
    net.crop_from_full = lambda: [zoom_affine(zoom_box(d.box_xyxy, c.zoom_pad_scale, c.zoom_min_side_px),
                                              c.crop_size) for d in detector.detect(obs, cat)]
    return Case({"network": net, "keypoints": {OBJ: kp}, "detector": detector}, obs, cat, OBJ, GT, 1.0,
                bare=ZoomKeypointEstimator(net, {OBJ: kp}, detector))


class GivenBoxes:
    """A detector that returns fixed boxes (``base.Detector``); it needs an RGB image like any RGB detector."""

    def __init__(self, detections):
        self.detections = list(detections)

    def detect(self, observation, catalog=None):
        observation.require_rgb("the box detector")
        return list(self.detections)


def case_rgb_template() -> Case:
    """The L part rendered (real OpenGL renderer) at GT on a noise background; its rendered visible box as the
    detection; the template search on a 300-view viewpoint model (the refiner and verifier use the same); the
    pick must be within 0.1 d (9 mm; measured 4.8 mm: the true rotation is the 4th of the 10 hypotheses)."""
    from partpose.estimators.base import Detection2D
    from partpose.estimators.coarse.template import TemplateSearch, TemplateSearchConfig
    from partpose.render import Renderer
    from partpose.render.viewpoints import ViewpointConfig

    cat = DictCatalogRgb()
    r = Renderer(640, 480)
    r.add_model(cat[OBJ])
    bg = np.clip(np.random.default_rng(3).normal(110, 25, (480, 640, 3)), 0, 255).astype(np.uint8)
    out = r.render([(OBJ, GT)], CAMERA, background=bg)
    r.release()
    ys, xs = np.nonzero(out.inst == 0)
    det = Detection2D.from_xyxy(OBJ, (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1))
    cfg = TemplateSearchConfig(viewpoints=ViewpointConfig(n_views=300))
    obs = Observation(out.rgb, CAMERA)
    from partpose.estimators.refine.region import RefineConfig, RegionRefiner
    from partpose.estimators.verify.verifier import PoseVerifier, VerifyConfig

    stage = TemplateSearch(cfg)
    chain = (RegionRefiner(RefineConfig(viewpoints=cfg.viewpoints), views=stage.views),
             PoseVerifier(VerifyConfig(viewpoints=cfg.viewpoints), views=stage.views))
    return Case({"detector": GivenBoxes([det]), "search": cfg}, obs, cat, OBJ, GT, 9.0,
                bare=_WithBoxes(stage, [det], chain))


def DictCatalogRgb():  # noqa: N802
    from reg_helpers import DictCatalog, l_part

    return DictCatalog({OBJ: l_part(OBJ, rgb=(200, 60, 40))})


class _WithBoxes:
    """A coarse stage given its boxes (the bare-estimator check calls ``estimate(obs, catalog)`` without any), its
    hypotheses refined and verified by the bare ``RegionRefiner`` and ``PoseVerifier`` (``chain``): the search's
    answer is its top-k group, not its best template."""

    def __init__(self, stage, detections, chain):
        self.stage, self.detections, (self.refiner, self.verifier) = stage, detections, chain

    def estimate(self, observation, catalog=None, detections=None):
        est = self.stage.estimate(observation, catalog, detections or self.detections)
        return self.verifier.verify(observation, catalog, self.refiner.refine(observation, catalog, est))


CASES = {"rgb-keypoint": case_rgb_keypoint, "rgb-dense": case_rgb_dense, "rgbd-registration": case_rgbd_registration,
         "yolo-keypoints": case_yolo_keypoints, "rgb-keypoint-zoom": case_rgb_keypoint_zoom,
         "rgb-template": case_rgb_template}


def write_depth_dataset(root, n_images: int = 2, seed: int = 11):
    """A BOP test set of ``n_images`` rendered RGB-D table scenes of the L part (obj 1; 1 mm depth noise), with
    models, scene_camera/scene_gt and test targets -> (root, [GT Pose per image])."""
    from pathlib import Path

    import trimesh
    from reg_helpers import l_part

    from partpose.data.bop import BopSceneWriter
    from partpose.data.io import write_depth_atomic, write_image_atomic, write_json_atomic
    from partpose.synth.depth_scenes import NoiseConfig, make_scene

    root = Path(root)
    part = l_part(OBJ, rgb=(200, 60, 40))
    (root / "models").mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(part.vertices, part.faces, process=False).export(root / "models" / "obj_000001.ply")
    write_json_atomic(root / "models" / "models_info.json", {"1": part.info})
    writer = BopSceneWriter(root / "test", 0)
    (writer.dir / "rgb").mkdir(parents=True, exist_ok=True)
    (writer.dir / "depth").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    gts, targets = [], []
    for im in range(n_images):
        sc = make_scene([part], rng, n_objects=1, distance_mm=600, spread_mm=40, noise=NoiseConfig(sigma_mm=1.0))
        rgb = np.zeros(sc.depth.shape + (3,), np.uint8)
        rgb[...] = (40, 60, 200)
        rgb[sc.masks[0]] = (200, 60, 40)
        write_image_atomic(writer.dir / "rgb" / f"{im:06d}.png", rgb)
        write_depth_atomic(writer.dir / "depth" / f"{im:06d}.png", sc.depth, 0.1)
        writer.add_image(im, sc.camera, [(OBJ, sc.poses[0])], depth_scale=0.1)
        targets.append({"scene_id": 0, "im_id": im, "obj_id": OBJ, "inst_count": 1})
        gts.append(sc.poses[0])
    writer.flush()
    write_json_atomic(root / "test_targets_bop19.json", targets)
    write_json_atomic(root / "camera.json", {**sc.camera.to_dict(), "depth_scale": 0.1})
    return root, gts, part
