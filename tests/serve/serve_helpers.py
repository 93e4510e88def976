"""Helpers and fixtures shared by tests/serve and tests/viewer: the real server under uvicorn on 127.0.0.1."""

import socket
import threading
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
MINI = REPO / "examples" / "lmo_mini"
LMO_RGB = REPO.parent / "shared" / "data" / "lmo" / "test" / "000002" / "rgb" / "000003.png"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveServer:
    """The real app under uvicorn on 127.0.0.1 in a background thread."""

    def __init__(self, app):
        import uvicorn

        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning",
                                                    lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self):
        self.thread.start()
        t0 = time.time()
        while not self.server.started:
            if time.time() - t0 > 60 or not self.thread.is_alive():
                raise RuntimeError("server did not start")
            time.sleep(0.05)
        return self

    def __exit__(self, *a):
        self.server.should_exit = True
        self.thread.join(10)


@pytest.fixture(scope="session")
def mini_catalog():
    from partpose.data.catalog import Catalog

    return Catalog.from_dir(MINI / "models")


@pytest.fixture(scope="session")
def lmo_image_bytes() -> bytes:
    p = LMO_RGB if LMO_RGB.exists() else MINI / "test" / "000002" / "rgb" / "000003.png"
    return p.read_bytes()


@pytest.fixture(scope="session")
def lmo_depth_bytes() -> bytes:
    return (MINI / "test" / "000002" / "depth" / "000003.png").read_bytes()


@pytest.fixture(scope="session")
def camera_json() -> str:
    return (REPO / "examples" / "camera_lmo.json").read_text()


def make_estimator(catalog, spec: str = "rgb-dense"):
    """A real preset pipeline (default: the fast RGB one; ``"auto"`` adds registration for depth requests)."""
    from partpose.serve.estimator import load_estimator

    return load_estimator(spec, catalog)


@pytest.fixture(scope="session")
def server(mini_catalog):
    from partpose.serve.app import ServeSettings, create_app
    from partpose.serve.service import Limits, PoseService

    svc = PoseService(make_estimator(mini_catalog), mini_catalog, limits=Limits(max_body_bytes=4 * 1024 * 1024))
    app = create_app(svc, ServeSettings(workers=1, queue=2, timeout_s=30))
    with LiveServer(app) as s:
        s.service = svc
        yield s
