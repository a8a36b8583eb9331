"""Process hygiene helpers: children die with their parent, signals end loops cleanly.

The prctl calls themselves live in :mod:`bus.sysutil`; this module re-exports them for the
process shells (``ecusim.supervisor``) and adds the signal handling.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import NoReturn

from bus.sysutil import PR_SET_NAME, PR_SET_PDEATHSIG, die_with_parent, set_process_name

__all__ = ["PR_SET_NAME", "PR_SET_PDEATHSIG", "Stop", "die_with_parent", "set_process_name", "stop_on_signals"]


class Stop(Exception):
    """Raised in the main thread by SIGTERM/SIGINT inside :func:`stop_on_signals`."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


@contextmanager
def stop_on_signals(*signums: int) -> Iterator[None]:
    """Turn SIGTERM (and the given signals) into a :class:`Stop` exception for clean shutdown."""
    signums = signums or (signal.SIGTERM,)

    def handler(signum: int, frame: FrameType | None) -> NoReturn:
        raise Stop(signum)

    old = {s: signal.signal(s, handler) for s in signums}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
