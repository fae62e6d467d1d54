"""The HTTP face of the server: REST API, /metrics, /ws/live and the dashboard (FastAPI).

``create_app(make_controller, policy)`` builds the app; the controller is created in the lifespan
(so uvicorn owns start-up and shut-down) and closed on exit.  Errors of the cagecap tree map to
status codes in one place: TransitionError 409, bad names/settings 422, unknown things 404,
unreachable workers 503.

Not here: logic of its own -- each route calls one :class:`Controller` method; the access rules
themselves are in security.py, the JSON shapes in views.py.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from cagecap.core.errors import AcquisitionError, CagecapError, ConfigError, SessionError
from cagecap.server import metrics
from cagecap.server.control import WorkerUnreachable
from cagecap.server.controller import Controller, UnknownCamera
from cagecap.server.jobs import JobNotFound
from cagecap.server.live import live_loop
from cagecap.server.schemas import ReplayRequest, StartSession
from cagecap.server.security import DOCS_PATHS, BodyLimit, Limits, TokenPolicy, cross_site, host_allowed
from cagecap.server.state import TransitionError
from fastapi import APIRouter, Body, Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).resolve().parent / "static"


def create_app(make_controller: Callable[[], Controller], policy: TokenPolicy,
               on_ready: Callable[[Controller], None] | None = None, bind_host: str = "127.0.0.1",
               limits: Limits = Limits()) -> FastAPI:
    """The FastAPI app over a controller made by ``make_controller`` in the lifespan.

    ``policy`` guards /api, /metrics and /ws/live; ``on_ready(controller)`` runs once the controller has started
    (the CLI prints the URL there); ``bind_host`` is the address the HTTP server listens on (a loopback bind
    answers only to loopback host names).
    """
    holder: dict[str, Controller] = {}

    def ctl() -> Controller:
        """The running controller; 503 while the lifespan has not created it."""
        c = holder.get("c")
        if c is None:
            raise HTTPException(503, "the server is starting")
        return c

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        """Create and start the controller in a thread (it binds sockets, launches processes); close it on
        shutdown.
        """
        controller = await asyncio.to_thread(make_controller)
        holder["c"] = controller
        try:
            await asyncio.to_thread(controller.start)
            if on_ready is not None:
                on_ready(controller)
            yield
        finally:
            holder.pop("c", None)
            await asyncio.to_thread(controller.close)

    app = FastAPI(title="cagecap", version="0.1.0", lifespan=lifespan,
                  description="Control server of a motion-capture camera cage: sessions, camera health, "
                              "3D markers, recordings and replays.  With a token, send "
                              "`Authorization: Bearer <token>` on every /api call, /metrics and /ws/live.")
    registry = metrics.make_registry(ctl)

    # /ws/live's counters: messages dropped for slow clients, sockets closed for size or rate
    app.state.live = {"dropped": 0, "closed_too_big": 0, "closed_too_fast": 0}
    app.add_middleware(BodyLimit, max_bytes=limits.max_body_bytes)

    @app.middleware("http")
    async def same_origin(request: Request, call_next: Callable) -> Response:
        """Refuse DNS rebinding (421) and cross-site requests (403) before any route runs; the API's
        own description (/docs, /redoc, /openapi.json) needs the token like the API."""
        if not host_allowed(bind_host, request.headers.get("host")):
            return JSONResponse({"detail": "this server answers only to a loopback host name"}, status_code=421)
        if request.url.path in DOCS_PATHS and not policy.check_header(request.headers.get("authorization")):
            return JSONResponse({"detail": "missing or wrong bearer token (send 'Authorization: Bearer <token>')"},
                                status_code=401, headers={"WWW-Authenticate": "Bearer"})
        if request.url.path.startswith(("/api", "/metrics")) and cross_site(request.headers.get("origin"),
                                                                           request.headers.get("host")):
            return JSONResponse({"detail": "cross-origin requests are refused"}, status_code=403)
        return await call_next(request)

    def require_token(request: Request) -> None:
        """Dependency of /api and /metrics: 401 unless the bearer token matches (no-op without a token)."""
        if not policy.check_header(request.headers.get("authorization")):
            raise HTTPException(401, "missing or wrong bearer token (send 'Authorization: Bearer <token>')",
                                headers={"WWW-Authenticate": "Bearer"})

    api = APIRouter(prefix="/api", dependencies=[Depends(require_token)])
    # The routes below repeat one shape (decorator, one-line docstring, one Controller call) on purpose:
    # each is the OpenAPI entry of one endpoint, and folding them into a table would hide the signatures
    # FastAPI reads the request body and path parameters from.

    @api.get("/status", summary="state, rig, current session, uptime, supervised processes")
    def status() -> dict:
        """The controller's status: state, rig, sessions, uptime, processes, endpoints, counters."""
        return {**ctl().status(), "live": dict(app.state.live)}

    @api.get("/cameras", summary="per-camera health: state, fps, frames, drops by cause, detection, blobs")
    def cameras() -> list[dict]:
        """One row per camera: state, fps, frames, drops by cause, detection time, blobs, queues."""
        return ctl().cameras()

    @api.post("/session/start", summary="start a session (409 if one runs)")
    def session_start(req: StartSession) -> dict:
        """Start a session (and its recording); 409 if one runs or the name is taken."""
        return ctl().start_session(req)

    @api.post("/session/stop", summary="stop the running session (409 if none)")
    def session_stop() -> dict:
        """Stop the running session; 409 if none runs."""
        return ctl().stop_session()

    @api.get("/sessions", summary="the recordings in the sessions folder")
    def sessions() -> list[dict]:
        """The recordings in the sessions folder, newest first."""
        return ctl().sessions()

    @api.post("/replay", status_code=202, summary="replay a recording through the pipeline; returns a job")
    def replay(req: ReplayRequest) -> dict:
        """Replay a recording through the pipeline in the background; returns the job."""
        return ctl().replay(req).to_dict()

    @api.get("/jobs", summary="all jobs")
    def jobs() -> list[dict]:
        """Every job the server remembers."""
        return [j.to_dict() for j in ctl().jobs.list()]

    @api.get("/jobs/{job_id}", summary="a job's state, progress, outputs and report")
    def job(job_id: str) -> dict:
        """One job: state, progress, output files and, when done, its report."""
        return ctl().job(job_id).to_dict()

    @api.get("/jobs/{job_id}/files/{name}", summary="download one output file of a job")
    def job_file(job_id: str, name: str) -> FileResponse:
        """Download one output file of a job (404 naming the files it has)."""
        j = ctl().job(job_id)
        files = {f["name"] for f in j.files()}
        if name not in files:
            raise HTTPException(404, f"job {job_id} has no output {name!r} (has: {', '.join(sorted(files))})")
        return FileResponse(j.out / name, filename=name)

    @api.put("/cameras/{cam_id}/detector", summary="change a camera's detector settings live")
    def detector(cam_id: str, settings: dict[str, Any] = Body(..., examples=[{"threshold": 80}])) -> dict:
        """Change a camera's detector settings live (422 naming a bad setting)."""
        return ctl().set_detector(cam_id, settings)

    @api.get("/cameras/{cam_id}/preview.jpg", response_class=Response,
             responses={200: {"content": {"image/jpeg": {}}}}, summary="latest frame with the detected blobs")
    def preview(cam_id: str, max_width: int = 640, quality: int = 80) -> Response:
        """The camera's latest frame as JPEG with its blobs circled; frame and blob count in headers."""
        if not (16 <= max_width <= 4096 and 1 <= quality <= 100):
            raise HTTPException(422, "max_width must be 16..4096 and quality 1..100")
        jpeg, info = ctl().preview(cam_id, max_width, quality)
        return Response(jpeg, media_type="image/jpeg",
                        headers={"Cache-Control": "no-store", "X-Cagecap-Frame": str(info["frame"]),
                                 "X-Cagecap-Blobs": str(info["blobs"])})

    @api.get("/scene", summary="the latest 3D frame (markers in mm)")
    def scene() -> dict:
        """The latest 3D frame (markers in mm), or an empty one before the first."""
        return ctl().scene_json() or {"frame": None, "markers": []}

    app.include_router(api)

    @app.get("/metrics", include_in_schema=False, dependencies=[Depends(require_token)])
    def prometheus() -> Response:
        """Prometheus text exposition of the cameras, the tracker, latency and processes."""
        return Response(metrics.render(registry), media_type=metrics.CONTENT_TYPE)

    @app.websocket("/ws/live")
    async def live(ws: WebSocket) -> None:
        """/ws/live: after the origin and token checks, stream 3D frames and the camera table."""
        proto = None
        if not host_allowed(bind_host, ws.headers.get("host")) or cross_site(ws.headers.get("origin"),
                                                                              ws.headers.get("host")):
            await _deny(ws, 403, "cross-origin WebSocket refused")
            return
        if policy.required:
            proto = policy.check_subprotocols(ws.scope.get("subprotocols", []))
            if proto is None and not policy.check_header(ws.headers.get("authorization")):
                await _deny(ws)
                return
        await ws.accept(subprotocol=proto)
        await live_loop(ws, ctl(), limits, app.state.live)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        """The dashboard page."""
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    def _error(status: int) -> Callable[[Request, Exception], JSONResponse]:
        def handler(request: Request, exc: Exception) -> JSONResponse:
            """Answer with ``status`` and {"detail": message} (plus ``problems`` of a ConfigError)."""
            body: dict[str, Any] = {"detail": str(exc)}
            if isinstance(exc, ConfigError):
                body["problems"] = exc.problems
            return JSONResponse(body, status_code=status)
        return handler

    app.add_exception_handler(TransitionError, _error(409))
    app.add_exception_handler(ConfigError, _error(422))
    app.add_exception_handler(JobNotFound, _error(404))
    app.add_exception_handler(UnknownCamera, _error(404))
    app.add_exception_handler(SessionError, _error(404))
    app.add_exception_handler(WorkerUnreachable, _error(504))
    app.add_exception_handler(AcquisitionError, _error(503))
    app.add_exception_handler(CagecapError, _error(500))
    return app


async def _deny(ws: WebSocket, status: int = 401, reason: str = "missing or wrong bearer token") -> None:
    """Refuse the handshake with an HTTP status where the server supports it (uvicorn does), else close."""
    if "websocket.http.response" in ws.scope.get("extensions", {}):
        await ws.send_denial_response(JSONResponse({"detail": reason}, status_code=status))
    else:
        await ws.close(code=4000 + status, reason=reason)
