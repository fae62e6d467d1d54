"""End-to-end tests: real processes, real sockets, a real uvicorn server and browser.

They share the server tests' fixtures (endpoints on random ports, an offline ServerConfig, fake
workers that speak the real wire)."""

from tests.server.conftest import endpoints, fake_workers, offline_config  # noqa: F401 (fixtures)
