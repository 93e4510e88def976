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


@dataclass(frozen=True)
class Config:
    cell: Path | None = arg(None, help="robot cell file (camera, hand-eye, bin, grippers, taught grasps): adds "
                            "base_from_obj and grasps to each answer")
    host: str = arg("127.0.0.1", help="address to listen on")
    port: int = arg(8080, help="HTTP port")
    models: Path | None = arg(None, help="models folder of the parts (default: the estimator's catalog, else "
                              f"./{CHECKOUT_MODELS}, the LM-O parts of a partpose checkout)")
    estimator: str = arg("auto", help="estimator to serve: 'auto' (the shipped keypoint estimator), "
                         "'package.module:Factory' or 'file.py:Factory'")
    workers: int = arg(1, help="inference threads")
    queue: int = arg(2, help="admitted requests that may wait for a worker; beyond workers+queue -> 503")
    timeout_s: float = arg(20.0, help="per-request time limit (504 when passed)")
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
    if config.queue < 0 or not config.timeout_s > 0 or not config.max_upload_mb > 0 or not config.max_image_mpx > 0:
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
    service = PoseService(estimator, catalog, cell=cell, limits=limits)
    twin = None
    if config.twin:
        from partpose.viewer.twin import DigitalTwin

        twin = DigitalTwin(catalog, cell=cell, host=config.host, port=config.twin_port)
    app = create_app(service, ServeSettings(workers=config.workers, queue=config.queue, timeout_s=config.timeout_s),
                     twin=twin)
    return app, service, twin


def main(config: Config) -> int:
    import uvicorn

    app, service, twin = build(config)
    where = f"http://{config.host}:{config.port}"
    print(f"partpose serve: {service.name} on {where} (API docs {where}/docs"
          + (f", digital twin {where}/ -> viser on port {twin.port}" if twin else "") + ")", flush=True)
    try:
        uvicorn.run(app, host=config.host, port=config.port, log_level=config.log_level, timeout_keep_alive=5)
    finally:
        if twin is not None:
            twin.close()
    return 0
