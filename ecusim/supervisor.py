"""`ecu-sim up`: start the bus and every node as its own process, supervise, shut down.

Order: the hub (unless the scenario names another bus), the recorder, the channel
emulator and one ECU per follower; once all report ``ready``, the plant, which
steps the run.  The nodes are forked from this process (the code and the DBC are
already loaded, so a node starts in milliseconds) and each asks Linux to end it
when the supervisor dies.  On completion, Ctrl-C, a node crash or a timeout
every process is shut down (SIGTERM, then SIGKILL) and the reason reported.
"""

from __future__ import annotations

import functools
import json
import logging
import multiprocessing as mp
import os
import signal
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path

from bus.codec import Codec
from ecu.controller import Mode
from ecusim import nodes
from ecusim.proc import Stop, die_with_parent, set_process_name, stop_on_signals
from ecusim.scenario import BusConfig, Scenario

log = logging.getLogger(__name__)

_CTX = mp.get_context("fork")


def _child(name: str, target, conn: Connection) -> None:
    """Entry point of a forked node: die with the supervisor, end on SIGTERM, report through conn."""
    die_with_parent()
    set_process_name(f"ecu-sim-{name}")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the supervisor's to handle

    def report(event: str, **fields) -> None:
        try:
            conn.send({"event": event, **fields})
        except (BrokenPipeError, OSError):
            pass

    status = nodes.EXIT_ERROR
    try:
        with stop_on_signals(signal.SIGTERM):
            status = target(report=report)
    except Stop:
        status = 128 + signal.SIGTERM
    except Exception as exc:  # a node that crashes reports one line, then exits non-zero
        from bus.factory import BusLost, BusUnavailable
        from bus.hub import HubError

        if isinstance(exc, (HubError, BusUnavailable, BusLost)):  # the environment, not a bug
            report("crash", error=str(exc))
        else:
            log.exception("node %s crashed", name)
            report("crash", error=f"{type(exc).__name__}: {exc}")
    finally:
        cpu = os.times()
        report("cpu", user_s=cpu.user, system_s=cpu.system)
        conn.close()
    os._exit(status)


@dataclass
class Node:
    name: str
    proc: mp.Process
    conn: Connection
    ready: bool = False
    exitcode: int | None = None
    last: dict = field(default_factory=dict)
    cpu_s: float | None = None


class RunFailed(Exception):
    pass


class Supervisor:
    def __init__(self, sc: Scenario, codec: Codec, folder: Path, *, live: bool = False, figures: bool = True,
                 timeout_s: float = 600.0, start_timeout_s: float = 30.0, step_timeout_s: float = 10.0) -> None:
        self.sc, self.codec, self.folder = sc, codec, folder
        self.live, self.figures = live, figures
        self.timeout_s, self.start_timeout_s, self.step_timeout_s = timeout_s, start_timeout_s, step_timeout_s
        self.nodes: dict[str, Node] = {}
        self.events: list[dict] = []
        self.bus_cfg: BusConfig = sc.bus

    # ---- processes -----------------------------------------------------------------------

    def _spawn(self, name: str, target, *args, **kwargs) -> Node:
        recv_end, send_end = _CTX.Pipe(duplex=False)
        proc = _CTX.Process(target=_child, args=(name, functools.partial(target, *args, **kwargs), send_end),
                            name=f"ecu-sim {name}")
        proc.start()
        send_end.close()
        node = Node(name, proc, recv_end)
        self.nodes[name] = node
        self.events.append({"t_wall": self._wall(), "event": "process_start", "node": name, "pid": proc.pid})
        return node

    def _wall(self) -> float:
        return round(time.monotonic() - self._t0, 6)

    def _pump(self, timeout: float) -> None:
        """Handle reports and process exits for up to ``timeout`` seconds."""
        live = [n for n in self.nodes.values() if n.exitcode is None]
        waitables = {n.conn: n for n in live if not n.conn.closed}
        sentinels = {n.proc.sentinel: n for n in live}
        for obj in wait([*waitables, *sentinels], timeout):
            if obj in waitables:
                node = waitables[obj]
                try:
                    msg = node.conn.recv()
                except (EOFError, OSError):
                    node.conn.close()
                    continue
                self._on_report(node, msg)
            else:
                node = sentinels[obj]
                node.proc.join()
                # drain what it said before exiting
                while not node.conn.closed and node.conn.poll():
                    try:
                        self._on_report(node, node.conn.recv())
                    except (EOFError, OSError):
                        break
                node.exitcode = node.proc.exitcode
                self.events.append({"t_wall": self._wall(), "event": "process_exit", "node": node.name,
                                    "pid": node.proc.pid, "exitcode": node.exitcode,
                                    "reason": node.last.get("reason") or node.last.get("error")})

    def _on_report(self, node: Node, msg: dict) -> None:
        ev = msg.get("event")
        if ev == "ready":
            node.ready = True
            node.last = msg
        elif ev == "progress":
            if self.display:
                self.display.update(msg)
        elif ev == "bus":
            if self.display:
                self.display.bus(msg)
        elif ev == "cpu":
            node.cpu_s = msg["user_s"] + msg["system_s"]
        if ev in ("exit", "crash", "done"):
            node.last = {**node.last, **msg}

    def _stop_all(self) -> None:
        """SIGTERM every node still running (the hub last, so the others never see it vanish),
        SIGKILL what has not ended 3 s later; record how each ended."""
        nodes_first = [n for n in self.nodes.values() if n.name != "hub"]
        hub = [n for n in self.nodes.values() if n.name == "hub"]
        for group in (nodes_first, hub):
            alive = [n for n in group if n.exitcode is None]
            for n in alive:
                n.proc.terminate()
            deadline = time.monotonic() + 3.0
            while any(n.exitcode is None for n in alive) and time.monotonic() < deadline:
                self._pump(0.05)
            for n in alive:
                if n.exitcode is None:
                    n.proc.kill()
                    n.proc.join(2.0)
                    n.exitcode = n.proc.exitcode
                    self.events.append({"t_wall": self._wall(), "event": "process_exit", "node": n.name,
                                        "pid": n.proc.pid, "exitcode": n.exitcode, "reason": "killed"})
        for n in self.nodes.values():
            n.conn.close()

    # ---- the run -------------------------------------------------------------------------

    def _start_bus(self) -> None:
        """The hub as the first forked node (no thread in this process before the forks)."""
        if self.sc.bus.interface != "hub":
            from bus.factory import open_bus

            open_bus(self.sc.bus, timeout=3.0).shutdown()  # a bus that is not there: one clear line
            return
        from bus.hub import check_host

        host = self.sc.bus.options.get("host", "127.0.0.1")
        check_host(host, allow_remote=False)
        hub = self._spawn("hub", nodes.run_hub, host, int(self.sc.bus.options.get("port", 29536)))
        self._wait_ready(["hub"])
        self.bus_cfg = nodes.bus_config(self.sc, port=hub.last["port"])
        self.events.append({"t_wall": self._wall(), "event": "bus_start", "port": hub.last["port"],
                            "pid": hub.proc.pid})

    def _wait_ready(self, names: list[str]) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while not all(self.nodes[n].ready for n in names):
            dead = [self.nodes[n] for n in names if self.nodes[n].exitcode is not None]
            if dead:
                raise RunFailed("while starting, " + self._exit_text(dead[0]))
            if time.monotonic() > deadline:
                slow = [n for n in names if not self.nodes[n].ready]
                raise RunFailed(f"not ready within {self.start_timeout_s:g} s: {', '.join(slow)}")
            self._pump(0.1)

    def _exit_text(self, node: Node) -> str:
        code = node.exitcode
        how = f"was killed by {signal.Signals(-code).name}" if code is not None and code < 0 else f"exited with status {code}"
        why = node.last.get("error") or node.last.get("reason")
        return f"{node.name} (pid {node.proc.pid}) {how}" + (f": {why}" if why else "")

    def run(self) -> tuple[int, str]:
        """Run to the end; returns (exit status, one-line reason)."""
        sc = self.sc
        self._t0 = time.monotonic()
        self.folder.mkdir(parents=True, exist_ok=True)
        self.display = _Display(sc, nodes.bitrate(self.codec)) if self.live else None
        status, reason = 1, "unknown"
        try:
            with stop_on_signals(signal.SIGTERM):
                self._start_bus()
                codec, cfg = self.codec, self.bus_cfg
                self._spawn("recorder", nodes.run_recorder, sc, cfg, codec, self.folder / "bus.log")
                self._wait_ready(["recorder"])
                self._spawn("channel", nodes.run_channel, sc, cfg, codec)
                for i in range(1, sc.platoon.followers + 1):
                    self._spawn(f"ecu{i}", nodes.run_ecu, sc, i, cfg, codec)
                self._wait_ready(list(self.nodes))
                plant = self._spawn("plant", nodes.run_plant, sc, cfg, codec, self.folder,
                                    step_timeout=self.step_timeout_s, figures=self.figures)
                if self.display:
                    self.display.start()
                deadline = time.monotonic() + self.timeout_s
                while plant.exitcode is None:
                    crashed = [n for n in self.nodes.values() if n is not plant and n.exitcode not in (None, 0)]
                    if crashed:
                        raise RunFailed(self._exit_text(crashed[0]))
                    if time.monotonic() > deadline:
                        raise RunFailed(f"timeout: the run did not end within {self.timeout_s:g} s")
                    self._pump(0.1)
                if plant.exitcode != 0:
                    raise RunFailed(self._exit_text(plant))
                # every other node ends by itself on the end-of-run SIM_Sync
                others = [n for n in self.nodes.values() if n.name != "hub"]
                end = time.monotonic() + 5.0
                while any(n.exitcode is None for n in others) and time.monotonic() < end:
                    self._pump(0.1)
                late = [n.name for n in others if n.exitcode is None]
                bad = [n for n in self.nodes.values() if n.exitcode not in (None, 0)]
                if bad:
                    raise RunFailed(self._exit_text(bad[0]))
                status, reason = 0, "complete" + (f" (stopped {', '.join(late)})" if late else "")
        except RunFailed as exc:
            status, reason = 1, str(exc)
        except Exception as exc:
            from bus.factory import BusUnavailable
            from bus.hub import HubError

            if not isinstance(exc, (BusUnavailable, HubError)):
                raise
            status, reason = 1, str(exc)
        except KeyboardInterrupt:
            status, reason = 130, "interrupted (Ctrl-C)"
        except Stop:
            status, reason = 143, "terminated (SIGTERM)"
        finally:
            if self.display:
                self.display.stop()
            self._stop_all()
            self._finish_folder(status, reason)
        return status, reason

    def _finish_folder(self, status: int, reason: str) -> None:
        """Add the supervisor's events and the bus statistics to what the plant wrote."""
        self.events.append({"t_wall": self._wall(), "event": "run_end", "status": status, "reason": reason})
        with (self.folder / "events.jsonl").open("a") as f:
            for ev in self.events:
                f.write(json.dumps(ev) + "\n")
        path = self.folder / "summary.json"
        summary = json.loads(path.read_text()) if path.is_file() else {"scenario": self.sc.name, "complete": False}
        summary["run"] = {"status": status, "reason": reason, "wall_s": self._wall(),
                          "processes": {n.name: {"pid": n.proc.pid, "exitcode": n.exitcode, "cpu_s": n.cpu_s}
                                        for n in self.nodes.values()}}
        hub = self.nodes.get("hub")
        if hub is not None and "stats" in hub.last:
            st = hub.last["stats"]
            summary["run"]["hub"] = {k: st.get(k) for k in ("malformed", "kicked", "clients_total") if k in st}
            summary["run"]["hub"]["dropped"] = sum(c.get("dropped", 0) for c in st.get("channels", {}).values())
        log_path = self.folder / "bus.log"
        if log_path.is_file():
            lockstep = self.sc.timing.mode == "lockstep"
            sim = summary.get("sim_time_s") if lockstep else None
            summary["bus"] = nodes.bus_summary(log_path, self.codec, sim)
        path.write_text(json.dumps(summary, indent=2) + "\n")
        self.summary = summary


class _Display:
    """Live progress with rich: step, simulated time, real-time factor, each vehicle's mode."""

    COLORS = {Mode.CACC1: "green", Mode.CACC2: "cyan", Mode.CACC3: "yellow", Mode.ACC: "red"}

    def __init__(self, sc: Scenario, bitrate: int) -> None:
        from rich.console import Console
        from rich.live import Live

        self.sc = sc
        self.bitrate = bitrate
        self.load: float | None = None
        self.frames = 0
        self._last: dict = {}
        self.console = Console(stderr=True)
        self.live = Live(self._render({}), console=self.console, refresh_per_second=8, transient=False)

    def _render(self, p: dict):
        from rich.table import Table
        from rich.text import Text

        t = Table.grid(padding=(0, 2))
        step, steps = p.get("step", 0), p.get("steps", 0)
        wall = p.get("wall", 0.0)
        rtf = (p.get("t", 0.0) / wall) if wall else 0.0
        load = "bus load   -" if self.load is None else f"bus load {self.load:5.1f} %"
        t.add_row(Text(f"{self.sc.name}", style="bold"),
                  f"step {step}/{steps}", f"t = {p.get('t', 0.0):7.1f} s", f"{rtf:6.1f}x real time",
                  f"{self.frames} frames", Text(load, style="red" if (self.load or 0) > 80 else ""))
        modes = Text("modes ")
        for i, m in enumerate(p.get("modes", []), start=1):
            mode = Mode(m) if m in (0, 1, 2, 3) else None
            modes.append(f"{i}:{mode.name if mode is not None else '?'} ", style=self.COLORS.get(mode, "white"))
        t.add_row(modes)
        return t

    def start(self) -> None:
        self.live.start()

    def update(self, p: dict) -> None:
        self._last = p
        self.live.update(self._render(p))

    def bus(self, b: dict) -> None:
        """The recorder's count: bus load over simulated time (the traffic of step 0..k at 100 ms)."""
        self.frames = b["frames"]
        sim = (b["step"] + 1) * self.sc.dt
        self.load = 100.0 * b["bits"] / (sim * self.bitrate) if sim > 0 else None
        self.live.update(self._render(self._last))

    def stop(self) -> None:
        self.live.stop()
