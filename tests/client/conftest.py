"""Fixtures for the in-process client and bridge tests (see client_fakes for the fake service)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from client_fakes import FakeService, free_port


@pytest.fixture
def fake_service() -> FakeService:
    return FakeService()


@pytest.fixture
def zenoh_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def bridge(fake_service: FakeService, zenoh_endpoint: str) -> Iterator[object]:
    """A real ZenohBridge over the fake service, listening on a fresh loopback port."""
    from server.settings import Settings
    from server.zenoh_bridge import ZenohBridge

    settings = Settings(zenoh_listen=[zenoh_endpoint], zenoh_prefix="clasp")
    with ZenohBridge(fake_service, settings, workers=2) as running:
        yield running
