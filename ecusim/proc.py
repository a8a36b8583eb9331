"""Process hygiene helpers: children die with their parent, signals end loops cleanly."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
from contextlib import contextmanager

PR_SET_PDEATHSIG = 1
PR_SET_NAME = 15


def _prctl(option: int, arg: int | bytes) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(option, arg, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def set_process_name(name: str) -> None:
    """Name this process for ps/top (/proc/PID/comm, 15 bytes), e.g. ``ecu-sim-ecu4``."""
    _prctl(PR_SET_NAME, name.encode()[:15])


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Ask Linux to send ``sig`` to this process when its parent exits (no orphans even if
    the supervisor is SIGKILLed). A no-op where prctl is not available."""
    if not _prctl(PR_SET_PDEATHSIG, sig):
        return
    if os.getppid() == 1:  # the parent died before prctl took effect
        os.kill(os.getpid(), sig)


class Stop(Exception):
    """Raised in the main thread by SIGTERM/SIGINT inside :func:`stop_on_signals`."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def stop_on_signals(*signums: int):
    """Turn SIGTERM (and the given signals) into a :class:`Stop` exception for clean shutdown."""
    signums = signums or (signal.SIGTERM,)

    def handler(signum, frame):
        raise Stop(signum)

    old = {s: signal.signal(s, handler) for s in signums}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
