"""Real-time factor of the in-process twin on the 240 s NGSIM scenario.

    .venv/bin/python benchmarks/twin_rtf.py [--runs 7] [--scenario scenarios/ngsim.yaml] [--engine twin|frames]

Prints, over several runs, the median (and min/max) wall time of the simulation loop and
of the whole job (setup + loop + writing trajectory.csv/summary.json/events.jsonl, no
figures), and the real-time factors. Target (issue: foundation): >= 500x on the 2-core machine.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from bus.codec import Codec
from ecusim.engine import FrameEngine
from ecusim.metrics import write_run
from ecusim.scenario import load_scenario
from ecusim.twin import run_twin

ROOT = Path(__file__).resolve().parents[1]


def _run_frames(sc, codec):
    engine = FrameEngine(sc, codec)
    t0 = time.perf_counter()
    engine.step_to(engine.steps)
    return engine.result(time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "ngsim.yaml"))
    ap.add_argument("--engine", choices=("twin", "frames"), default="twin",
                    help="twin (fast path + frame engine) or frames (the in-process frame engine alone)")
    args = ap.parse_args()
    run = run_twin if args.engine == "twin" else _run_frames
    sc = load_scenario(args.scenario)
    codec = Codec.load(sc.dbc)
    run(sc.model_copy(update={"duration": 5.0}), codec)  # warm-up (imports, caches)
    loop, job = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for n in range(args.runs):
            t0 = time.perf_counter()
            r = run(sc, codec)
            write_run(r, Path(tmp) / f"run{n}")
            job.append(time.perf_counter() - t0)
            loop.append(r.wall_time_s)
    sim = len(r.t) * sc.dt
    print(f"{args.engine}, scenario {sc.name}: {sc.platoon.followers} followers, {len(r.t)} steps, "
          f"{sim:.0f} s simulated, "
          f"loss model {sc.channel.loss.model}, {args.runs} runs")
    for label, xs in (("simulation loop", loop), ("whole job (incl. outputs)", job)):
        med = statistics.median(xs)
        print(f"  {label:26s} median {med * 1000:7.1f} ms (min {min(xs) * 1000:.1f}, max {max(xs) * 1000:.1f})"
              f"  -> {sim / med:6.0f}x real time (range {sim / max(xs):.0f}-{sim / min(xs):.0f}x)")


if __name__ == "__main__":
    main()
