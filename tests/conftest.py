"""Fixtures shared by the integration tests."""

import os
import signal
import time
from pathlib import Path

import pytest

from bus.hub_process import HubProcess


@pytest.fixture
def hub():
    """A real hub process for one test (stopped, or killed, at teardown)."""
    h = HubProcess().start()
    yield h
    h.stop()


def default_sigint() -> None:
    """preexec_fn for a child a test will Ctrl-C: a shell's background job (``cmd &`` without job
    control) starts with SIGINT ignored, Python keeps that, and the child would never see it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def _ours(pid: int, me: int) -> bool:
    """A descendant of this test process, or an orphan (reparented to init): not another run's."""
    first = True
    while pid > 1:
        pid = _ppid(pid)
        if pid == me:
            return True
        if pid == 1 and first:
            return True
        first = False
    return False


def processes_named(prefix: str) -> list[int]:
    """PIDs of this test session's processes (or orphans) whose name starts with ``prefix``
    (the nodes name themselves ``ecu-sim-<node>``); runs started by anything else are ignored."""
    me, found = os.getpid(), []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if (d / "comm").read_text().strip().startswith(prefix) and _ours(int(d.name), me):
                    found.append(int(d.name))
            except (OSError, ValueError, IndexError):
                pass
    return found


@pytest.fixture
def no_orphans():
    """Fails the test if a process it started (``ecu-sim-*``) outlives it by 5 s (and kills it)."""
    before = set(processes_named("ecu-sim-"))
    yield
    deadline = time.monotonic() + 5
    while set(processes_named("ecu-sim-")) - before and time.monotonic() < deadline:
        time.sleep(0.05)
    left = set(processes_named("ecu-sim-")) - before
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"processes left behind: {left}"
