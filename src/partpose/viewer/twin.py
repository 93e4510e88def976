"""Web digital twin of the robot cell with viser (a three.js client served from Python, on its own port).

Scene (metres in the viewer; partpose is mm inside): the world is the robot base frame when a cell is configured
(table/bin drawn from the cell's obstacle boxes, the camera placed by the hand-eye result), else the camera frame
(viewer up = -y, OpenCV). After each estimate: the camera frustum with the last image, the point cloud when depth
was sent, every detected part as its CAD mesh at the estimated pose, and the chosen grasp frames (the best one
large, the next ones small). Redrawing runs in the twin's own thread, at most once per ``min_interval_s``, and
always takes the latest result, so a burst of requests never queues up scene updates.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from partpose.geometry.pose import Pose

PALETTE = [(230, 80, 60), (70, 160, 230), (90, 200, 90), (240, 190, 40), (180, 90, 220), (40, 200, 190),
           (240, 120, 180), (150, 150, 150)]
MM = 1e-3


def _wxyz(R: np.ndarray) -> np.ndarray:
    from viser import transforms as tf

    return tf.SO3.from_matrix(np.asarray(R, dtype=np.float64)).wxyz


class DigitalTwin:
    def __init__(self, catalog, cell=None, host: str = "127.0.0.1", port: int = 8081, max_points: int = 60000,
                 max_mesh_faces: int = 6000, min_interval_s: float = 0.5):
        import viser

        self.catalog = catalog
        self.cell = cell  # a partpose.serve.cell.CellAdapter or None
        self.host = host
        self.max_points = int(max_points)
        self.max_mesh_faces = int(max_mesh_faces)
        self.min_interval_s = float(min_interval_s)  # at most one redraw per interval (latest result wins)
        self.server = viser.ViserServer(host=host, port=port, label="partpose digital twin", verbose=False)
        self.port = self.server.get_port()
        self.revision = 0  # number of results drawn
        self.last_error: str | None = None
        self._meshes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._nodes: list = []
        self._latest = None
        self._cv = threading.Condition()
        self._stop = False
        self._setup_static()
        self._thread = threading.Thread(target=self._loop, name="partpose-twin", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------------------- static scene
    def _setup_static(self) -> None:
        s = self.server.scene
        if self.cell is None:
            s.set_up_direction("-y")
            self.server.initial_camera.position = (0.0, -0.9, -0.6)
            self.server.initial_camera.look_at = (0.0, 0.0, 1.0)
            self.server.initial_camera.up = (0.0, -1.0, 0.0)
            s.add_frame("/camera_origin", axes_length=0.08, axes_radius=0.004)
            return
        s.set_up_direction("+z")
        s.add_frame("/base", axes_length=0.2, axes_radius=0.008)
        s.add_grid("/grid", width=2.0, height=2.0, cell_size=0.1, position=(0.0, 0.0, -0.0005))
        import trimesh

        for i, ob in enumerate(self.cell.obstacles):
            try:
                hull = trimesh.convex.convex_hull(np.asarray(ob.vertices) * MM)
            except Exception:  # degenerate obstacle: skip drawing it
                continue
            name = str(getattr(ob, "name", "") or f"obstacle {i}")
            is_table = "table" in name
            s.add_mesh_simple(f"/cell/obstacle_{i}", np.asarray(hull.vertices, np.float32),
                              np.asarray(hull.faces, np.int32),
                              color=(190, 175, 150) if is_table else (120, 140, 170), opacity=None if is_table else 0.6,
                              flat_shading=True, side="double")
        try:
            bfc = self.cell.base_from_cam(None)
            self._set_view(bfc)
        except Exception:  # eye-in-hand: the camera moves with the robot; no fixed view
            self.server.initial_camera.position = (1.3, -1.0, 1.2)
            self.server.initial_camera.look_at = (0.5, 0.0, 0.0)

    def _set_view(self, world_from_cam: Pose) -> None:
        look = world_from_cam.apply([0.0, 0.0, 1000.0]) * MM  # ~ where the camera looks at the parts
        look[2] = max(look[2], 0.0)
        c = world_from_cam.t * MM
        side = np.array([c[0] - look[0], c[1] - look[1], 0.0])
        side = side / max(np.linalg.norm(side), 1e-9)
        self.server.initial_camera.position = tuple(look + 0.6 * side + np.array([0.55 * side[1], -0.55 * side[0], 0.75]))
        self.server.initial_camera.look_at = tuple(look)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    # ------------------------------------------------------------------------------------------- updates
    def update(self, result) -> None:
        """Queue ``result`` (a ``partpose.serve.service.EstimateResult``) for drawing; returns at once."""
        with self._cv:
            self._latest = result
            self._cv.notify()

    def wait_revision(self, n: int, timeout: float = 30.0) -> bool:
        t0 = time.time()
        while self.revision < n:
            if time.time() - t0 > timeout:
                return False
            time.sleep(0.05)
        return True

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(5)
        self.server.stop()

    def _loop(self) -> None:
        last = 0.0
        while True:
            wait = self.min_interval_s - (time.monotonic() - last)
            if wait > 0:
                time.sleep(wait)
            with self._cv:
                while self._latest is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                result, self._latest = self._latest, None
            last = time.monotonic()
            try:
                self._draw(result)
                self.last_error = None
            except Exception as e:  # never let a drawing problem touch the service
                self.last_error = f"{type(e).__name__}: {e}"
            self.revision += 1

    def _mesh(self, obj_id: int) -> tuple[np.ndarray, np.ndarray]:
        if obj_id not in self._meshes:
            m = self.catalog[obj_id]
            v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int32)
            if len(f) > self.max_mesh_faces:
                try:
                    import trimesh

                    tm = trimesh.Trimesh(v, f, process=False).simplify_quadric_decimation(
                        face_count=self.max_mesh_faces)
                    v, f = np.asarray(tm.vertices), np.asarray(tm.faces, np.int32)
                except Exception:  # no decimation backend: draw the full mesh
                    pass
            self._meshes[obj_id] = ((v * MM).astype(np.float32), f)
        return self._meshes[obj_id]

    def _draw(self, r) -> None:
        import cv2

        s = self.server.scene
        world_from_cam = r.base_from_cam if r.base_from_cam is not None else Pose.identity()
        cam = r.camera
        with self.server.atomic():
            for node in self._nodes:
                node.remove()
            self._nodes = []
            q, p = _wxyz(world_from_cam.R), world_from_cam.t * MM
            h, w = r.rgb.shape[:2]
            small = cv2.resize(r.rgb, (320, max(1, round(320 * h / w))), interpolation=cv2.INTER_AREA)
            fov = 2 * np.arctan2(cam.height / 2, cam.fy)
            self._nodes.append(s.add_camera_frustum("/camera", fov=float(fov), aspect=cam.width / cam.height,
                                                    scale=0.15, image=small, format="jpeg", wxyz=q, position=p,
                                                    color=(240, 240, 240)))
            if r.depth is not None:
                from partpose.geometry.camera import backproject_depth

                d = r.depth
                step = max(1, int(np.ceil(np.sqrt(np.count_nonzero(d > 0) / self.max_points))))
                pts, vu = backproject_depth(d[::step, ::step], _strided_K(cam.K, step))
                if len(pts):
                    cols = r.rgb[::step, ::step][vu[:, 0], vu[:, 1]]
                    self._nodes.append(s.add_point_cloud("/cloud", (pts * MM).astype(np.float32), cols,
                                                         point_size=0.003, point_shape="square", wxyz=q, position=p))
            for i, det in enumerate(r.detections):
                wfo = world_from_cam @ det.cam_from_obj
                v, f = self._mesh(det.obj_id)
                col = PALETTE[det.obj_id % len(PALETTE)]
                self._nodes.append(s.add_mesh_simple(f"/parts/{i}", v, f, color=col, wxyz=_wxyz(wfo.R),
                                                     position=wfo.t * MM))
                self._nodes.append(s.add_label(f"/labels/{i}", f"obj {det.obj_id} ({det.score:.2f})",
                                               position=wfo.t * MM))
            for k, g in enumerate(r.grasps or []):
                T = Pose.from_matrix(g["base_from_gripper"])
                big = k == 0
                self._nodes.append(s.add_frame(f"/grasps/{k}", axes_length=0.08 if big else 0.03,
                                               axes_radius=0.005 if big else 0.002, wxyz=_wxyz(T.R), position=T.t * MM))
                if big and "pre_grasp_base_from_gripper" in g:
                    P = Pose.from_matrix(g["pre_grasp_base_from_gripper"])
                    self._nodes.append(s.add_line_segments(
                        "/grasps/approach", np.array([[P.t * MM, T.t * MM]], np.float32), colors=(255, 220, 0),
                        thickness=0.004))
        self.server.flush()


def _strided_K(K: np.ndarray, step: int) -> np.ndarray:
    """Intrinsics of ``image[::step, ::step]`` (pixel (i, j) of the strided image is pixel (i*step, j*step))."""
    K = np.asarray(K, dtype=np.float64).copy()
    K[0, 0] /= step
    K[1, 1] /= step
    K[0, 2] /= step
    K[1, 2] /= step
    return K
