"""``partpose predict --bag IN --out OUT``: the pipeline over a recorded ROS 2 bag, without rclpy (``rosbags``).

The colour / depth / camera_info topics (``--bag-topics``) are paired by stamp as the node pairs them
(``sync.FrameSync``, 20 ms slop); each frame is estimated and the node's output topics
(``outputs.frame_messages``: ``/partpose/poses``, ``/partpose/markers``, ``/partpose/detections`` and, with
``--cell``, ``/partpose/grasps`` and ``/partpose/grasp_markers``) are written to a new bag at the colour message's log time. ``OUT`` ending in
``.mcap`` is one MCAP file (``ros2 bag play OUT.mcap``, ``rosbags`` read it), anything else a rosbag2 folder.
The output appears only when complete (written beside it, then renamed).
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

from partpose.errors import InputError
from partpose.ros import messages as m
from partpose.ros.outputs import TYPES, Topics, frame_messages
from partpose.ros.sync import FrameSync


def read_frames(bag: Path, color_topic: str, depth_topic: str, info_topic: str):
    """(frames, log time ns per frame, has_depth): the bag's synchronised frames in log-time order."""
    from rosbags.highlevel import AnyReader

    if not Path(bag).exists():
        raise InputError(f"--bag {bag}: not found")
    try:
        reader = AnyReader([Path(bag)], default_typestore=m.typestore())
        reader.open()
    except Exception as e:  # rosbags raises its own error types for unreadable bags
        raise InputError(f"--bag {bag}: cannot read it as a ROS 2 bag ({type(e).__name__}: {e})") from None
    try:
        by_topic = {c.topic: c for c in reader.connections}
        for what, t in (("colour", color_topic), ("camera_info", info_topic)):
            if t not in by_topic:
                raise InputError(f"--bag {bag}: no {what} topic {t!r} (topics: {sorted(by_topic)}); set --bag-topics")
        use_depth = bool(depth_topic) and depth_topic in by_topic
        sync = FrameSync(0.02, use_depth, history=64)
        add = {color_topic: sync.add_color, info_topic: sync.add_info}
        if use_depth:
            add[depth_topic] = sync.add_depth
        frames, times, bad = [], [], {}
        conns = [by_topic[t] for t in add]
        for conn, t_ns, raw in reader.messages(connections=conns):
            try:
                msg = m.deserialize(raw, conn.msgtype)
            except InputError as e:
                bad[conn.topic] = bad.get(conn.topic, 0) + 1
                if bad[conn.topic] == 1:
                    print(f"skipping a bad message on {conn.topic}: {e}")
                continue
            f = add[conn.topic](msg)
            if f is not None:
                frames.append(f)
                times.append(int(t_ns))
    finally:
        reader.close()
    return frames, times, use_depth


def _writer(tmp: Path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    return Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP)


def predict_frames(frames, times, est, catalog, threshold: float, cell, name: str, out) -> int:
    """The ``predict --bag`` loop: each of ``read_frames``' ``frames`` (log ``times`` ns) through the estimator
    ``est`` (its ``catalog``), the node's output topics written into a new bag ``out`` (.mcap file, else a rosbag2
    folder; never overwritten, written beside it and moved into place), confident = score >= ``threshold``; grasp
    topics with a robot ``cell``; ``name``: the method. The CLI (``cli/predict.py``) builds the arguments from its
    config. Returns the exit code."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from partpose.serve.estimator import estimator_name

    out = Path(out)
    if out.exists():
        raise InputError(f"--out {out} exists: a bag is never overwritten; remove it or choose another name")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    topics = Topics()
    names = {k: getattr(topics, k) for k in TYPES}
    n_bad, n_confident = 0, 0
    with _writer(tmp) as w, Progress(TextColumn("predict --bag"), BarColumn(), MofNCompleteColumn(),
                                     TextColumn("frames"), TimeElapsedColumn()) as bar:
        conns = {k: w.add_connection(t, TYPES[k], typestore=m.typestore()) for k, t in names.items()
                 if k not in ("grasps", "grasp_markers") or cell is not None}
        task = bar.add_task("predict", total=len(frames))
        for f, t_ns in zip(frames, times):
            try:
                obs = m.observation(f.color, f.depth, f.info)
            except InputError as e:
                n_bad += 1
                bar.console.print(f"skipping frame {f.stamp_ns}: {e}")
                bar.advance(task)
                continue
            t0 = time.perf_counter()
            res = est.estimate(obs, catalog)
            dt = 1000 * (time.perf_counter() - t0)
            msgs = frame_messages(res, stamp_ns=f.stamp_ns, frame_id=f.frame_id, threshold=threshold,
                                  catalog=catalog, cell=cell, method=name, timing_ms={"estimate": dt})
            for k, msg in msgs.items():
                w.write(conns[k], t_ns, m.serialize(msg))
            n_confident += len(msgs["poses"].poses)
            bar.advance(task)
    if out.suffix.lower() == ".mcap":
        files = list(tmp.glob("*.mcap"))
        files[0].replace(out)
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        tmp.replace(out)
    print(f"{name} ({estimator_name(est)}): {len(frames) - n_bad} frames, {n_confident} confident poses "
          f"(>= {threshold:g})" + (f", {n_bad} bad frames skipped" if n_bad else "") + f" -> {out}")
    return 0
