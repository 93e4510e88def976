"""``partpose serve``: the HTTP pose service (FastAPI + uvicorn) and its web digital twin (viser)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from partpose.cli.config import arg

HELP = ("HTTP pose service: POST /v1/estimate (image + camera [+ depth]) -> poses (+ grasps with --cell); "
        "digital twin at GET /.")

#: Tried when neither --models nor the estimator gives a catalog: the LM-O parts of a partpose checkout, relative
#: to the current folder (the package ships no meshes, so an installed package needs --models or such an estimator).
CHECKOUT_MODELS = Path("examples/lmo_mini/models")
#: Default per-request time limits (s): estimators that may register depth (``auto``, ``rgbd-*``) / the others.
DEPTH_TIMEOUT_S = 90.0
RGB_TIMEOUT_S = 20.0


def default_timeout_s(spec: str) -> float:
    return DEPTH_TIMEOUT_S if spec == "auto" or spec.startswith("rgbd-") else RGB_TIMEOUT_S


@dataclass(frozen=True)
class Config:
    cell: Path | None = arg(None, help="robot cell file (camera, hand-eye, bin, grippers, taught grasps): adds "
                            "base_from_obj and grasps to each answer")
    host: str = arg("127.0.0.1", help="address to listen on")
    port: int = arg(8080, help="HTTP port")
    models: Path | None = arg(None, help="models folder of the parts (default: the estimator's catalog, else "
                              f"./{CHECKOUT_MODELS}, the LM-O parts of a partpose checkout)")
    estimator: str = arg("auto", help="estimator to serve: 'auto' (rgbd-registration+refine for requests with depth, "
                         "rgb-dense+refine without), a preset (partpose predict --help lists them), "
                         "'package.module:Factory' or 'file.py:Factory'")
    workers: int = arg(1, help="inference threads")
    queue: int = arg(2, help="admitted requests that may wait for a worker; beyond workers+queue -> 503")
    timeout_s: float | None = arg(None, help="per-request time limit, s (504 when passed; default: "
                                  f"{DEPTH_TIMEOUT_S:g} for auto and the rgbd-* presets -- registration takes ~24 s "
                                  f"a frame on 2 busy cores -- else {RGB_TIMEOUT_S:g})")
    min_score: float | None = arg(None, help="poses scoring below this are answered with confident: false and get no "
                                  "grasp (default: the estimator's verifier threshold, 0 without a verifier)")
    max_upload_mb: float = arg(32.0, help="request body limit (413 above)")
    max_image_mpx: float = arg(16.8, help="largest accepted image, megapixels (413 above)")
    twin: bool = arg(True, help="serve the viser digital twin (on --twin-port) and embed it at GET /")
    twin_port: int = arg(8081, help="port of the viser server of the digital twin")
    threads: int = arg(0, help="torch intra-op threads for inference (0: torch's default)")
    log_level: str = arg("info", help="uvicorn log level", choices=["critical", "error", "warning", "info", "debug"])


def build(config: Config):
    """(app, service, twin) for ``config``; the estimator is loaded here, once."""
    from partpose.data.catalog import Catalog
    from partpose.errors import InputError
    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.estimator import load_estimator
    from partpose.serve.service import Limits, PoseService

    for name, v in (("--workers", config.workers), ("--port", config.port), ("--twin-port", config.twin_port)):
        if v < 1:
            raise InputError(f"{name} must be >= 1, got {v}")
    timeout_s = config.timeout_s if config.timeout_s is not None else default_timeout_s(config.estimator)
    if config.queue < 0 or not timeout_s > 0 or not config.max_upload_mb > 0 or not config.max_image_mpx > 0:
        raise InputError("--queue must be >= 0 and --timeout-s, --max-upload-mb, --max-image-mpx positive")
    if config.threads > 0:
        import torch

        torch.set_num_threads(config.threads)
    catalog = Catalog.from_dir(config.models) if config.models is not None else None
    estimator = load_estimator(config.estimator, catalog)
    if catalog is None:
        catalog = getattr(estimator, "catalog", None)
    if catalog is None:
        if not CHECKOUT_MODELS.is_dir():
            raise InputError(f"no models folder: pass --models DIR (the estimator has no catalog and ./{CHECKOUT_MODELS}"
                             " is not here)")
        catalog = Catalog.from_dir(CHECKOUT_MODELS)
    cell = None
    if config.cell is not None:
        from partpose.serve.cell import CellAdapter

        cell = CellAdapter.from_json(config.cell)
    limits = Limits(max_body_bytes=int(config.max_upload_mb * 1024 * 1024),
                    max_image_pixels=int(config.max_image_mpx * 1e6))
    service = PoseService(estimator, catalog, cell=cell, limits=limits, min_score=config.min_score)
    twin = None
    if config.twin:
        from partpose.viewer.twin import DigitalTwin

        twin = DigitalTwin(catalog, cell=cell, host=config.host, port=config.twin_port)
    app = create_app(service, ServeSettings(workers=config.workers, queue=config.queue, timeout_s=timeout_s),
                     twin=twin)
    return app, service, twin


def main(config: Config) -> int:
    import uvicorn

    app, service, twin = build(config)
    where = f"http://{config.host}:{config.port}"
    from partpose.serve.estimator import confidence_threshold

    thr = service.min_score if service.min_score is not None else confidence_threshold(service.estimator)
    print(f"partpose serve: {service.name} on {where}, min_score {thr:g} (API docs {where}/docs"
          + (f", digital twin {where}/ -> viser on port {twin.port}" if twin else "") + ")", flush=True)
    try:
        uvicorn.run(app, host=config.host, port=config.port, log_level=config.log_level, timeout_keep_alive=5)
    finally:
        if twin is not None:
            twin.close()
    return 0
