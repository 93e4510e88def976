"""The synthetic data generator: scenes -> renders -> BOP files, in parallel worker processes, resumable.

Work is cut into *units*: one image for ``flying`` scenes, one physics arrangement seen from
``views_per_scene`` cameras for ``bin`` / ``table`` scenes. A unit is a pure function of (settings, seed, unit
index), so the dataset does not depend on the number of workers, on their scheduling or on interruptions.

This module plans the units and runs them (in this process, a ``spawn`` process pool or Ray actors); what a
dataset contains is ``synth.settings``, what each image shows ``synth.scenes``, how a unit is made and written
``synth.worker``.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

from partpose.errors import InputError, PartposeError
from partpose.synth.settings import LMO_CAMERA, PASTE_FIELDS, SCENES, SynthSettings
from partpose.synth.worker import BANK_SUPERSAMPLE, Worker, WorkerSpec

# re-exported: ``from partpose.synth.engine import SynthSettings, LMO_CAMERA, Worker, ...`` keeps working
__all__ = ["BANK_SUPERSAMPLE", "LMO_CAMERA", "PASTE_FIELDS", "SCENES", "SynthReport", "SynthSettings", "Worker",
           "WorkerSpec", "generate", "plan", "prepare_models", "ray_init"]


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
