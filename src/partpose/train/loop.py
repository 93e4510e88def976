"""Training loop for the keypoint network and the dense-correspondence network (``train/tasks.py``): AdamW + warm-up/cosine LR, atomic checkpoints every few minutes and
resume, rich progress bar with img/s, a JSONL metrics log, periodic dev evaluation (learning curve: ADD(-S) 0.1 d
recall against training images seen). CPU by default; AMP on CUDA; DistributedDataParallel under torchrun."""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class TrainConfig:
    data: Path
    out: Path
    preset: str = "lite0"
    models: Path | None = None  # models folder (default: DATA/models)
    split: str = "train_synth"
    batch_size: int = 8
    max_images: int = 40000  # training length in images seen (defines the LR schedule)
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_images: int = 800
    num_workers: int = 1
    threads: int = 1
    ckpt_every_s: float = 300.0
    dev_data: Path | None = None  # BOP dataset with a test split for the learning curve (never trained on)
    dev_every_images: int = 4000
    dev_max_images: int = 40
    seed: int = 0
    device: str = "auto"  # auto: cuda when available, else cpu
    amp: bool = True  # on CUDA only
    overrides: dict = field(default_factory=dict)  # KeypointNetConfig field overrides
    augment: bool = True
    progress: bool = True
    limit_items: int = 0  # use only the first N training images (tests)
    crops_per_image: int = 2  # consecutive crops from one decoded image (amortises decoding on CPU)
    init_weights: Path | None = None  # exported weights (e.g. the shipped ones) to start from; no optimiser state


def _dist_info():
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return ws, rank, local


def lr_at(images: int, cfg: TrainConfig) -> float:
    if images < cfg.warmup_images:
        return cfg.lr * max(images, 1) / cfg.warmup_images
    p = min((images - cfg.warmup_images) / max(cfg.max_images - cfg.warmup_images, 1), 1.0)
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * p)))


def _atomic_save(obj, path):
    import torch

    from partpose.data.io import atomic_path

    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


def object_keypoints(catalog) -> dict[int, np.ndarray]:
    return {oid: np.asarray(catalog[oid].keypoints, dtype=np.float64) for oid in catalog.obj_ids}


def train(cfg: TrainConfig) -> dict:
    import torch
    import torch.distributed as tdist

    from partpose.data.catalog import Catalog
    from partpose.errors import InputError
    from partpose.train.data import AugmentConfig, collate, list_images
    from partpose.train.tasks import make_task

    ws, rank, local = _dist_info()
    if ws > 1 and not tdist.is_initialized():
        tdist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if cfg.device == "auto":
        device = torch.device(f"cuda:{local}" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(cfg.device)
    if device.type == "cpu" and cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed + rank)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    models_dir = Path(cfg.models) if cfg.models else Path(cfg.data) / "models"
    catalog = Catalog.from_dir(models_dir)
    obj_ids = catalog.obj_ids
    task = make_task(cfg.preset, cfg.overrides, catalog)

    ckpt_path = out / "last.pt"
    state = None
    if ckpt_path.exists():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if state.get("obj_ids") != obj_ids:
            raise InputError(f"{ckpt_path}: checkpoint objects {state.get('obj_ids')} differ from {obj_ids}")
        if state.get("family", "keypoint") != task.family:
            raise InputError(f"{ckpt_path}: a {state.get('family', 'keypoint')} checkpoint, not {task.family} "
                             f"({cfg.preset}); use another --out")
        task.restore(state)
    model = task.build_model(resumed=state is not None or cfg.init_weights is not None)
    if state is not None:
        model.load_state_dict(state["model"])
    elif cfg.init_weights is not None:  # continue a shipped model in a new run (a warm restart of the schedule)
        blob = torch.load(cfg.init_weights, map_location="cpu", weights_only=False)
        sd = blob.get("state_dict") if isinstance(blob, dict) else None
        if sd is None or blob.get("obj_ids") != obj_ids:
            raise InputError(f"{cfg.init_weights}: not exported weights of a {task.family} network for objects "
                             f"{obj_ids}")
        try:
            model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in sd.items()})
        except RuntimeError as e:
            raise InputError(f"{cfg.init_weights}: does not fit the {cfg.preset} network ({str(e)[:200]})") from None
    model = model.to(device)
    if device.type == "cpu":
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg.lr,
                            weight_decay=cfg.weight_decay)
    if state is not None:
        opt.load_state_dict(state["opt"])
    use_amp = bool(cfg.amp and device.type == "cuda")
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    images_seen = int(state["images_seen"]) if state else 0
    step = int(state["step"]) if state else 0
    best_dev = float(state.get("best_dev", -1.0)) if state else -1.0
    ddp_model = model
    if ws > 1:
        ddp_model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local] if device.type == "cuda" else None)

    items = list_images(cfg.data, cfg.split)
    if cfg.limit_items:
        items = items[: cfg.limit_items]
    items = items[rank::ws]
    ds = task.dataset(cfg.data, cfg.split, AugmentConfig(enabled=cfg.augment), cfg.seed + 1000 * rank, items)

    class _Sampler(torch.utils.data.Sampler):
        """Endless shuffled keys (epoch, scene_id, im_id); the image list is rescanned every epoch so that a run
        started while ``partpose synth`` is still writing uses the new images as they appear."""

        def __init__(self, start):
            self.start = start

        def __iter__(self):
            nonlocal items
            seen = self.start
            epoch = 0
            while True:
                if not cfg.limit_items:
                    fresh = list_images(cfg.data, cfg.split)[rank::ws]
                    if len(fresh) >= len(items):
                        items = fresh
                        ds.items = items
                perm = np.random.default_rng((cfg.seed, rank, epoch, seen)).permutation(len(items))
                for j in perm:
                    seen += 1
                    sid, im = items[int(j)]
                    for sub in range(max(cfg.crops_per_image, 1)):
                        yield (epoch, sid, im, sub)
                epoch += 1

    per_rank_seen = images_seen // ws
    loader = torch.utils.data.DataLoader(ds, batch_size=cfg.batch_size, sampler=_Sampler(per_rank_seen),
                                         num_workers=cfg.num_workers, collate_fn=collate,
                                         persistent_workers=cfg.num_workers > 0,
                                         prefetch_factor=4 if cfg.num_workers else None)
    log_path = out / "metrics.jsonl"
    is_main = rank == 0
    if is_main:
        (out / "train_config.json").write_text(json.dumps({k: str(v) if isinstance(v, Path) else v
                                                            for k, v in asdict(cfg).items()}, indent=1))

    def log(rec):
        if is_main:
            with open(log_path, "a") as f:
                f.write(json.dumps(rec) + "\n")

    def export(path, extra):
        task.export(path, model, {"images_seen": images_seen, "preset": cfg.preset, **extra})

    def checkpoint():
        if not is_main:
            return
        _atomic_save({"model": model.state_dict(), "opt": opt.state_dict(), "images_seen": images_seen, "step": step,
                      "obj_ids": obj_ids, "best_dev": best_dev, "family": task.family, **task.state()}, ckpt_path)
        export(out / "weights_last.pt", {})

    def dev_eval():
        nonlocal best_dev
        if not is_main or cfg.dev_data is None:
            return None
        from partpose.train.deveval import add_recall, predict_dataset

        model.eval()
        t0 = time.time()
        if hasattr(task, "dev_metrics"):  # a task with its own dev score (the detector: box recall)
            rec = task.dev_metrics(model, cfg.dev_data, cfg.dev_max_images)
            score, per_obj = rec["score"], rec.get("det_per_object")
            entry = {"kind": "dev", "images_seen": images_seen, **rec}
        else:
            rows, _ = predict_dataset(task.estimator(model), cfg.dev_data)
            rec = add_recall(rows, cfg.dev_data)
            score, per_obj = rec["mean"], rec["per_object"]
            entry = {"kind": "dev", "images_seen": images_seen, "add01_mean": rec["mean"],
                     "add01_per_object": rec["per_object"], "n_targets": rec["n_targets"],
                     **{k: rec[k] for k in ("add_0.3d", "add_0.5d", "proj2d_5px", "proj2d_20px", "proj2d_50px",
                                            "detected")}}
        model.train()
        entry.update({"eval_s": time.time() - t0, "time": time.time()})
        export(out / f"weights_{images_seen:07d}.pt", {"dev_score": score})  # snapshot per dev point
        log(entry)
        if score > best_dev:
            best_dev = score
            export(out / "weights_best.pt", {"dev_score": score, "dev_per_object": per_obj})
        return entry

    import signal

    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    stop = {"flag": False}

    def _on_term(signum, frame):  # checkpoint and stop cleanly on SIGTERM (kill PID)
        stop["flag"] = True

    if is_main:
        with contextlib.suppress(ValueError):  # ValueError: not the main thread (no handler there)
            signal.signal(signal.SIGTERM, _on_term)
    model.train()
    t_last_ckpt = time.time()
    next_dev = (images_seen // cfg.dev_every_images + 1) * cfg.dev_every_images if cfg.dev_every_images else None
    t_window, n_window = time.time(), 0
    ips = 0.0
    last = {}
    prog = Progress(TextColumn("[bold]train[/] {task.fields[preset]}"), BarColumn(),
                    TextColumn("{task.completed:>7.0f}/{task.total:.0f} img"), TextColumn("{task.fields[stats]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), disable=not (cfg.progress and is_main))
    with prog:
        bar = prog.add_task("train", total=cfg.max_images, completed=images_seen, preset=cfg.preset, stats="")
        it = iter(loader)
        while images_seen < cfg.max_images and not stop["flag"]:
            batch = next(it)
            lr = lr_at(images_seen, cfg)
            for g in opt.param_groups:
                g["lr"] = lr
            with torch.autocast(device_type=device.type, dtype=torch.float16, enabled=use_amp):
                out_ = task.forward(ddp_model, batch, device)
            losses = task.losses(model, out_, batch, device, images_seen / max(cfg.max_images, 1))
            opt.zero_grad(set_to_none=True)
            scaler.scale(losses["loss"]).backward()
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            scaler.step(opt)
            scaler.update()
            step += 1
            images_seen += batch["image"].shape[0] * ws
            n_window += batch["image"].shape[0] * ws
            now = time.time()
            if now - t_window > 5:
                ips = n_window / (now - t_window)
                t_window, n_window = now, 0
            last = {k: float(v.detach()) for k, v in losses.items()}
            if step % 10 == 0 or step <= 2:
                log({"kind": "train", "step": step, "images_seen": images_seen, "lr": lr, "img_s": ips, **last,
                     "time": now})
            prog.update(bar, completed=images_seen,
                        stats=" ".join(f"{k} {v:.3f}" for k, v in list(last.items())[:4]) + f" {ips:.1f} img/s")
            if now - t_last_ckpt > cfg.ckpt_every_s:
                checkpoint()
                t_last_ckpt = now
            if next_dev is not None and images_seen >= next_dev:
                checkpoint()
                dev_eval()
                next_dev += cfg.dev_every_images
    checkpoint()
    final = None
    if cfg.dev_every_images and images_seen % cfg.dev_every_images and not stop["flag"]:
        final = dev_eval()
    if ws > 1:
        tdist.destroy_process_group()
    return {"images_seen": images_seen, "step": step, "last": last, "dev": final, "img_s": ips}
