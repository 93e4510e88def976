"""FastAPI app of the pose service.

Admission control: ``POST /v1/estimate`` takes a ticket *before its body is read*; when ``workers + queue``
requests are already admitted the answer is an immediate 503 (``Retry-After: 1``) instead of a pile-up. An
admitted request is decoded and estimated in a bounded thread pool under a per-request timeout (504 when it
passes); its ticket is given back only when the worker thread really finishes, so a timed-out inference still
counts against capacity. The body size is limited by FastAPI's ``max_body_size`` (413 from ``Content-Length``
before reading, or while streaming a chunked upload). Every error is JSON ``{"detail": "..."}``.
"""

from __future__ import annotations

import asyncio
import html
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Annotated

from fastapi import FastAPI, File, Form, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException

from partpose.serve.service import IMAGE_TYPES, PoseService, RequestError

API_VERSION = "1"
ESTIMATE_PATH = "/v1/estimate"
CAMERA_EXAMPLE = '{"fx": 572.4114, "fy": 573.57043, "cx": 325.2611, "cy": 242.04899, "width": 640, "height": 480}'


@dataclass(frozen=True)
class ServeSettings:
    workers: int = 1  # inference threads
    queue: int = 2  # admitted requests waiting for a worker; more -> 503
    timeout_s: float = 20.0  # per request, decode + estimate + grasps (partpose serve: 90 s for depth presets)
    warmup: bool = True


# ----------------------------------------------------------------------------------------------- admission
class Ticket:
    __slots__ = ("_adm", "_done", "transferred")

    def __init__(self, adm: Admission):
        self._adm = adm
        self._done = False
        self.transferred = False

    def release(self) -> None:
        with self._adm._lock:
            if not self._done:
                self._done = True
                self._adm.in_use -= 1


class Admission:
    """A non-blocking counting semaphore: ``try_acquire`` returns a Ticket or None when full."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.in_use = 0
        self._lock = threading.Lock()

    def try_acquire(self) -> Ticket | None:
        with self._lock:
            if self.in_use >= self.capacity:
                return None
            self.in_use += 1
        return Ticket(self)


class _Counters:
    def __init__(self):
        self.lock = threading.Lock()
        self.by_status: dict[str, int] = {}

    def add(self, status: int) -> None:
        with self.lock:
            k = str(status)
            self.by_status[k] = self.by_status.get(k, 0) + 1


async def _send_json(send, status: int, detail: str, headers: dict[str, str] | None = None) -> None:
    resp = JSONResponse({"detail": detail}, status_code=status, headers=headers)
    await resp({"type": "http"}, None, send)


class EstimateGate:
    """Pure ASGI middleware on ``POST /v1/estimate``: content-type check (415) and admission (503), both before
    any of the body is read."""

    def __init__(self, app, admission: Admission, counters: _Counters, max_body_bytes: int):
        self.app = app
        self.admission = admission
        self.counters = counters
        self.max_body_bytes = int(max_body_bytes)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["path"] != ESTIMATE_PATH or scope["method"] != "POST":
            return await self.app(scope, receive, send)
        ctype = b""
        clen = None
        for k, v in scope.get("headers", ()):
            if k == b"content-type":
                ctype = v
            elif k == b"content-length":
                try:
                    clen = int(v)
                except ValueError:
                    clen = -1
        if clen is not None and (clen < 0 or clen > self.max_body_bytes):
            self.counters.add(413)
            return await _send_json(send, 413, f"upload of {clen} bytes is over the limit of {self.max_body_bytes} bytes"
                                    if clen >= 0 else "bad Content-Length header")
        if not ctype.lower().startswith(b"multipart/form-data"):
            self.counters.add(415)
            got = ctype.decode("latin-1")[:80] or "none"
            return await _send_json(send, 415, f"POST {ESTIMATE_PATH} needs multipart/form-data (got {got})")
        ticket = self.admission.try_acquire()
        if ticket is None:
            self.counters.add(503)
            return await _send_json(send, 503, f"busy: {self.admission.capacity} requests in flight; retry shortly",
                                    {"Retry-After": "1"})
        scope.setdefault("state", {})["ticket"] = ticket
        status_box = {}

        async def send_wrapper(message):
            if message["type"] == "http.response.start":
                status_box["s"] = message["status"]
            await send(message)

        limit = self.max_body_bytes
        seen = [0]

        async def receive_limited():
            message = await receive()
            if message["type"] == "http.request":
                seen[0] += len(message.get("body", b""))
                if seen[0] > limit:  # chunked upload without Content-Length
                    raise StarletteHTTPException(413, f"upload is over the limit of {limit} bytes")
            return message

        try:
            await self.app(scope, receive_limited, send_wrapper)
        finally:
            if not ticket.transferred:
                ticket.release()
            self.counters.add(status_box.get("s", 500))


# ----------------------------------------------------------------------------------------------- schema
class Error(BaseModel):
    detail: str


class PoseOut(BaseModel):
    obj_id: int
    score: float
    confident: bool = Field(True, description="score >= min_score; only confident poses get grasps")
    cam_from_obj: list[float] = Field(..., min_length=16, max_length=16,
                                      description="camera_from_object, 4x4 row-major, mm")
    base_from_obj: list[float] | None = Field(None, min_length=16, max_length=16,
                                              description="robot base_from_object (when a cell is configured)")
    no_grasp: str | None = Field(None, description="with a cell: why this pose got no grasp")


class EstimateResponse(BaseModel):
    poses: list[PoseOut]
    min_score: float = Field(0.0, description="confidence threshold (the estimator's verifier threshold or "
                             "--min-score)")
    grasps: list[dict] | None = Field(None, description="grasp candidates, when a robot cell is configured")
    timing_ms: dict[str, float]


class HealthResponse(BaseModel):
    status: str
    estimator: str
    warm: bool
    in_flight: int
    capacity: int
    workers: int
    timeout_s: float
    uptime_s: float
    responses: dict[str, int]
    objects: int
    cell: bool
    twin_url: str | None = None


class ObjectOut(BaseModel):
    obj_id: int
    diameter: float
    size: list[float]
    symmetric: bool


class ObjectsResponse(BaseModel):
    objects: list[ObjectOut]


ERRORS = {
    400: {"model": Error, "description": "corrupt image or malformed request"},
    413: {"model": Error, "description": "upload or image too large"},
    415: {"model": Error, "description": "not multipart/form-data, or an image that is not PNG/JPEG"},
    422: {"model": Error, "description": "bad camera JSON (e.g. NaN intrinsics), size mismatch, missing field"},
    503: {"model": Error, "description": "at capacity; retry after the Retry-After seconds"},
    504: {"model": Error, "description": "the estimate took longer than the per-request timeout"},
}


# ----------------------------------------------------------------------------------------------- app
def _validation_message(exc: RequestValidationError) -> str:
    """One line, one entry per field. A field that may be a file part or a text value (``Union[UploadFile, ...]``)
    fails once per branch; only the value branch's message is shown (the file branch only says "not a file")."""
    by_field: dict[str, list[str]] = {}
    for e in exc.errors():
        loc = [str(x) for x in e.get("loc", ()) if x != "body"]
        field = loc[0] if loc else "request"
        by_field.setdefault(field, []).append(str(e.get("msg", "invalid")))
    parts = []
    for field, msgs in list(by_field.items())[:5]:
        msgs = [m for m in msgs if "Expected UploadFile" not in m] or msgs
        parts.append(f"{field}: {'; '.join(dict.fromkeys(msgs))}")
    return "; ".join(parts) or "invalid request"


async def form_text(part: UploadFile | str | None, name: str) -> str | None:
    """A text form field sent either as a plain value or as a file part (``curl -F camera=@camera.json``)."""
    if part is None or isinstance(part, str):
        return part
    data = await part.read()
    if not data.strip():
        raise RequestError(f"{name}: the file part {part.filename!r} is empty", 422)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise RequestError(f"{name}: the file part {part.filename!r} is not UTF-8 text", 422) from None


async def form_positive_float(part: UploadFile | float | None, name: str) -> float | None:
    """A positive number sent as a plain value (validated by FastAPI) or as a file part (parsed here)."""
    if part is None or isinstance(part, (int, float)):
        return part
    text = await form_text(part, name)
    try:
        value = float(text.strip())
    except ValueError:
        raise RequestError(f"{name}: the file part {part.filename!r} is not a number ({text.strip()[:40]!r})",
                           422) from None
    if not math.isfinite(value) or value <= 0:
        raise RequestError(f"{name}: must be a positive number, got {value:g} (file part {part.filename!r})", 422)
    return value


def create_app(service: PoseService, settings: ServeSettings = ServeSettings(), twin=None) -> FastAPI:
    """``twin``: a ``partpose.viewer.twin.DigitalTwin`` (or anything with ``update(result)``, ``port``) or None."""
    executor = ThreadPoolExecutor(max_workers=settings.workers, thread_name_prefix="partpose-infer")
    admission = Admission(settings.workers + settings.queue)
    counters = _Counters()
    started = time.time()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if settings.warmup and not service.warm:
            await asyncio.get_running_loop().run_in_executor(executor, service.warmup)
        service.warm = True
        yield
        executor.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(
        title="partpose pose service",
        version=API_VERSION,
        description="6D pose of known parts from one camera image (+ optional depth); grasps when a robot cell is "
        "configured. Poses are 4x4 row-major matrices in millimetres.",
        lifespan=lifespan,
    )
    app.state.service = service
    app.state.admission = admission
    app.state.settings = settings
    app.state.twin = twin
    app.state.counters = counters
    app.add_middleware(EstimateGate, admission=admission, counters=counters,
                       max_body_bytes=service.limits.max_body_bytes)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        return JSONResponse({"detail": _validation_message(exc)}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return JSONResponse({"detail": detail}, status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestError)
    async def _request_error(request: Request, exc: RequestError):
        return JSONResponse({"detail": str(exc)}, status_code=exc.status)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        return JSONResponse({"detail": f"internal error: {type(exc).__name__}: {exc}"[:500]}, status_code=500)

    def _run_sync(image: bytes, camera: str, depth: bytes | None, depth_scale: float | None, capture: str | None):
        result = service.run(image, camera, depth, depth_scale, capture)
        if twin is not None:
            twin.update(result)  # non-blocking: the twin redraws the latest result in its own thread
        return result

    @app.post(ESTIMATE_PATH, response_model=EstimateResponse, response_model_exclude_none=True, responses=ERRORS,
              max_body_size=service.limits.max_body_bytes, summary="Estimate the 6D poses of the parts in an image")
    async def estimate(
        request: Request,
        image: Annotated[UploadFile, File(description="colour image, PNG or JPEG")],
        camera: Annotated[UploadFile | str, Form(
            description='intrinsics JSON, as a text field or a file part (`-F camera=@camera.json`): {"cam_K": 9 '
            'numbers | "fx","fy","cx","cy", "width", "height", "dist"?, "depth_scale"?}', examples=[CAMERA_EXAMPLE])],
        depth: Annotated[UploadFile, File(description="optional depth PNG (uint16, value * depth_scale = mm)")] = None,
        depth_scale: Annotated[UploadFile | Annotated[float, Field(gt=0)] | None, Form(
            description="mm per depth unit (default: camera's, else 1); a number or a file part holding one")] = None,
        base_from_gripper: Annotated[UploadFile | str | None, Form(
            description="eye-in-hand cells: robot pose at capture, JSON list of 16 numbers row-major, mm; text or "
            "a file part")] = None,
    ):
        t0 = time.perf_counter()
        for name, up in (("image", image), ("depth", depth)):
            if up is None:
                continue
            ct = (up.content_type or "").split(";")[0].strip().lower()
            if ct not in IMAGE_TYPES and ct not in ("", "application/octet-stream"):
                raise RequestError(f"{name}: content type {ct!r} is not image/png or image/jpeg", 415)
        camera = await form_text(camera, "camera")
        depth_scale = await form_positive_float(depth_scale, "depth_scale")
        base_from_gripper = await form_text(base_from_gripper, "base_from_gripper")
        img_bytes = await image.read()
        depth_bytes = await depth.read() if depth is not None else None
        ticket = request.scope.get("state", {}).get("ticket")
        loop = asyncio.get_running_loop()
        try:
            fut = executor.submit(_run_sync, img_bytes, camera, depth_bytes, depth_scale, base_from_gripper)
        except RuntimeError:  # executor shut down
            raise RequestError("service is shutting down", 503) from None
        if ticket is not None:
            ticket.transferred = True
            fut.add_done_callback(lambda _f: ticket.release())
        try:
            result = await asyncio.wait_for(asyncio.wrap_future(fut, loop=loop), timeout=settings.timeout_s)
        except TimeoutError:
            raise RequestError(f"estimate did not finish within {settings.timeout_s:g} s", 504) from None
        out = result.to_json()
        out["timing_ms"]["total"] = (time.perf_counter() - t0) * 1000
        return out

    @app.get("/v1/health", response_model=HealthResponse, summary="Liveness, load and counters")
    async def health(request: Request):
        with counters.lock:
            responses = dict(counters.by_status)
        return {
            "status": "ok" if service.warm else "warming",
            "estimator": service.name,
            "warm": service.warm,
            "in_flight": admission.in_use,
            "capacity": admission.capacity,
            "workers": settings.workers,
            "timeout_s": settings.timeout_s,
            "uptime_s": time.time() - started,
            "responses": responses,
            "objects": len(service.catalog),
            "cell": service.cell is not None,
            "twin_url": _twin_url(request),
        }

    @app.get("/v1/objects", response_model=ObjectsResponse, summary="The parts in the catalog (mm)")
    async def objects():
        out = []
        cat = service.catalog
        for oid in cat.obj_ids:
            info = cat.info(oid)
            out.append({
                "obj_id": oid,
                "diameter": float(info.get("diameter", 0.0)),
                "size": [float(info.get(f"size_{a}", 0.0)) for a in "xyz"],
                "symmetric": bool(any(k.startswith("symmetries") and info[k] for k in info)),
            })
        return {"objects": out}

    def _twin_url(request: Request) -> str | None:
        if twin is None:
            return None
        host = request.url.hostname or "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{twin.port}/"

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    @app.get("/twin", response_class=HTMLResponse, summary="Digital twin of the cell (embeds the viser viewer)")
    async def twin_page(request: Request):
        return HTMLResponse(twin_html(_twin_url(request), service.name))

    return app


def twin_html(url: str | None, estimator: str) -> str:
    estimator = html.escape(estimator)
    if url is None:
        body = "<p style='padding:2em'>The digital twin is disabled (started with --no-twin).</p>"
    else:
        body = f"<iframe id='twin' src='{html.escape(url, quote=True)}' title='partpose digital twin'></iframe>"
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>partpose digital twin</title>
<style>html,body{{margin:0;height:100%;font-family:sans-serif;background:#222;color:#ddd}}
header{{height:28px;line-height:28px;padding:0 10px;font-size:14px;background:#111}}
#twin{{border:0;width:100%;height:calc(100% - 28px);display:block}}</style></head>
<body><header>partpose digital twin &mdash; estimator: {estimator} &mdash; updates after each
<code>POST /v1/estimate</code> &mdash; <a style="color:#8cf" href="/docs">API</a></header>
{body}</body></html>"""
