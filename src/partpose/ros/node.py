"""The rclpy node of ``partpose ros2`` (imported only by that verb: it needs the ROS 2 wheels).

Threads: the executor's threads only decode and pair messages (``sync.FrameSync``) and answer the service; one
worker thread runs the estimator on the newest paired frame and publishes (``outputs.frame_messages``). While an
estimate runs, ``busy_policy`` ``latest`` keeps only the newest frame for the next estimate (older ones are
dropped and counted), ``drop`` drops every frame that arrives meanwhile: nothing queues up. Messages are taken
and published as raw CDR and (de)serialised by ``partpose.ros.messages`` (rosbags), the same CDR as rclpy's.
A bad message (encoding, size, NaN intrinsics, empty data) is logged once per reason and skipped. A frame whose
stamp is not newer than the last one taken (a re-sent frame, or one up to 1 s older) is ignored, so a camera
may re-send a frame over a lossy best-effort link without it being estimated twice. ``/partpose/status`` (JSON,
reliable, transient-local, depth 1) carries the counters after every bad message and every estimate, so a
program can confirm each message it sent was taken (the tests do) without relying on DDS timing.

Shutdown (``run``): rclpy's own signal handling is not used (see ``run``); SIGINT/SIGTERM set an event, the main
thread stops the executor thread, the worker and the node in that order, each step bounded, and exits 0.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, fields, replace

from partpose.errors import InputError
from partpose.ros import messages as m
from partpose.ros.outputs import TYPES, Topics, frame_messages, grasp_messages, pose_messages
from partpose.ros.sync import Frame, FrameSync


@dataclass(frozen=True)
class NodeParams:
    """The node's settings; each is also a ROS parameter of the same name (``--ros-args -p name:=value``), whose
    value wins over the CLI flag. ``min_score`` < 0: the estimator's confidence threshold; ``cell`` "": none."""

    method: str = "auto"
    models: str = "examples/lmo_mini/models"
    min_score: float = -1.0
    cell: str = ""
    color_topic: str = "/camera/color/image_raw"
    depth_topic: str = "/camera/aligned_depth_to_color/image_raw"
    info_topic: str = "/camera/color/camera_info"
    use_depth: bool = True
    slop_s: float = 0.02
    qos: str = "sensor_data"
    busy_policy: str = "latest"
    continuous: bool = True
    base_frame: str = "base_link"
    threads: int = 1
    service_timeout_s: float = 300.0


class PartposeNode:
    """Wraps an ``rclpy`` node; ``spin()`` runs it until SIGINT/SIGTERM or ``stop()``."""

    def __init__(self, params: NodeParams, node_name: str = "partpose", log=None):
        import rclpy
        from geometry_msgs.msg import PoseArray
        from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import String
        from std_srvs.srv import Trigger
        from visualization_msgs.msg import MarkerArray

        self.node = rclpy.create_node(node_name)
        self.p = self._declare(params)
        if self.p.qos not in ("sensor_data", "reliable") or self.p.busy_policy not in ("latest", "drop"):
            raise InputError(f"qos must be sensor_data|reliable and busy_policy latest|drop, got {self.p.qos!r}, "
                             f"{self.p.busy_policy!r}")
        self.log = self.node.get_logger()
        self._load()
        self.sync = FrameSync(self.p.slop_s, self.p.use_depth and bool(self.p.depth_topic))
        self.stats = {"frames": 0, "estimates": 0, "dropped_frames": 0, "repeated_frames": 0, "bad_messages": 0}
        self._accepted_ns: int | None = None
        self._bad_seen: dict[str, int] = {}  # reason -> count
        self._lock = threading.Condition()
        self._pending: tuple | None = None  # (frame, observation, perf_counter at arrival, decode ms)
        self._latest: tuple | None = None
        self._busy = False
        self._trigger: list = []  # [(threading.Event, result dict)]
        self._stop = False
        qos_in = qos_profile_sensor_data if self.p.qos == "sensor_data" else QoSProfile(depth=5)
        inputs = [(self.p.color_topic, Image, self.sync.add_color, m.IMAGE, "colour"),
                  (self.p.info_topic, CameraInfo, self.sync.add_info, m.CAMERA_INFO, "camera_info")]
        if self.sync.use_depth:
            inputs.append((self.p.depth_topic, Image, self.sync.add_depth, m.IMAGE, "depth"))
        self._subs = [self.node.create_subscription(cls, topic, self._on_raw(add, tname, what), qos_in, raw=True)
                      for topic, cls, add, tname, what in inputs]
        t = Topics()
        self.topics = {"poses": t.poses, "markers": t.markers, "detections": t.detections, "grasps": t.grasps,
                       "grasp_markers": t.grasp_markers}
        msg_cls = {m.POSE_ARRAY: PoseArray, m.MARKER_ARRAY: MarkerArray, m.STRING: String}
        self._pubs = {k: self.node.create_publisher(msg_cls[TYPES[k]], topic, 10) for k, topic in self.topics.items()
                      if k not in ("grasps", "grasp_markers") or self.cell is not None}
        self.topics["status"] = t.status  # the latest counters stay readable by a late subscriber
        self._pubs["status"] = self.node.create_publisher(
            String, t.status, QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                         durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self._srv = self.node.create_service(Trigger, "~/estimate_once", self._on_trigger,
                                             callback_group=MutuallyExclusiveCallbackGroup())
        self._warm_outputs()
        self._worker = threading.Thread(target=self._work, name="partpose-estimate", daemon=True)
        self._worker.start()
        self._publish_status()
        self.log.info(f"ready: {self.p.method} on {[s.topic_name for s in self._subs]} -> "
                      f"{sorted(self.topics[k] for k in self._pubs)}; service {self._srv.srv_name}")

    # ---------------------------------------------------------------------------------------------- setup
    def _declare(self, params: NodeParams) -> NodeParams:
        vals = {}
        for f in fields(NodeParams):
            vals[f.name] = self.node.declare_parameter(f.name, getattr(params, f.name)).value
        return replace(params, **vals)

    def _load(self) -> None:
        from pathlib import Path

        from partpose.data.catalog import Catalog
        from partpose.serve.estimator import load_estimator

        self.catalog = Catalog.from_dir(Path(self.p.models))
        self.estimator = load_estimator(self.p.method, self.catalog, threads=max(int(self.p.threads), 1))
        if hasattr(self.estimator, "prepare"):  # tables, viewpoint models, compiled loops: not in the first frame
            self.estimator.prepare(self.catalog)
        self.cell = None
        if self.p.cell:
            from partpose.robot.cell import Cell

            self.cell = Cell.from_json(self.p.cell)

    def _warm_outputs(self) -> None:
        """Build (not publish) the messages of a one-pose frame once, so the first real frame does not pay the
        imports of the output path (scipy, rosbags serialisers, the grasp planner): ~0.8 s otherwise."""
        import numpy as np

        from partpose.estimators.base import PoseEstimates
        from partpose.geometry.pose import Pose

        est = PoseEstimates()
        if self.catalog.obj_ids:
            est.append(self.catalog.obj_ids[0], Pose(np.eye(3), [0.0, 0.0, 1000.0]), 1.0)
        for msg in frame_messages(est, stamp_ns=0, frame_id="warmup", threshold=0.5, catalog=self.catalog,
                                  cell=self.cell, base_frame=self.p.base_frame).values():
            m.serialize(msg)

    # ---------------------------------------------------------------------------------------------- inputs
    def _bad(self, what: str, e: Exception) -> None:
        kind = f"{what}: {getattr(e, 'kind', type(e).__name__)}"
        with self._lock:
            self.stats["bad_messages"] += 1
            first = kind not in self._bad_seen
            self._bad_seen[kind] = self._bad_seen.get(kind, 0) + 1
        if first:
            self.log.warning(f"skipping a bad {what} message: {e} (later '{kind}' problems are counted, not logged)")
        self._publish_status()

    def _publish_status(self) -> None:
        """The counters on ``/partpose/status``: {"stats": {...}, "bad_by_reason": {reason: count}}."""
        with self._lock:
            doc = {"stats": dict(self.stats), "bad_by_reason": dict(self._bad_seen)}
        self._pubs["status"].publish(m.serialize(m.string_msg(json.dumps(doc))))

    def _on_raw(self, add, typename: str, what: str):
        def cb(raw: bytes) -> None:
            try:
                msg = m.deserialize(raw, typename)
                if what != "camera_info":  # check the buffer now so one bad image never pairs with a good frame
                    (m.rgb_from_image if what == "colour" else m.depth_mm_from_image)(msg)
                else:
                    m.camera_from_info(msg)
            except InputError as e:
                self._bad(what, e)
                return
            frame = add(msg)
            if frame is not None:
                self._offer(frame)
        return cb

    def _offer(self, frame: Frame) -> None:
        t0 = time.perf_counter()
        try:  # decoded and checked here, so a bad frame never becomes the pending or the latest one
            obs = m.observation(frame.color, frame.depth, frame.info)
        except InputError as e:
            self._bad("frame", e)
            return
        item = (frame, obs, t0, 1000 * (time.perf_counter() - t0))
        with self._lock:
            last = self._accepted_ns
            if last is not None and last - 1_000_000_000 < frame.stamp_ns <= last:
                self.stats["repeated_frames"] += 1  # the same (re-sent) or an older frame: never estimated twice
                return
            self._accepted_ns = frame.stamp_ns
            self.stats["frames"] += 1
            self._latest = item
            if not self.p.continuous:
                return
            if self._busy and self.p.busy_policy == "drop":
                self.stats["dropped_frames"] += 1
                return
            if self._pending is not None:
                self.stats["dropped_frames"] += 1
            self._pending = item
            self._lock.notify_all()

    def _on_trigger(self, request, response):
        done, box = threading.Event(), {}
        with self._lock:
            if self._latest is None:
                response.success, response.message = False, "no frame received yet"
                return response
            self._trigger.append((done, box))
            self._lock.notify_all()
        t_end = time.monotonic() + self.p.service_timeout_s
        while not done.wait(0.25):  # in steps, so that a shutdown never waits for an estimate in flight
            if self._stop or time.monotonic() > t_end:
                why = "the node is shutting down" if self._stop else f"no estimate within {self.p.service_timeout_s:g} s"
                response.success, response.message = False, why
                return response
        response.success = bool(box.get("ok"))
        response.message = json.dumps(box.get("summary", {}))
        return response

    # ---------------------------------------------------------------------------------------------- worker
    def _work(self) -> None:
        while True:
            with self._lock:
                while not self._stop and self._pending is None and not self._trigger:
                    self._lock.wait(0.5)
                if self._stop:
                    return
                waiters = self._trigger
                self._trigger = []
                item = self._pending if self._pending is not None else self._latest
                if self._pending is None:  # a trigger re-estimates the latest frame: its latency starts now
                    item = (*item[:2], time.perf_counter(), item[3])
                self._pending = None
                self._busy = True
            box = {"ok": False}
            try:
                box = self._estimate(*item)
            except Exception as e:  # never let one frame stop the node
                box = {"ok": False, "summary": {"error": f"{type(e).__name__}: {e}"}}
                self.log.error(f"estimate failed on frame {item[0].stamp_ns}: {type(e).__name__}: {e}")
            finally:
                with self._lock:
                    self._busy = False
                for done, b in waiters:
                    b.update(box)
                    done.set()

    def _estimate(self, frame: Frame, obs, arrived: float, decode_ms: float) -> dict:
        from partpose.serve.estimator import confidence_threshold, estimator_name

        t1 = time.perf_counter()
        est = self.estimator.estimate(obs, self.catalog)
        t2 = time.perf_counter()
        thr = self.p.min_score if self.p.min_score >= 0 else confidence_threshold(self.estimator, obs)
        timing = {"decode": decode_ms, "queue": 1000 * (t1 - arrived), "estimate": 1000 * (t2 - t1)}
        kw = {"stamp_ns": frame.stamp_ns, "frame_id": frame.frame_id, "threshold": thr}
        out, doc, est = pose_messages(est, catalog=self.catalog, method=estimator_name(self.estimator), **kw)
        for k in ("poses", "markers"):  # at once: grasp planning must not delay the poses
            self._pubs[k].publish(m.serialize(out[k]))
        timing["publish_poses_after_arrival"] = 1000 * (time.perf_counter() - arrived)
        if self.cell is not None:
            t3 = time.perf_counter()
            out = grasp_messages(est, doc, self.cell, base_frame=self.p.base_frame, **kw)
            for k, msg in out.items():
                self._pubs[k].publish(m.serialize(msg))
            timing["grasps"] = 1000 * (time.perf_counter() - t3)
        with self._lock:
            self.stats["estimates"] += 1
            stats = dict(self.stats, bad_by_reason=dict(self._bad_seen))
        timing["publish_after_arrival"] = 1000 * (time.perf_counter() - arrived)
        doc["timing_ms"] = {k: round(float(v), 3) for k, v in timing.items()}
        doc["stats"] = stats
        self._pubs["detections"].publish(m.serialize(m.string_msg(json.dumps(doc))))  # last: the full record
        self._publish_status()
        confident = [p["obj_id"] for p in doc["poses"] if p["confident"]]
        self.log.info(f"frame {frame.stamp_ns}: {len(confident)} confident poses {confident} in "
                      f"{timing['estimate']:.0f} ms")
        return {"ok": True, "summary": {"stamp_ns": frame.stamp_ns, "confident_obj_ids": confident,
                                        "n_poses": len(doc["poses"]), "timing_ms": doc["timing_ms"]}}

    # ---------------------------------------------------------------------------------------------- run
    def stop(self) -> None:
        with self._lock:
            self._stop = True
            self._lock.notify_all()

    def close(self, wait_s: float = 2.0) -> bool:
        """Stop the worker (waiting ``wait_s`` for an estimate in flight) and destroy the node. False: the
        estimate was still running and is abandoned (its thread is a daemon; see ``run``)."""
        self.stop()
        self._worker.join(wait_s)
        self.node.destroy_node()
        return not self._worker.is_alive()


class _Interrupted(BaseException):
    """A signal while the node is still being set up (rclpy init, model loading): setup is abandoned."""


def _spin(ex, stop: threading.Event, log) -> None:
    """The executor's loop in its own thread: in 0.1 s steps, so it sees ``stop`` without any wake-up; a
    callback's exception (re-raised here by rclpy) is logged and the node goes on."""
    while not stop.is_set():
        try:
            ex.spin_once(timeout_sec=0.1)
        except Exception as e:
            if not stop.is_set():
                log.error(f"callback failed: {type(e).__name__}: {e}")


def _step(what: str, fn, *args):
    """One clean-up step: an error is printed and the next step still runs."""
    try:
        return fn(*args)
    except Exception as e:
        print(f"partpose ros2: shutdown step '{what}' failed: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        return None


def run(params: NodeParams, node_name: str = "partpose", ros_args: tuple[str, ...] = ()) -> int:
    """Initialise rclpy, run the node until SIGINT/SIGTERM, shut down in order. Returns 0 after a signal.

    rclpy's signal handlers are not installed (``SignalHandlerOptions.NO``): on SIGTERM they shut the context
    down from rclpy's signal thread and wake the executor through a guard condition; an executor spinning in the
    main thread missed that wake-up and blocked in ``rcl_wait`` for ever (the signal thread idle again) in 1 of 35
    plain-rclpy runs here and 5 of 12 node runs (issue 25's 60 s hang). A context shut down under executor threads
    that still take messages can also make ``spin()`` re-raise a callback's error (a likely source of issue 25's
    exit code 1; not reproduced here). Here a Python handler only sets an event; the executor spins in its own
    thread in 0.1 s steps; the main thread waits for the event, then stops, in order: the executor thread (joined,
    2 s at most), the executor, the worker (2 s for an estimate in flight), the node, rclpy. An estimate still
    running then cannot be interrupted (a Python thread cannot be cancelled) and the interpreter's exit must not run under it:
    the process then ends with ``os._exit(0)`` once the ROS entities are gone and the logs flushed.
    """
    import rclpy
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = threading.Event()
    setting_up = [True]
    t_signal = [0.0]

    def on_signal(signum: int, _frame) -> None:
        if not stop.is_set():
            t_signal[0] = time.monotonic()
        stop.set()
        if setting_up[0]:  # once: the clean-up below must never be interrupted
            setting_up[0] = False
            raise _Interrupted(signum)

    old: dict = {}
    node, ex, spinner = None, None, None
    try:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, on_signal)
        rclpy.init(args=["partpose", *ros_args], signal_handler_options=SignalHandlerOptions.NO)
        node = PartposeNode(params, node_name)
        ex = MultiThreadedExecutor(num_threads=3)
        ex.add_node(node.node)
        spinner = threading.Thread(target=_spin, args=(ex, stop, node.log), name="partpose-spin", daemon=True)
        spinner.start()
        setting_up[0] = False
        while not stop.wait(0.1):  # a bounded wait: the handler runs between two waits at the latest
            if not spinner.is_alive():
                break
    except _Interrupted:
        print("partpose ros2: interrupted while starting", file=sys.stderr, flush=True)
    finally:
        setting_up[0] = False
        stop.set()
        finished = True
        if node is not None:
            _step("log", node.log.info, f"shutting down ({node.stats})")
            _step("stop the worker", node.stop)
        if spinner is not None:
            _step("join the executor thread", spinner.join, 2.0)
        if ex is not None:
            _step("executor shutdown", ex.shutdown, 1.0)
        if node is not None:
            finished = _step("close the node", node.close) is not False
        _step("rclpy shutdown", rclpy.try_shutdown)
        for s, h in old.items():
            _step("restore the signal handlers", signal.signal, s, h)
        if t_signal[0]:
            print(f"partpose ros2: stopped {time.monotonic() - t_signal[0]:.2f} s after the signal", file=sys.stderr,
                  flush=True)
        if not finished:
            print("partpose ros2: an estimate in flight is abandoned; exiting without waiting for it", file=sys.stderr,
                  flush=True)
            # the DDS participant is deleted with the context, not at rclpy shutdown: without this os._exit would
            # leave its Fast DDS shared-memory segment in /dev/shm
            _step("destroy the context", rclpy.get_default_context().destroy)
            sys.stdout.flush()
            os._exit(0)
    return 0
