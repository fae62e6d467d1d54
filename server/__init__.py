"""server: the control server of a cage (FastAPI + uvicorn) and the `cagecap` CLI dispatcher.

Modules (imported lazily: `cagecap` subcommands that do not serve never load FastAPI):
``app.create_app`` (HTTP, WebSocket, metrics, dashboard), ``controller.Controller`` /
``ServerConfig`` (rig, pipeline, sessions, health), ``views`` (preview JPEG, scene and rig JSON),
``state.SessionMachine`` (the lifecycle),
``supervisor.Supervisor`` (child processes), ``aggregate.Aggregator`` (heartbeats and 3D frames over
ZeroMQ), ``pipeline`` (what is launched, endpoints), ``security.TokenPolicy``, ``jobs.JobRunner``
(replays), ``recordings`` (the sessions folder), ``serve_cli`` (`cagecap serve`, `cagecap demo`).
See docs/server.md.
"""
