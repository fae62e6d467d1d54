"""Fixtures of the server tests: the real app under uvicorn, fake workers, free endpoints."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from cagecap.server.controller import ServerConfig
from cagecap.server.pipeline import PipelineEndpoints

from tests.server.fakes import FakeWorker


@pytest.fixture
def endpoints() -> PipelineEndpoints:
    return PipelineEndpoints.random()


@pytest.fixture
def offline_config(tmp_path: Path, endpoints: PipelineEndpoints) -> ServerConfig:
    """The synthetic 8-camera rig with no processes launched (fake workers feed the server)."""
    return ServerConfig(rig="synthetic-8cam", sessions_dir=tmp_path / "sessions", run_dir=tmp_path / "run",
                        launch=False, endpoints=endpoints)


@pytest.fixture
def fake_workers(endpoints: PipelineEndpoints) -> Iterator[Callable[..., FakeWorker]]:
    made: list[FakeWorker] = []

    def make(camera_id: str, **kw: object) -> FakeWorker:
        w = FakeWorker(camera_id, endpoints.stats_connect, **kw)  # type: ignore[arg-type]
        made.append(w)
        return w

    yield make
    for w in made:
        w.close()
