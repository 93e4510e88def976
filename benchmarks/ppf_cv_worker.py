"""OpenCV contrib ``surface_matching`` PPF (``cv2.ppf_match_3d``, Drost et al. 2010) as a worker process, so that
opencv-contrib-python-headless can live in its own venv beside the project's opencv-python-headless:

    /tmp/cvc/bin/python benchmarks/ppf_cv_worker.py      # reads JSON lines on stdin, answers JSON lines

Requests: ``{"cmd": "train", "obj_id", "path"}`` (model points + normals (N, 6) float32 .npy, mm; answers the
training time) and ``{"cmd": "match", "path", "obj_ids", "top", "rel_scene_distance"}`` (scene points + normals
(M, 6) .npy, mm; per object the scene sampling step as a fraction of the scene's extent, OpenCV's convention,
and the fraction of sampled scene points used as references):
per object the ``top`` heaviest PPF poses, each refined by OpenCV's ICP, the one with the lowest ICP residual
kept (``pose`` 4x4 mm, ``votes``, ``residual``, ``t`` s). Only cv2 and numpy are imported (no partpose).
"""

import json
import sys
import time

import numpy as np


def main() -> int:
    import cv2

    ppf = cv2.ppf_match_3d
    rel_sampling, rel_distance, rel_scene_sample = 0.05, 0.05, 1.0 / 5.0
    if len(sys.argv) > 1:
        rel_sampling, rel_distance, rel_scene_sample = (float(x) for x in sys.argv[1].split(","))
    models: dict = {}
    out = sys.stdout
    print(json.dumps({"ready": True, "cv2": cv2.__version__}), file=out, flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        try:
            if req["cmd"] == "train":
                pc = np.load(req["path"]).astype(np.float32)
                t0 = time.perf_counter()
                det = ppf.PPF3DDetector(rel_sampling, rel_distance)
                det.trainModel(pc)
                models[int(req["obj_id"])] = (det, pc)
                print(json.dumps({"ok": True, "t": time.perf_counter() - t0}), file=out, flush=True)
            elif req["cmd"] == "match":
                scene = np.load(req["path"]).astype(np.float32)
                icp = ppf.ICP(30, 0.005, 2.5, 4)
                res = {}
                for oid in req["obj_ids"]:
                    det, pc = models[int(oid)]
                    t0 = time.perf_counter()
                    rsd = float(req.get("rel_scene_distance", {}).get(str(oid), rel_distance))
                    rss = float(req.get("rel_scene_sample", {}).get(str(oid), rel_scene_sample))
                    results = det.match(scene, rss, rsd)
                    results = sorted(results, key=lambda r: -r.numVotes)[: int(req.get("top", 5))]
                    best = None
                    if results:
                        _, results = icp.registerModelToScene(pc, scene, results)
                        best = min(results, key=lambda r: r.residual)
                    res[str(oid)] = {"t": time.perf_counter() - t0,
                                     "pose": None if best is None else np.asarray(best.pose).tolist(),
                                     "votes": 0 if best is None else int(best.numVotes),
                                     "residual": None if best is None else float(best.residual)}
                print(json.dumps({"ok": True, "results": res}), file=out, flush=True)
            else:
                print(json.dumps({"ok": False, "error": f"unknown cmd {req['cmd']!r}"}), file=out, flush=True)
        except Exception as e:  # report, keep serving
            print(json.dumps({"ok": False, "error": f"{type(e).__name__}: {e}"}), file=out, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
