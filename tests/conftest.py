"""Fixtures shared by the integration tests."""

import pytest

from bus.hub import HubProcess


@pytest.fixture
def hub():
    """A real hub process for one test (stopped, or killed, at teardown)."""
    h = HubProcess().start()
    yield h
    h.stop()
