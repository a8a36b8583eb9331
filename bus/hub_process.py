"""The hub as a subprocess (:class:`HubProcess`), for tests, benchmarks and tools.

It runs ``python -m bus.hub_cli --port 0 --stats-json``, reads the bound port from the line the
command prints first and the counters from its ``stats-json`` lines, and makes sure the process
does not outlive its owner.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import signal
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from bus.hub import DEFAULT_CHANNEL, DEFAULT_HOST, READY_RE, HubStats, check_host
from bus.hub_cli import STATS_PREFIX
from bus.sysutil import parent_death_preexec

__all__ = ["HubProcess"]

log = logging.getLogger(__name__)


def _reap(proc: subprocess.Popen[str], owner: int) -> None:
    if os.getpid() == owner and proc.poll() is None:
        proc.kill()
        proc.wait(5)


class HubProcess:
    """The hub as a real subprocess (``python -m bus.hub_cli --port 0``), for tests and tools.

    ``with HubProcess() as hub: ... hub.port ...``; :meth:`stop` (or leaving the block, or the
    object being collected, or this process exiting) terminates it, and kills it on timeout.
    On Linux, when started from the main thread, the hub also gets SIGTERM if this process
    dies without cleaning up (even by SIGKILL).
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = 0, *, allow_remote: str | None = None,
                 queue_limit: int | None = None, ready_timeout: float = 10.0, extra_args: list[str] | None = None):
        """``allow_remote``: the allow-list (``--allow-remote``); ``extra_args``: more hub_cli options."""
        check_host(host, allow_remote)
        self.host = host
        self._argv = [sys.executable, "-m", "bus.hub_cli", "--host", host, "--port", str(port), "--stats-json"]
        if allow_remote:
            self._argv += ["--allow-remote", allow_remote]
        self._argv += extra_args or []
        if queue_limit is not None:
            self._argv += ["--queue-limit", str(queue_limit)]
        self._ready_timeout = ready_timeout
        self._proc: subprocess.Popen[str] | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self.port = 0
        self.output: list[str] = []  # every stdout line read so far
        self.final_stats: HubStats | None = None

    def start(self) -> HubProcess:
        root = str(Path(__file__).resolve().parents[1])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
        self._proc = proc = subprocess.Popen(
            self._argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True, env=env, cwd=root,
            preexec_fn=parent_death_preexec(signal.SIGTERM) if self._tie_to_parent() else None)
        self._finalizer = weakref.finalize(self, _reap, proc, os.getpid())
        self._pump_thread = threading.Thread(target=self._pump, args=(proc.stdout,), daemon=True,
                                             name="hub-stdout")
        self._pump_thread.start()
        try:
            line = self._next_line(self._ready_timeout, lambda s: READY_RE.search(s) is not None)
        except Exception:
            self.stop()
            raise
        ready = READY_RE.search(line)
        assert ready is not None  # _next_line returned a line that matched
        self.port = int(ready.group(2))
        return self

    @staticmethod
    def _tie_to_parent() -> bool:
        # PR_SET_PDEATHSIG fires when the *thread* that forked dies: only tie to the main thread
        return threading.current_thread() is threading.main_thread()

    def _pump(self, stream: IO[str]) -> None:
        for line in stream:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def _started(self) -> subprocess.Popen[str]:
        if self._proc is None:
            raise RuntimeError("hub process: not started")
        return self._proc

    def _next_line(self, timeout: float, want: Callable[[str], bool]) -> str:
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"hub process: no expected output within {timeout} s")
            try:
                line = self._lines.get(timeout=remaining)
            except queue.Empty:
                continue
            if line is None:
                self._lines.put(None)
                raise RuntimeError(f"hub process exited (status {self._started().wait(5)}): "
                                   + " | ".join(self.output[-3:]))
            self.output.append(line)
            if want(line):
                return line

    @property
    def pid(self) -> int:
        return self._proc.pid if self._proc else 0

    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def bus_kwargs(self, channel: str = DEFAULT_CHANNEL) -> dict[str, Any]:
        """kwargs for ``can.Bus(**kwargs)`` with python-can's stock socketcand client."""
        return {"interface": "socketcand", "channel": channel, "host": self.host, "port": self.port,
                "tcp_tune": True}

    def stats(self, timeout: float = 5.0) -> HubStats:
        """The running hub's counters (asked for with SIGUSR1)."""
        self._started().send_signal(signal.SIGUSR1)
        line = self._next_line(timeout, lambda s: s.startswith(STATS_PREFIX))
        return HubStats.from_dict(json.loads(line[len(STATS_PREFIX):]))

    def kill(self) -> None:
        """SIGKILL the hub (no goodbye to its clients beyond the kernel closing the sockets)."""
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(5)

    def stop(self, timeout: float = 5.0) -> HubStats | None:
        """SIGTERM, wait (kill after ``timeout``); returns the final stats if the hub printed them."""
        proc = self._proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning("hub process %d did not stop in %.1f s: killing it", proc.pid, timeout)
                proc.kill()
                proc.wait(5)
        try:
            while True:
                line = self._next_line(2.0, lambda s: s.startswith(STATS_PREFIX))
                self.final_stats = HubStats.from_dict(json.loads(line[len(STATS_PREFIX):]))
        except (RuntimeError, TimeoutError):
            pass
        self._pump_thread.join(2.0)
        if proc.stdout and not self._pump_thread.is_alive():
            proc.stdout.close()
        self._finalizer.detach()
        return self.final_stats

    def __enter__(self) -> HubProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
