"""Learning curve from a run's ``metrics.jsonl``: dev ADD(-S) 0.1 d recall (and train loss) against images seen.

    python -m partpose.train.curve RUN_DIR [--png OUT.png] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def read_curve(run_dir) -> dict:
    """-> {"dev": [{images_seen, add01_mean, add01_per_object}], "train": [{images_seen, loss, seg, vec, img_s}]}.
    A resumed run may log an images_seen twice; the later record wins."""
    dev: dict[int, dict] = {}
    tr: dict[int, dict] = {}
    lines = (Path(run_dir) / "metrics.jsonl").read_text().splitlines()
    posthoc = Path(run_dir) / "posthoc_dev.jsonl"  # dev metrics computed afterwards on saved weights
    if posthoc.exists():
        lines = posthoc.read_text().splitlines() + lines
    for line in lines:
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        if r.get("kind") == "dev":
            if int(r["images_seen"]) in dev and "proj2d_20px" in dev[int(r["images_seen"])] and "proj2d_20px" not in r:
                continue
            dev[int(r["images_seen"])] = {k: r[k] for k in ("images_seen", "add01_mean", "add01_per_object", "add_0.3d",
                                                              "add_0.5d", "proj2d_5px", "proj2d_20px", "proj2d_50px",
                                                              "detected", "det_recall", "ap50", "kp_sigma_px",
                                                              "det_per_object") if k in r}
        elif r.get("kind") == "train":
            tr[int(r["images_seen"])] = {k: v for k, v in r.items() if k not in ("kind", "step", "time")}
    return {"dev": [dev[k] for k in sorted(dev)], "train": [tr[k] for k in sorted(tr)]}


def smooth_train(train: list[dict], every: int = 2000) -> list[dict]:
    """Mean train losses (every logged loss term: seg/vec for the keypoint net, mask/xyz/pm/... for the dense net)
    in windows of ``every`` images."""
    out, buf, edge = [], [], every
    for r in train:
        if r["images_seen"] > edge and buf:
            keys = [k for k in buf[0] if k not in ("images_seen", "img_s", "lr")]
            out.append({"images_seen": edge, **{k: sum(b.get(k) or 0 for b in buf) / len(buf) for k in keys},
                        "img_s": sum(b.get("img_s") or 0 for b in buf) / len(buf)})
            buf, edge = [], edge + every * ((r["images_seen"] - edge) // every + 1)
        buf.append(r)
    return out


def plot(curve: dict, path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    d = curve["dev"]
    ax[0].plot([r["images_seen"] for r in d], [r["add01_mean"] for r in d], "o-", label="ADD(-S) 0.1d")
    for k in ("add_0.3d", "proj2d_20px", "proj2d_50px", "det_recall", "ap50"):  # det_*: the part detector
        pts = [(r["images_seen"], r[k]) for r in d if k in r]
        if pts:
            ax[0].plot(*zip(*pts), ".--", label=k)
    ax[0].legend(fontsize=7)
    ax[0].set_xlabel("training images seen (crops)")
    ax[0].set_ylabel("dev recall (LM-O, 40 real images)")
    ax[0].grid(alpha=0.3)
    t = smooth_train(curve["train"], 1000)
    for k in [k for k in (t[0] if t else {}) if k not in ("images_seen", "img_s", "loss")]:
        ax[1].plot([r["images_seen"] for r in t], [r[k] for r in t], label=k)
    ax[1].set_xlabel("training images seen (crops)")
    ax[1].legend()
    ax[1].grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("run")
    ap.add_argument("--png", default="")
    ap.add_argument("--json", default="")
    a = ap.parse_args(argv)
    c = read_curve(a.run)
    extra = ("add_0.3d", "proj2d_20px", "proj2d_50px", "detected", "det_recall", "ap50", "kp_sigma_px")
    print(f"{'images':>8} {'ADD(-S)0.1d':>12} " + " ".join(f"{k:>11}" for k in extra) + "  per object ADD(-S) 0.1d")
    for r in c["dev"]:
        per = " ".join(f"{k}:{v:.2f}" for k, v in r["add01_per_object"].items())
        ex = " ".join(f"{r[k]:>11.3f}" if k in r else f"{'-':>11}" for k in extra)
        print(f"{r['images_seen']:>8} {r['add01_mean']:>12.3f} {ex}  {per}")
    if a.json:
        Path(a.json).write_text(json.dumps({"dev": c["dev"], "train_smoothed": smooth_train(c["train"], 2000)}, indent=1))
    if a.png:
        plot(c, a.png, title=str(a.run))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
