"""cagecap.server: the control server of a cage (FastAPI + uvicorn) and the `cagecap` CLI dispatcher.

Modules (imported lazily: `cagecap` subcommands that do not serve never load FastAPI):

- ``cli`` -- `cagecap` itself: collects each package's subcommands;
- ``serve_cli`` -- `cagecap serve` and `cagecap demo`;
- ``app`` -- ``create_app``: the HTTP routes, /metrics, /ws/live, the dashboard, error -> status;
- ``controller`` -- ``Controller`` / ``ServerConfig``: one rig, its pipeline, sessions, camera health;
- ``views`` -- the preview JPEG with blobs drawn, the scene and rig as JSON;
- ``state`` -- ``SessionMachine``: the session lifecycle;
- ``pipeline`` -- what is launched (``Pipeline``) and where it listens (``PipelineEndpoints``);
- ``supervisor`` -- ``Supervisor``: child processes, restarts, logs;
- ``aggregate`` -- ``Aggregator``: worker heartbeats and the tracker's 3D frames over ZeroMQ;
- ``control`` -- ``ControlClient``: requests to a worker's control socket;
- ``jobs`` -- ``JobRunner``: replays in the background;
- ``recordings`` -- the sessions folder;
- ``metrics`` -- the Prometheus collector;
- ``security`` -- ``TokenPolicy`` and the origin/host checks;
- ``schemas`` -- request bodies;
- ``tracker_host`` -- the tracker process the server runs, with its status socket.

Not here: capture (cagecap.acquire), detection (cagecap.detect), tracking (cagecap.track). The
server starts those as child processes and talks to them over ZeroMQ only. See docs/server.md.
"""
