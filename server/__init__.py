"""server: the control server (FastAPI + uvicorn), supervision, monitoring and the `cagecap` CLI."""
