"""`ecu-sim up` figures: lockstep real-time factor beside the twin, and real-time jitter.

    .venv/bin/python benchmarks/up_rtf.py [--runs 3] [--rt-seconds 30] [--skip-realtime] [--scenario FILE]
                                          [--medium ideal|can]

1. Lockstep, the 240 s NGSIM scenario (9 followers), `--runs` times: wall time of the stepping
   (the plant's loop) and of the whole `up` (hub and process start, run, shutdown, bus.log
   analysis), real-time factor, frames on the bus (all recorded), CPU seconds per process;
   the twin on the same scenario in the same run. Target: >= 25x real time (< 10 s).
2. Real time at speedup 1 for 10 and 32 vehicles (9 and 31 followers), `--rt-seconds` simulated
   seconds each: SIM_Sync jitter p50/p99/max and deadline misses. Target: no misses, p99 < 10 ms.

``--medium can``: both parts on the hub's CAN medium (the scenario's ``bus.medium: can``; the twin
too); real time then also prints how far from the model's frame ends the hub wrote the frames
(summary.json ``run.hub.medium_lateness_ms``: p50/p99/max of |write time - model end|).

Medians over the runs are printed; this machine is noisy.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

from bus.codec import Codec
from ecusim.scenario import load_scenario
from ecusim.supervisor import Supervisor
from ecusim.twin import run_twin

ROOT = Path(__file__).resolve().parents[1]


def up_once(sc, codec, folder):
    t0 = time.perf_counter()
    status, reason = Supervisor(sc, codec, folder, figures=False).run()
    total = time.perf_counter() - t0
    if status != 0:
        raise SystemExit(f"run failed: {reason}")
    return total, read_summary(folder)


def read_summary(folder):
    return json.loads((folder / "summary.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--rt-seconds", type=float, default=30.0)
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "ngsim.yaml"),
                    help="lockstep scenario (e.g. scenarios/faults-ecu.yaml: the cost of the faults' pauses)")
    ap.add_argument("--medium", choices=("ideal", "can"), default=None,
                    help="the hub's medium for both parts (default: the scenario's, ngsim.yaml: ideal)")
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    bus = {"options": {"port": 0}} | ({"medium": args.medium} if args.medium else {})
    sc = sc.model_copy(update={"bus": sc.bus.model_copy(update=bus)})
    codec = Codec.load(sc.dbc)

    with tempfile.TemporaryDirectory() as tmp:
        loops, totals, twins, last = [], [], [], None
        for n in range(args.runs):
            total, s = up_once(sc, codec, Path(tmp) / f"up{n}")
            loops.append(s["wall_time_s"])
            totals.append(total)
            twins.append(run_twin(sc, codec).wall_time_s)
            last = s
        sim = last["sim_time_s"]
        ch = last["bus"]["channels"]["vcan0"]
        print(f"lockstep, {sc.name}, {sc.bus.medium} medium: {sc.platoon.followers} followers, {last['steps']} steps, "
              f"{sim:.0f} s simulated, {args.runs} runs (median, min-max)")
        for label, xs in (("up: stepping", loops), ("up: whole command", totals), ("twin: stepping", twins)):
            med = statistics.median(xs)
            print(f"  {label:18s} {med:7.2f} s ({min(xs):.2f}-{max(xs):.2f})  -> {sim / med:7.1f}x real time")
        print(f"  frames on the bus: {ch['frames']} recorded in bus.log ({ch['frames'] / last['steps']:.1f} per step), "
              f"load {ch['load_percent']:.1f} % of {last['bus']['bitrate'] // 1000} kbit/s over simulated time")
        procs = last["run"]["processes"]
        cpu = {name: p.get("cpu_s") for name, p in procs.items()}
        ecus = [v for k, v in cpu.items() if k.startswith("ecu") and v is not None]
        print("  CPU seconds (last run): " + ", ".join(
            f"{k} {v:.2f}" for k, v in cpu.items() if not k.startswith("ecu") and v is not None)
            + f", each ECU {statistics.median(ecus):.2f} (x{len(ecus)})"
            + f"; total {sum(v for v in cpu.values() if v):.1f} s")

        if args.skip_realtime:
            return
        for followers in (9, 31):
            rt = sc.model_copy(update={
                "duration": args.rt_seconds,
                "platoon": sc.platoon.model_copy(update={"followers": followers}),
                "timing": sc.timing.model_copy(update={"mode": "realtime", "speedup": 1.0}),
            })
            _, s = up_once(rt, codec, Path(tmp) / f"rt{followers}")
            t = s["timing"]
            j = t["jitter_ms"]
            print(f"real time, {sc.bus.medium} medium, {followers + 1} vehicles, {args.rt_seconds:.0f} s at speedup 1: "
                  f"jitter p50 {j['p50']:.2f} ms, p99 {j['p99']:.2f} ms, max {j['max']:.2f} ms; deadline misses "
                  f"{t['deadline_misses']}, late commands {t['late_commands']}; bus load "
                  f"{s['bus']['channels']['vcan0']['load_percent']:.1f} %")
            lat = s["run"].get("hub", {}).get("medium_lateness_ms")
            if lat:
                print(f"  hub lateness |write - model end| over {lat['frames']} frames: p50 {lat['p50']:.3f} ms, "
                      f"p99 {lat['p99']:.3f} ms, max {lat['max']:.3f} ms")
            elif sc.bus.medium == "can":
                print("  hub lateness: not in summary.json")


if __name__ == "__main__":
    main()
