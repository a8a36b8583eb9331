"""The node processes: thin shells that move frames between the bus and the pure cores.

Each node opens the bus through the one factory (:func:`bus.factory.open_bus`),
reports ``ready``, then loops ``recv -> core.handle -> send`` until the plant's
end-of-run ``SIM_Sync``, a signal, or the loss of the bus.  The supervisor runs
them as forked processes; ``ecu-sim node ecu --vehicle 3 ...`` runs one alone
(e.g. against a bus started elsewhere), printing its reports as JSON lines.
"""

from __future__ import annotations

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


def _serve(bus, core, report: Report, name: str) -> int:
    """recv -> handle -> send until the end of the run."""
    listen(bus, core.listen)
    recv, send, handle = bus.recv, sender(bus), core.handle
    report("ready", node=name)
    while not core.ended:
        frame = recv(1.0)
        if frame is not None:
            out = handle(frame)
            if out:
                send(out)
    report("exit", node=name, reason="end of run")
    return EXIT_OK


def _run(name: str, bus_cfg: BusConfig, make_core, report: Report) -> int:
    core = make_core()
    bus = open_bus(bus_cfg)
    try:
        return _serve(bus, core, report, name)
    except BusLost as exc:
        log.error("%s: bus lost: %s", name, exc)
        report("exit", node=name, reason=f"bus lost: {exc}")
        return EXIT_BUS_LOST
    finally:
        bus.shutdown()


def run_ecu(sc: Scenario, vehicle: int, bus_cfg: BusConfig, codec: Codec, report: Report = print_report) -> int:
    from ecu.node import EcuCore

    max_age = 1.5 * sc.dt / sc.timing.speedup if sc.timing.mode == "realtime" else None
    return _run(f"ecu{vehicle}", bus_cfg, lambda: EcuCore(codec, sc.controller_params(), vehicle, max_age), report)


def run_channel(sc: Scenario, bus_cfg: BusConfig, codec: Codec, report: Report = print_report) -> int:
    from bus.channel import ChannelCore
    from ecusim import build

    return _run("channel", bus_cfg, lambda: ChannelCore(codec, build.channel(sc), sc.platoon.followers), report)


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


def _lockstep(stepper, bus, step_timeout: float, on_step) -> None:
    """Each step: send the step's frames, wait for every command and CHAN_Done, integrate."""
    recv, send, handle = bus.recv, sender(bus), stepper.handle
    while not stepper.done:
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


def _realtime(stepper, bus, period: float, on_step) -> list[float]:
    """Send step k at t0 + k*period on the wall clock, never wait for the nodes: at each tick
    the previous step is closed with what arrived (missing commands are deadline misses).
    Returns the jitter of every tick: how late its SIM_Sync went out, in seconds."""
    recv, send, handle, now = bus.recv, sender(bus), stepper.handle, time.monotonic
    jitter = []
    t0 = now() + 0.05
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
              step_timeout: float = 10.0, progress_every_s: float = 0.2, figures: bool = True) -> int:
    """Step the platoon over the bus (lockstep or real time) and write the run folder, also when it fails."""
    from ecusim.metrics import write_run
    from plant.node import PlantStepper

    stepper = PlantStepper(codec, sc)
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
            jitter = _realtime(stepper, bus, sc.dt / sc.timing.speedup, on_step)
        else:
            _lockstep(stepper, bus, step_timeout, on_step)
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
                 "rejected_commands": stepper.rejected_cmds}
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
