"""The attack x defence table of docs/security.md ("Results"), measured on the twin.

    PYTHONPATH=. .venv/bin/python benchmarks/security_table.py [--seeds 20] [--jobs 1]
                                                               [--out benchmarks/results/security_table.md]

Every cell is one scenario run with the seeds 1 .. ``--seeds`` (the NGSIM channel's loss is seeded,
and so are the bench keys and the attacker's forged MACs; the attacks themselves are
deterministic). The attacks and their undefended and defended runs are the shipped
``scenarios/attack-*.yaml``; the other cells are those files (or scenarios/ngsim.yaml) with the
``security:`` of their defence, or with another attack (the V2V spoof of docs/faults.md, and
the bus-off attack on the CAN medium of attack-dos.yaml). Columns:

* **collisions**: runs in which some follower's gap reached 0, of all runs (in brackets the
  followers that hit their predecessor in any run);
* **min gap**: the smallest bumper-to-bumper gap of any follower over all runs (negative: the
  model has no contact, the vehicle drives on through its predecessor);
* **max |e| victim**: the largest |spacing error| (eq. 5) of the victim over all runs (of every
  follower where the attack has no victim; of each, in the victims' order, where it has two);
* **frames rejected**: per run, on the mean: every frame a receiver refused, the plant's
  commands (E2E CRC, stale counter, MAC) and the ECUs' V2V frames (``v2v_rejected``: E2E, counter,
  MAC), with the MAC rejections in brackets;
* **detection delay**: steps from the attack's first step to the first ``v2v_distrust`` event at
  or after it (mean over the runs that detected it, and how many did);
* **false alarms**: ``v2v_distrust`` events in the runs without any attack (total over all runs,
  and the runs that had one).

The misbehaviour-detection cells need ``security.misbehaviour`` in the scenario schema; on a tree
without it they say so and the rest of the table is measured. The table is printed and written
to ``--out``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ecusim import testing
from ecusim.scenario import SecurityConfig
from ecusim.twin import run_twin

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
OUT = ROOT / "benchmarks" / "results" / "security_table.md"
#: the lead's misbehaviour detection (ecu/misbehaviour.py) is in the scenario schema
DETECTION = "misbehaviour" in SecurityConfig.model_fields
SECOC = {"enabled": True}
DETECT = {"misbehaviour": {"enabled": True}}
BOTH = {"enabled": True, "misbehaviour": {"enabled": True}}
BUS_OFF = [{"kind": "bus_off_attack", "message": "ECU_AccelCmd_3", "start": 60.0, "duration": 5.0}]
V2V_SPOOF = [{"kind": "spoof", "message": "V2V_Rx_2_3", "offset": {"Accel": -3.0}, "start": 60.0, "duration": 10.0}]


@dataclass(frozen=True)
class Cell:
    attack: str
    defence: str
    file: str  # in scenarios/
    victims: tuple[int, ...] | None  # None: every follower
    security: dict[str, Any] | None = None  # replaces the file's security: (None: the file's)
    faults: list[dict[str, Any]] | None = None  # replaces the file's faults (None: the file's)
    detection: bool = field(default=False)  # needs security.misbehaviour

    def scenario(self, seed: int) -> Any:
        over: dict[str, Any] = {"seed": seed}
        if self.security is not None:
            over["security"] = self.security
        if self.faults is not None:
            over["faults"] = self.faults
        return testing.scenario(SCENARIOS / self.file, **over)


CELLS = [
    Cell("none", "none", "ngsim.yaml", None),
    Cell("none", "SecOC", "ngsim.yaml", None, SECOC),
    Cell("none", "detection", "ngsim.yaml", None, DETECT, detection=True),
    Cell("none", "SecOC + detection", "ngsim.yaml", None, BOTH, detection=True),
    Cell("spoof ECU_AccelCmd_3 (+3 m/s^2, 10 s)", "none", "attack-spoof.yaml", (3,)),
    Cell("spoof ECU_AccelCmd_3 (+3 m/s^2, 10 s)", "SecOC", "attack-spoof-secoc.yaml", (3,)),
    Cell("spoof V2V_Rx_2_3 (Accel -3 m/s^2, 10 s)", "none", "ngsim.yaml", (3,), faults=V2V_SPOOF),
    Cell("spoof V2V_Rx_2_3 (Accel -3 m/s^2, 10 s)", "SecOC", "ngsim.yaml", (3,), SECOC, V2V_SPOOF),
    Cell("replay ECU_AccelCmd_3 (16 steps back, 20 s)", "none", "attack-replay.yaml", (3,)),
    Cell("replay ECU_AccelCmd_3 (16 steps back, 20 s)", "SecOC", "attack-replay-secoc.yaml", (3,)),
    Cell("falsify V2V_BSM_2 (Accel +6 m/s^2, 10 s)", "none", "attack-falsify.yaml", (3, 4)),
    Cell("falsify V2V_BSM_2 (Accel +6 m/s^2, 10 s)", "SecOC", "attack-falsify.yaml", (3, 4), SECOC),
    Cell("falsify V2V_BSM_2 (Accel +6 m/s^2, 10 s)", "detection", "attack-falsify-detect.yaml", (3, 4),
         detection=True),
    Cell("falsify V2V_BSM_2 (Accel +6 m/s^2, 10 s)", "SecOC + detection", "attack-falsify.yaml", (3, 4), BOTH,
         detection=True),
    Cell("dos_flood 0x000 (5 s, CAN medium)", "none", "attack-dos.yaml", None),
    Cell("bus_off_attack ECU_AccelCmd_3 (5 s, CAN medium)", "none", "attack-dos.yaml", (3, 4), faults=BUS_OFF),
]


def measure(cell: Cell, seed: int) -> dict[str, Any]:
    """One run of a cell: what the table's columns need."""
    sc = cell.scenario(seed)
    t0 = time.perf_counter()
    r = run_twin(sc)
    wall = time.perf_counter() - t0
    gap, e = r.gap()[:, 1:], r.spacing_error()
    victims = list(cell.victims) if cell.victims else list(range(1, r.followers + 1))
    c = r.counters
    mac = c.get("mac_rejected_commands", 0) + sum(c.get("mac_rejected_v2v", {}).values())
    v2v = sum(ev.get("frames", 1) for ev in r.events if ev["event"] == "v2v_rejected")
    commands = c.get("crc_rejected_commands", 0) + c.get("stale_commands", 0) + c.get("mac_rejected_commands", 0)
    starts = [ev["k0"] for ev in r.events if ev["event"] == "fault_start"]
    distrust = [ev["step"] for ev in r.events if ev["event"] == "v2v_distrust"]
    k0 = min(starts) if starts else None
    delay = next((k - k0 for k in distrust if k >= k0), None) if k0 is not None else None
    hit = [i + 1 for i in range(gap.shape[1]) if (gap[:, i] <= 0).any()]
    return {"collided": bool(hit), "hit": hit, "min_gap": float(gap.min()),
            "e_victim": np.abs(e[:, victims]).max(axis=0).tolist(), "rejected": commands + v2v, "mac": mac,
            "delay": delay, "distrust": len(distrust), "attacked": bool(starts), "wall": wall}


def _job(args: tuple[int, int]) -> tuple[int, int, dict[str, Any]]:
    i, seed = args
    return i, seed, measure(CELLS[i], seed)


def _mean(xs: list[float]) -> float:
    return statistics.fmean(xs) if xs else float("nan")


def row(cell: Cell, runs: list[dict[str, Any]]) -> str:
    n = len(runs)
    victim = "all" if cell.victims is None else ", ".join(map(str, cell.victims))
    head = f"| {cell.attack} | {cell.defence} | {victim} "
    if not runs:
        return head + "| needs `security.misbehaviour` (not in this tree) | | | | | |"
    collided = sum(r["collided"] for r in runs)
    hit = sorted({i for r in runs for i in r["hit"]})
    per = [max(es) for es in zip(*(r["e_victim"] for r in runs), strict=True)]  # per victim, over the runs
    e_victim = f"{max(per):.2f}" if cell.victims is None else " / ".join(f"{x:.2f}" for x in per)
    who = f" ({', '.join(map(str, hit))})" if hit else ""
    mac = _mean([r["mac"] for r in runs])
    rejected = f"{_mean([r['rejected'] for r in runs]):.1f}" + (f" (MAC {mac:.1f})" if mac else "")
    if cell.detection and runs[0]["attacked"]:
        got = [r["delay"] for r in runs if r["delay"] is not None]
        delay = f"{_mean(got):.1f} ({len(got)}/{n} detected)" if got else f"none detected (0/{n})"
    else:
        delay = "-"
    if cell.detection and not runs[0]["attacked"]:
        alarms = sum(r["distrust"] for r in runs)
        false = f"{alarms} ({sum(r['distrust'] > 0 for r in runs)}/{n} runs)"
    else:
        false = "-"
    return (head + f"| {collided}/{n}{who} | {min(r['min_gap'] for r in runs):.2f} "
            f"| {e_victim} | {rejected} | {delay} | {false} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="seeds 1 .. N per cell (default 20)")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if not 1 <= args.seeds <= 1000 or not 1 <= args.jobs <= 64:
        ap.error("--seeds must be 1 .. 1000 and --jobs 1 .. 64")
    todo = [(i, s) for i, cell in enumerate(CELLS) if DETECTION or not cell.detection
            for s in range(1, args.seeds + 1)]
    results: dict[int, list[dict[str, Any]]] = {i: [] for i in range(len(CELLS))}
    t0 = time.perf_counter()
    if args.jobs > 1:
        with multiprocessing.get_context("fork").Pool(args.jobs) as pool:
            done = list(pool.imap_unordered(_job, todo))
    else:
        done = [_job(job) for job in todo]
    for i, _seed, out in sorted(done, key=lambda d: (d[0], d[1])):
        results[i].append(out)
    wall = time.perf_counter() - t0
    lines = [
        f"Measured on the twin, seeds 1..{args.seeds} per cell (`benchmarks/security_table.py --seeds {args.seeds}`);"
        " the scenarios are scenarios/ngsim.yaml (240 s, 9 followers, L = 5 m, the distance-dependent"
        " channel) with the attack of the row, from 60 s.",
        "",
        "| attack | defence | victim | collisions | min gap (m) | max \\|e\\| victim (m) | frames rejected (mean) "
        "| detection delay (steps) | false alarms |",
        "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        *(row(cell, results[i]) for i, cell in enumerate(CELLS)),
        "",
        "Collisions: runs in which a follower's gap reached 0 (in brackets the followers that did, in any"
        " run). Min gap: every follower, every run (negative: the model has no contact, a vehicle drives"
        " on through its predecessor). Max |e|: the victim's largest |spacing error| over the runs (one"
        " figure per victim). Frames rejected: per run, the commands the plant refused (E2E CRC, stale"
        " counter, MAC) and the V2V frames the ECUs refused (v2v_rejected), MAC rejections in brackets."
        " Detection delay: steps from the attack's first step to the first v2v_distrust. False alarms:"
        " v2v_distrust events in the runs without an attack.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    runs = sum(len(v) for v in results.values())
    print(f"{runs} runs in {wall:.0f} s wall ({args.jobs} job(s))", file=sys.stderr)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"written to {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
