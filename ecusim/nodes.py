"""The node processes: thin shells that move frames between the bus and the pure cores.

Each node opens the bus through the one factory (:func:`bus.factory.open_bus`),
reports ``ready``, then loops ``recv -> core.handle -> send`` until the plant's
end-of-run ``SIM_Sync``, a signal, or the loss of the bus.  The supervisor runs
them as forked processes; ``ecu-sim node ecu --vehicle 3 ...`` runs one alone
(e.g. against a bus started elsewhere), printing its reports as JSON lines.

Under the supervisor each node also has a control pipe (:class:`Control`):
faults injected while a lockstep run is paused arrive there and are added to the
node's fault plan before it handles the next ``SIM_Sync``; ``bus_off`` /
``bus_on`` cut and restore its bus connection; the plant pauses before the steps
where the supervisor acts on a process (kill, stop, restart) and waits for ``go``.
"""

from __future__ import annotations

import heapq
import json
import logging
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

from bus.codec import Codec
from bus.factory import BusLost, open_bus
from ecusim.proc import Stop
from ecusim.scenario import BusConfig, Scenario

log = logging.getLogger(__name__)

Report = Callable[..., None]  # report(event, **fields)

#: Exit statuses of a node process
EXIT_OK, EXIT_ERROR, EXIT_BUS_LOST, EXIT_STEP_TIMEOUT, EXIT_STOPPED = 0, 1, 3, 4, 143


def print_report(event: str, **fields) -> None:
    print(json.dumps({"event": event, **fields}), flush=True)


def listen(bus, ids) -> None:
    """Receive only these standard IDs (python-can filters; the hub bus applies them while parsing)."""
    bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])


def sender(bus):
    """send(frames): one write for several frames where the bus can (the hub bus), else one by one."""
    many = getattr(bus, "send_many", None)
    if many is not None:
        return many

    def send_each(frames) -> None:
        for f in frames:
            bus.send(f)

    return send_each


class Control:
    """The supervisor's end of a node's pipe, seen from the node: messages are dicts with an ``op``."""

    def __init__(self, conn) -> None:
        import select

        self.conn = conn
        self._poller = select.poll()  # checked before every SIM_Sync: ~1 us, Connection.poll ~8 us
        self._poller.register(conn.fileno(), select.POLLIN)

    def poll(self) -> list[dict]:
        out = []
        try:
            while self._poller.poll(0):
                out.append(self.conn.recv())
        except (EOFError, OSError):
            pass
        return out

    def wait(self) -> dict:
        """Block for the next message; an ``end`` if the supervisor is gone."""
        try:
            return self.conn.recv()
        except (EOFError, OSError):
            return {"op": "end"}


def plan_for(sc: Scenario, injected=()):
    """The run's fault plan: the scenario's faults, then those injected so far ((fault, step) pairs)."""
    from ecusim.faults import FaultPlan

    plan = FaultPlan(sc)
    for fault, now in injected:
        plan.add(fault, now)
    return plan


IDLE_S = 0.05  # how often an idle node looks at its control pipe


class _Shell:
    """A node's process shell: its bus connection, its core and its control pipe."""

    def __init__(self, bus_cfg: BusConfig, core, report: Report, name: str, control: Control | None) -> None:
        self.cfg, self.core, self.report, self.name, self.control = bus_cfg, core, report, name, control
        self.plan = getattr(core, "plan", None)
        self.sync_id = getattr(core, "id_sync", None)
        self.bus = None
        self.connect()

    def connect(self) -> None:
        self.bus = open_bus(self.cfg)
        listen(self.bus, self.core.listen)
        self.recv, self.send = self.bus.recv, sender(self.bus)

    def _apply(self, msg: dict) -> bool:
        """A fault or resume message; False for anything else."""
        op = msg.get("op")
        if op == "fault":
            if self.plan is not None:
                self.plan.add(msg["fault"], msg["now"])
            return True
        if op == "resume":  # continued after a hang: do not answer the steps it slept through
            self.core.answer_from = int(msg["step"])
            return True
        return False

    def check_control(self) -> bool:
        """Take what the supervisor said (before any SIM_Sync, and when idle). False: end now."""
        if self.control is None:
            return True
        for msg in self.control.poll():
            if self._apply(msg) or msg.get("op") != "bus_off":
                continue
            self.bus.shutdown()
            self.core.bus_off()
            self.report("bus_off", node=self.name)
            while (m := self.control.wait()).get("op") != "bus_on":
                if m.get("op") == "end":
                    self.report("exit", node=self.name, reason="ended while off the bus")
                    return False
                self._apply(m)
            self.connect()
            self.report("ready", node=self.name)
        return True


def _serve(bus_cfg: BusConfig, core, report: Report, name: str, control: Control | None = None,
           newest_only: bool = False, close_after_s: float | None = None) -> int:
    """recv -> handle -> send until the end of the run.

    Control messages are taken before every SIM_Sync and when idle.  ``newest_only`` (the ECU
    in real time): after a step's answer, frames that are already waiting are read first and
    only the newest step is answered (an ECU that fell behind skips the steps it is late for).  Delayed forwards (the channel under v2v_delay) go out when due.  ``close_after_s``
    (the channel in real time): a step still open that long after its SIM_Sync is decided with
    the BSMs that came, so one late ECU costs only its own links.
    """
    sh = _Shell(bus_cfg, core, report, name, control)
    try:
        handle, sync_id = core.handle, sh.sync_id
        delayed: list = []  # (due, seq, frames) of the channel under v2v_delay
        seq = 0
        close_at = None  # when the open step's deadline passes (close_after_s)

        def emit(out) -> None:
            nonlocal seq
            delay = getattr(core, "delay_s", 0.0)
            if delay > 0 and len(out) > 1:  # hold the forwards back, report CHAN_Done now
                seq += 1
                heapq.heappush(delayed, (time.monotonic() + delay, seq, out[:-1]))
                out = out[-1:]
            sh.send(out)

        report("ready", node=name)
        while not core.ended:
            timeout = 1.0 if control is None else IDLE_S
            if delayed:
                timeout = max(0.0, min(timeout, delayed[0][0] - time.monotonic()))
            if close_at is not None:
                timeout = max(0.0, min(timeout, close_at - time.monotonic()))
            frame = sh.recv(timeout)
            while delayed and delayed[0][0] <= time.monotonic():
                sh.send(heapq.heappop(delayed)[2])
            if close_at is not None and time.monotonic() >= close_at:
                close_at = None
                if core.open:
                    emit(core.close())
            if frame is None or frame.arbitration_id == sync_id:
                if not sh.check_control():
                    return EXIT_OK
            if frame is None:
                continue
            out = handle(frame)
            if newest_only and out:
                while (nxt := sh.recv(0)) is not None:
                    if nxt.arbitration_id == sync_id and not sh.check_control():
                        return EXIT_OK
                    more = handle(nxt)
                    if more:
                        out = more
            if close_after_s is not None and frame.arbitration_id == sync_id and core.open:
                close_at = time.monotonic() + close_after_s
            if not out:
                continue
            emit(out)
        report("exit", node=name, reason="end of run")
        return EXIT_OK
    except BusLost as exc:
        log.error("%s: bus lost: %s", name, exc)
        report("exit", node=name, reason=f"bus lost: {exc}")
        return EXIT_BUS_LOST
    finally:
        sh.bus.shutdown()


def run_ecu(sc: Scenario, vehicle: int, bus_cfg: BusConfig, codec: Codec, report: Report = print_report,
            control: Control | None = None, injected=()) -> int:
    from ecu.node import EcuCore
    from ecusim.twin import ecu_failsafe

    max_age = 1.5 * sc.dt / sc.timing.speedup if sc.timing.mode == "realtime" else None
    core = EcuCore(codec, sc.controller_params(), vehicle, max_age, ecu_failsafe(sc), plan_for(sc, injected))
    # real time: an ECU that fell behind answers only the newest step (in lockstep nothing queues
    # up but after a hang, and the resume message keeps it from answering those steps)
    return _serve(bus_cfg, core, report, f"ecu{vehicle}", control, newest_only=max_age is not None)


def run_channel(sc: Scenario, bus_cfg: BusConfig, codec: Codec, report: Report = print_report,
                control: Control | None = None, injected=()) -> int:
    from bus.channel import ChannelCore
    from ecusim import build

    core = ChannelCore(codec, build.channel(sc), sc.platoon.followers, plan_for(sc, injected))
    # real time: decide a step half a period after its SIM_Sync at the latest
    close_after = 0.5 * sc.dt / sc.timing.speedup if sc.timing.mode == "realtime" else None
    return _serve(bus_cfg, core, report, "channel", control, close_after_s=close_after)


def run_babbler(bus_cfg: BusConfig, frame_id: int, rate_hz: float, report: Report = print_report) -> int:
    """A babbling node: ``frame_id`` frames with 8 data bytes at ``rate_hz`` until SIGTERM."""
    import can

    bus = open_bus(bus_cfg)
    send = sender(bus)
    batch = max(1, int(rate_hz / 200))  # frames per write, about 200 writes a second
    period = batch / rate_hz
    sent = 0
    try:
        report("ready", node="babbler")
        t_next = time.monotonic()
        while True:
            frames = [can.Message(arbitration_id=frame_id, is_extended_id=False,
                                  data=(sent + j).to_bytes(8, "little")) for j in range(batch)]
            send(frames)
            sent += batch
            t_next += period
            pause = t_next - time.monotonic()
            if pause > 0:
                time.sleep(pause)
    except BusLost as exc:
        report("exit", node="babbler", reason=f"bus lost: {exc}", frames=sent)
        return EXIT_BUS_LOST
    except Stop:
        report("exit", node="babbler", reason="stopped", frames=sent)
        raise
    finally:
        bus.shutdown()


def run_hub(host: str, port: int, report: Report = print_report) -> int:
    """The hub (bus.hub.Hub) as a supervised node: reports ``ready`` with its port, serves until
    SIGTERM, then reports its statistics."""
    import asyncio

    from bus.hub import Hub, HubError

    async def serve() -> None:
        hub = Hub(host, port)
        try:
            await hub.start()
        except HubError as exc:
            hint = " (another run or `ecu-sim bus` on that port? --port 0 picks a free one)" if port else ""
            raise HubError(f"{exc}{hint}") from None
        stop = asyncio.Event()
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
        report("ready", node="hub", port=hub.port)
        try:
            await stop.wait()
        finally:
            await hub.stop()
            report("exit", node="hub", reason="stopped", stats=hub.stats().to_dict())

    asyncio.run(serve())
    return EXIT_OK


def run_recorder(sc: Scenario, bus_cfg: BusConfig, codec: Codec, path: Path, report: Report = print_report,
                 progress_every_s: float = 0.25) -> int:
    """Write every frame to ``path`` (candump -L) until the end-of-run SIM_Sync; report the frames
    and their bits on the wire (worst-case stuffing, bus.stats) for the live bus load."""
    from bus.recorder import Recorder
    from bus.stats import frame_bits
    from ecu.node import END_OF_RUN

    end = codec.encode("SIM_Sync", {"Step": END_OF_RUN})
    end_id, end_data = end.arbitration_id, bytes(end.data)
    bits_of = {(dlc, ext): frame_bits(dlc, ext) for dlc in range(9) for ext in (False, True)}
    bus = open_bus(bus_cfg)
    rec = Recorder(None, path, channel=bus_cfg.channel or "vcan0")
    bits, step, next_report = 0, 0, 0.0
    try:
        report("ready", node="recorder")
        recv, write, now = bus.recv, rec.write, time.monotonic
        while True:
            frame = recv(1.0)
            if frame is None:
                continue
            write(frame)
            bits += bits_of[(min(frame.dlc, 8), frame.is_extended_id)]
            if frame.arbitration_id == end_id:
                if bytes(frame.data) == end_data:
                    break
                step = int(codec.decode(frame).signals["Step"])
            if now() >= next_report:
                next_report = now() + progress_every_s
                report("bus", frames=rec.frames, bits=bits, step=step)
        report("exit", node="recorder", reason="end of run", frames=rec.frames)
        return EXIT_OK
    except BusLost as exc:
        report("exit", node="recorder", reason=f"bus lost: {exc}", frames=rec.frames)
        return EXIT_BUS_LOST
    finally:
        rec.close()
        bus.shutdown()


def bitrate(codec: Codec) -> int:
    """The nominal bitrate of the DBC's bus (bus load is a share of it), else 500 kbit/s."""
    from bus.stats import DEFAULT_BITRATE, dbc_bitrate

    return dbc_bitrate(codec.db) or DEFAULT_BITRATE


def bus_summary(log_path: Path, codec: Codec, sim_time_s: float | None = None) -> dict:
    """Frame counts, rates and bus load of a recorded run (bus.stats on the log).

    In lockstep the frames of ``sim_time_s`` simulated seconds pass in less wall time, so rates
    and load are taken over the simulated time: the load the same traffic puts on a real bus
    at the design cycle of 100 ms. (Wall-clock windows would only measure the emulator's speed.)
    """
    from bus.stats import analyze_log, message_names

    d = analyze_log(log_path, bitrate=bitrate(codec), names=message_names(codec.db), duration=sim_time_s).to_dict()
    if sim_time_s is not None:
        d["basis"] = "simulated time"
        for ch in d["channels"].values():
            ch.pop("peak_window_load_percent", None)
            ch.pop("windows_over_threshold", None)
    else:
        d["basis"] = "wall time"
    return d


class StepTimeout(Exception):
    pass


class EndRequested(Exception):
    """The supervisor (a test) ended the run at a pause."""


def _pause(stepper, control: Control, report: Report) -> None:
    """Wait at step k for the supervisor: faults to add, more pauses, then ``go`` (or ``end``)."""
    k = stepper.k
    report("pause", step=k)
    while True:
        msg = control.wait()
        op = msg.get("op")
        if op == "fault":
            stepper.add_fault(msg["fault"], msg["now"])
        elif op == "pause_at":
            stepper.pauses.add(int(msg["step"]))
        elif op == "go":
            return
        elif op == "end":
            raise EndRequested(f"ended by the supervisor at step {k}")


def _lockstep(stepper, bus, step_timeout: float, on_step, control: Control | None = None,
              report: Report = print_report) -> None:
    """Each step: send the step's frames, wait for every command and CHAN_Done, integrate."""
    recv, send, handle = bus.recv, sender(bus), stepper.handle
    while not stepper.done:
        if control is not None and stepper.k in stepper.pauses:
            _pause(stepper, control, report)
        send(stepper.begin())
        deadline = time.monotonic() + step_timeout
        while not stepper.complete:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise StepTimeout(f"step {stepper.k}: no {stepper.missing()} within {step_timeout:g} s")
            frame = recv(min(remaining, 0.5))
            if frame is not None:
                handle(frame)
        stepper.finish()
        on_step()


def _realtime(stepper, bus, period: float, on_step, report: Report = print_report) -> list[float]:
    """Send step k at t0 + k*period on the wall clock, never wait for the nodes: at each tick
    the previous step is closed with what arrived (missing commands are deadline misses).
    Returns the jitter of every tick: how late its SIM_Sync went out, in seconds.
    Reports ``clock`` (t0, period) first, so the supervisor can time process faults."""
    recv, send, handle, now = bus.recv, sender(bus), stepper.handle, time.monotonic
    jitter = []
    t0 = now() + 0.05
    report("clock", t0=t0, period=period)
    for k in range(stepper.steps + 1):
        target = t0 + k * period
        while (left := target - now()) > 0:
            frame = recv(left)
            if frame is not None:
                handle(frame)
        if k:
            stepper.finish()
            on_step()
        if k < stepper.steps:
            send(stepper.begin())
            jitter.append(now() - target)
    return jitter


def _percentiles_ms(xs: list[float]) -> dict:
    import numpy as np

    if not xs:
        return {}
    a = np.asarray(xs) * 1000.0
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def run_plant(sc: Scenario, bus_cfg: BusConfig, codec: Codec, folder: Path, report: Report = print_report,
              step_timeout: float = 10.0, progress_every_s: float = 0.2, figures: bool = True,
              control: Control | None = None, injected=(), pauses=()) -> int:
    """Step the platoon over the bus (lockstep or real time) and write the run folder, also when it fails.

    With a control pipe (lockstep), the plant pauses before every step in ``pauses`` and every
    process-fault edge of its plan, and waits there for the supervisor's ``go``."""
    from ecusim.metrics import write_run
    from plant.node import PlantStepper

    stepper = PlantStepper(codec, sc, plan_for(sc, injected), pauses=pauses)
    bus = open_bus(bus_cfg)
    listen(bus, stepper.listen)
    status, error, jitter = EXIT_OK, None, []
    t0 = time.perf_counter()
    next_report = [0.0]

    def on_step() -> None:
        t = time.perf_counter()
        if t >= next_report[0]:
            next_report[0] = t + progress_every_s
            k = stepper.k
            report("progress", step=k, steps=stepper.steps, t=k * sc.dt, wall=t - t0,
                   modes=stepper.M[k - 1, 1:].tolist())

    realtime = sc.timing.mode == "realtime"
    try:
        report("ready", node="plant")
        if realtime:
            jitter = _realtime(stepper, bus, sc.dt / sc.timing.speedup, on_step, report)
        else:
            try:
                _lockstep(stepper, bus, step_timeout, on_step, control, report)
            except EndRequested as exc:
                error = str(exc)  # a test ended the run early: what ran is complete
        bus.send(stepper.end_frame())
    except StepTimeout as exc:
        status, error = EXIT_STEP_TIMEOUT, str(exc)
    except BusLost as exc:
        status, error = EXIT_BUS_LOST, f"bus lost: {exc}"
    except Stop:
        status, error = EXIT_STOPPED, f"stopped at step {stepper.k} (SIGTERM)"
    finally:
        # what ran is written, also when the supervisor's SIGTERM arrives meanwhile
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
        wall = time.perf_counter() - t0
        bus.shutdown()
        result = stepper.result(wall)
        extra = {"engine": "realtime" if realtime else "lockstep", "complete": status == EXIT_OK, "error": error,
                 "rejected_commands": stepper.rejected_cmds, "stale_commands": stepper.stale_cmds}
        if realtime:
            extra["timing"] = {"mode": "realtime", "speedup": sc.timing.speedup, "period_ms": 1000 * sc.dt / sc.timing.speedup,
                               "jitter_ms": _percentiles_ms(jitter), "deadline_misses": stepper.misses,
                               "late_commands": stepper.late_cmds}
        summary = write_run(result, folder, extra=extra)
        if figures and len(result.t):
            from ecusim.figures import write_figures

            write_figures(result, folder)
        report("done", node="plant", status=status, error=error, folder=str(folder), summary=summary)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    return status


# ---- `ecu-sim node ...` ------------------------------------------------------------------


def add_arguments(p) -> None:
    p.add_argument("role", choices=("plant", "channel", "ecu"), help="which node to run")
    p.add_argument("scenario", help="scenario YAML file (controller, channel and bus settings)")
    p.add_argument("--vehicle", type=int, help="follower index for role ecu (1..N)")
    p.add_argument("--host", help="override the scenario's bus host")
    p.add_argument("--port", type=int, help="override the scenario's bus port")
    p.add_argument("--out", help="run folder for role plant (default runs/<name>-node)")


def bus_config(sc: Scenario, host: str | None = None, port: int | None = None) -> BusConfig:
    options = dict(sc.bus.options)
    if host is not None:
        options["host"] = host
    if port is not None:
        options["port"] = port
    return sc.bus.model_copy(update={"options": options})


def run(args) -> int:
    from ecusim.cli import CliError, load_codec
    from ecusim.scenario import load_scenario

    sc = load_scenario(args.scenario)
    codec = load_codec(sc)
    cfg = bus_config(sc, args.host, args.port)
    if args.role == "ecu":
        if args.vehicle is None or not 1 <= args.vehicle <= sc.platoon.followers:
            raise CliError(f"--vehicle must be 1..{sc.platoon.followers} for role ecu")
        return run_ecu(sc, args.vehicle, cfg, codec)
    if args.role == "channel":
        return run_channel(sc, cfg, codec)
    folder = Path(args.out) if args.out else sc.output_dir / f"{sc.name}-node"
    return run_plant(sc, cfg, codec, folder)


if __name__ == "__main__":
    from ecusim.cli import main

    sys.exit(main(["node", *sys.argv[1:]]))
