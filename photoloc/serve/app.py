"""The FastAPI application of `photoloc serve`: the routes, the token and origin checks, the body limit.

    POST /localize   one JPEG/PNG (multipart field "image", or the raw body as image/jpeg, image/png or
                     application/octet-stream); query fx, fy, cx, cy (the query camera, px) and timestamp (s)
    WS   /track      binary messages = frames, one pose message per processed frame (a Tracker per connection,
                     or ?mode=localize: each frame on its own); frames that arrive while one is in work are
                     dropped and counted (never queued); a text message {"fx","fy","cx","cy"} sets the
                     intrinsics of the frames after it
    WS   /events     every answer of this process, as JSON (what the live page draws)
    GET  /health, /metrics (Prometheus text), /map (keyframes, points, bounds), /docs (OpenAPI), / (the page)

Errors are JSON {"detail": reason} with 4xx: 400 bad image or intrinsics, 401 token, 403 origin or host,
413 body too large, 415 content type, 503 queue full. CORS is closed (no CORS headers; a request whose Origin
is not this server is refused, "Origin: null" included).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, AsyncIterator
from urllib.parse import parse_qs, urlsplit

from fastapi import FastAPI, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from prometheus_client import CONTENT_TYPE_LATEST, disable_created_metrics

from photoloc.errors import DataError
from photoloc.serve.service import Busy, LocalizationService, ServiceLimits
from photoloc.serve.track import FrameSession

__all__ = ["ServeOptions", "create_app", "app_from_env", "STATIC", "ENV_OPTIONS"]

STATIC = Path(__file__).with_name("static")
ENV_OPTIONS = "PHOTOLOC_SERVE_OPTIONS"  # JSON ServeOptions for the --workers processes (app_from_env)
IMAGE_TYPES = ("image/jpeg", "image/png", "application/octet-stream")
_LOCALIZE_BODY = {"requestBody": {"required": True, "content": {
    "multipart/form-data": {"schema": {"type": "object", "required": ["image"],
                                       "properties": {"image": {"type": "string", "format": "binary"}}}},
    "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
    "image/png": {"schema": {"type": "string", "format": "binary"}},
    "application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}}}


@dataclass(frozen=True)
class ServeOptions:
    """What create_app needs: the map and checkpoint, the token (None: no token), whether the bind address is
    loopback only (then only loopback Host headers are served: no DNS rebinding), the limits, and whether query
    intrinsics other than the map's camera are taken as right (LocalizerConfig.trust_intrinsics)."""

    map: str
    checkpoint: str | None = None
    token: str | None = None
    loopback: bool = True
    max_body_bytes: int = ServiceLimits.max_body_bytes
    max_pixels: int = ServiceLimits.max_pixels
    max_queue: int = ServiceLimits.max_queue
    trust_intrinsics: bool = False

    def limits(self) -> ServiceLimits:
        return ServiceLimits(max_body_bytes=self.max_body_bytes, max_pixels=self.max_pixels, max_queue=self.max_queue)


class BodyTooLarge(Exception):
    pass


_LOOPBACK_HOSTS = {"127.0.0.1", "localhost", "::1", "[::1]"}


def _host_only(value: str) -> str:
    """'host:port' or '[v6]:port' -> host."""
    if value.startswith("["):
        return value[:value.find("]") + 1]
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


COOKIE = "photoloc_token"


def _cookie(header: str) -> str:
    for part in header.split(";"):
        name, _, value = part.strip().partition("=")
        if name == COOKIE:
            return value
    return ""


class Guard:
    """Pure ASGI middleware, for HTTP and WebSocket alike: the Host check (loopback binds), the Origin check
    (CORS closed: a browser page of another origin is refused), the token (Authorization: Bearer T, or
    ?token=T, or the cookie that GET /?token=T sets for the page's own requests) and the body limit
    (Content-Length first, then counted). Every HTTP answer carries `Server-Timing: app;dur=MS`: the
    server's time from the request's arrival in the app to its answer's headers."""

    def __init__(self, app: Any, token: str | None, loopback: bool, max_body_bytes: int, metrics: Any):
        self.app, self.token, self.loopback, self.max_body, self.metrics = app, token, loopback, max_body_bytes, metrics

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        entered = time.perf_counter()
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host", "")
        problem = None
        if self.loopback and _host_only(host) not in _LOOPBACK_HOSTS:
            problem = (403, f"host {host!r} is not served: this server listens on loopback only")
        origin = headers.get("origin")
        # "null" (a sandboxed iframe, a file: page, a redirect across origins) is another origin like any other
        if problem is None and origin is not None and (origin == "null" or urlsplit(origin).netloc != host):
            problem = (403, f"cross-origin request from {origin[:100] or '(empty)'} refused (CORS is closed)")
        set_cookie = False
        if problem is None and self.token is not None:
            given = headers.get("authorization", "")
            given = given[7:] if given.lower().startswith("bearer ") else ""
            if not given:
                given = (parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token") or [""])[0]
                set_cookie = bool(given) and scope["type"] == "http" and scope["path"] == "/"
            if not given:
                given = _cookie(headers.get("cookie", ""))
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                problem = (401, "missing or wrong token (send Authorization: Bearer TOKEN, or ?token=TOKEN)")
        if problem is None and scope["type"] == "http":
            length = headers.get("content-length")
            if length is not None and (not length.isdigit() or int(length) > self.max_body):
                problem = (413, f"request body of {length} bytes is larger than the limit {self.max_body}")
        if problem is not None:
            self.metrics.requests.labels("guard", str(problem[0])).inc()
            self.metrics.rejected.labels({401: "token", 403: "origin", 413: "too_large"}[problem[0]]).inc()
            if scope["type"] == "websocket":  # closing before accepting answers the handshake with HTTP 403
                await send({"type": "websocket.close", "code": 1008, "reason": problem[1][:120]})
                return
            response = JSONResponse({"detail": problem[1]}, status_code=problem[0],
                                    headers={"WWW-Authenticate": "Bearer"} if problem[0] == 401 else None)
            return await response(scope, receive, send)
        if scope["type"] == "http":
            seen, status = 0, [0]

            async def sent(message: dict) -> None:
                if message["type"] == "http.response.start":
                    status[0] = message["status"]
                    # the server's own time for this request, as browsers' developer tools and clients read it
                    timing = f"app;dur={1000 * (time.perf_counter() - entered):.2f}".encode("latin-1")
                    extra = [(b"server-timing", timing)]
                    if set_cookie:  # the page opened with ?token=: its scripts, fetches and WebSockets carry it
                        cookie = f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict"
                        extra.append((b"set-cookie", cookie.encode("latin-1")))
                    message = {**message, "headers": [*message.get("headers", []), *extra]}
                await send(message)

            async def counted() -> dict:
                nonlocal seen
                message = await receive()
                seen += len(message.get("body", b""))
                if seen > self.max_body:
                    raise BodyTooLarge()
                return message
            try:
                await self.app(scope, counted, sent)
            finally:  # the router put the matched route in the scope
                route = getattr(scope.get("route"), "path", "other")
                self.metrics.requests.labels(route, str(status[0] or 500)).inc()
            return
        return await self.app(scope, receive, send)


async def _error(status: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status)


def _localize_route(app: FastAPI, service: LocalizationService) -> None:
    """POST /localize: one image (multipart or raw JPEG / PNG) -> its pose."""
    metrics = service.metrics

    @app.post("/localize", summary="localize one image", openapi_extra=_LOCALIZE_BODY)
    async def localize(request: Request,
                       fx: float | None = Query(None, description="focal length x, px at the image's size"),
                       fy: float | None = Query(None), cx: float | None = Query(None), cy: float | None = Query(None),
                       timestamp: float | None = Query(None, description="seconds; echoed in the answer")
                       ) -> JSONResponse:
        """One JPEG or PNG -> {position [x,y,z] m, quaternion [w,x,y,z], pose 4x4 camera-to-world, stage,
        confidence, inliers, timings_ms (per stage), service_ms, id, timestamp}. Without fx..cy the image is
        taken to be from the map's camera."""
        started = time.perf_counter()
        kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
        name = "upload"
        if kind == "multipart/form-data":
            form = await request.form(max_files=1, max_fields=8)
            upload = form.get("image")
            if upload is None or isinstance(upload, str):
                return await _error(400, "multipart body has no file field 'image'")
            name = os.path.basename(upload.filename or "upload")[:100]
            data = await upload.read()
            await form.close()
        elif kind in IMAGE_TYPES:
            data = await request.body()
        else:
            metrics.rejected.labels("content_type").inc()
            return await _error(415, f"content type {kind or '(none)'!r} is not an image: send multipart/form-data "
                                     "with a file field 'image', or the JPEG/PNG bytes as image/jpeg or image/png")
        read = time.perf_counter()
        try:
            result = await service.localize(data, name, fx, fy, cx, cy, timestamp)
        except DataError as exc:
            return await _error(400, str(exc))
        except Busy as exc:
            return JSONResponse({"detail": str(exc)}, status_code=503, headers={"Retry-After": "1"})
        result["service_ms"]["body"] = round(1000 * (read - started), 2)  # reading (and parsing) the upload
        return JSONResponse(result)


def _stream_routes(app: FastAPI, service: LocalizationService) -> None:
    """WebSocket /track (frames in, poses out) and /events (every answer, for the live page)."""
    metrics = service.metrics

    @app.websocket("/track")
    async def track(ws: WebSocket, mode: str = "track") -> None:
        """Frames in (binary), one pose per processed frame out; mode "track" (a Tracker per connection) or
        "localize" (each frame on its own); see photoloc.serve.track."""
        if mode not in ("track", "localize"):
            await ws.close(code=1008, reason=f"mode must be 'track' or 'localize', got {mode[:40]!r}")
            return
        await ws.accept()
        metrics.sessions.inc()
        try:
            await FrameSession(service, ws, mode).run()
        finally:
            metrics.sessions.dec()

    @app.websocket("/events")
    async def events(ws: WebSocket) -> None:
        """Every answer of this process (HTTP and /track), as JSON, for the live page. Bounded: a slow
        subscriber misses answers rather than queueing them."""
        await ws.accept()
        queue: asyncio.Queue = asyncio.Queue(maxsize=64)
        service.listeners.add(queue)
        closed = asyncio.ensure_future(ws.receive())  # ends when the client goes
        try:
            while True:
                getter = asyncio.ensure_future(queue.get())
                done, _ = await asyncio.wait({getter, closed}, return_when=asyncio.FIRST_COMPLETED)
                if closed in done:
                    getter.cancel()
                    break
                await ws.send_text(json.dumps({"type": "pose", **getter.result()}))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            service.listeners.discard(queue)
            closed.cancel()


def _info_routes(app: FastAPI, service: LocalizationService) -> None:
    """GET /health, /metrics (Prometheus), /map (the map for the page) and / (the live page)."""
    metrics = service.metrics

    @app.get("/health", summary="liveness and what is loaded")
    async def health() -> dict[str, Any]:
        return service.health()

    @app.get("/metrics", summary="Prometheus metrics (text exposition format)")
    async def prometheus() -> Response:
        return Response(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/map", summary="the map: keyframe poses, a subsample of the 3D points, bounds, camera")
    async def the_map() -> JSONResponse:
        return JSONResponse(await asyncio.to_thread(service.map_summary))

    @app.get("/", include_in_schema=False)
    async def page() -> FileResponse:
        return FileResponse(STATIC / "index.html")


def create_app(options: ServeOptions, service: LocalizationService | None = None) -> FastAPI:
    """The app; loads the map (and checkpoint) into a LocalizationService unless one is given. Map or checkpoint
    errors (DataError / ConfigError naming the file) are raised here, before anything is served."""
    service = service or LocalizationService(options.map, options.checkpoint, options.limits(),
                                              trust_intrinsics=options.trust_intrinsics)
    disable_created_metrics()  # no *_created series: the counters' start time is /health's uptime

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        yield
        service.metrics.close()

    app = FastAPI(title="photoloc serve", version="1", lifespan=lifespan, description=(
        "Camera relocalization against a photoloc map: send an image, get its camera-to-world pose (metres, "
        "quaternion w-first). See docs/serve.md."))
    app.state.service = service

    @app.exception_handler(BodyTooLarge)
    async def _too_large(request: Request, exc: BodyTooLarge) -> JSONResponse:
        service.metrics.rejected.labels("too_large").inc()
        return await _error(413, f"request body is larger than the limit {service.limits.max_body_bytes} bytes")

    for add_routes in (_localize_route, _stream_routes, _info_routes):
        add_routes(app, service)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    app.add_middleware(Guard, token=options.token, loopback=options.loopback,
                       max_body_bytes=service.limits.max_body_bytes, metrics=service.metrics)
    return app


def app_from_env() -> FastAPI:
    """The app of one `--workers` process: ServeOptions from the environment (set by photoloc.serve.server)."""
    return create_app(ServeOptions(**json.loads(os.environ[ENV_OPTIONS])))


def options_to_env(options: ServeOptions) -> str:
    return json.dumps(asdict(options))
