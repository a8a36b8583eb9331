"""Per-vehicle and per-link metrics of a run (DESIGN section 8), and the run folder."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from bus.protocol import FAULT, MODE_NAMES, NO_STATUS, Mode
from ecusim.faults import FaultPlan, describe
from ecusim.result import RunResult
from ecusim.scenario import dump_scenario

TRAJECTORY_COLUMNS = ("t", "vehicle", "x", "v", "a", "u", "mode", "alpha", "beta", "spacing_error", "speed_error")


def summary(r: RunResult) -> dict:
    """summary.json: per-vehicle errors, speed std, min gap, collisions, mode occupancy; per-link PDR."""
    e, dv, gap = r.spacing_error(), r.speed_error(), r.gap()
    T = r.scenario.dt
    vehicles: list[dict[str, Any]] = []
    for i in range(1, r.followers + 1):
        modes = r.mode[:, i]
        occupancy = {m.name: float(np.mean(modes == m)) for m in Mode}
        for value in (FAULT, NO_STATUS):  # fail-safe, or no status at all (crashed, hung, off)
            if np.any(modes == value):
                occupancy[MODE_NAMES[value]] = float(np.mean(modes == value))
        hit = np.nonzero(gap[:, i] <= 0.0)[0]
        vehicles.append({
            "vehicle": i,
            "spacing_error_max_abs_m": float(np.max(np.abs(e[:, i]))),
            "spacing_error_std_m": float(np.std(e[:, i])),
            "speed_error_max_abs_mps": float(np.max(np.abs(dv[:, i]))),
            "speed_error_std_mps": float(np.std(dv[:, i])),
            "speed_std_mps": float(np.std(r.v[:, i])),
            "min_gap_m": float(np.min(gap[:, i])),
            "collision": bool(hit.size),
            "first_collision_t_s": float(hit[0] * T) if hit.size else None,
            "mode_occupancy": occupancy,
            "mode_switches": int(np.count_nonzero(np.diff(modes))),
        })
    attempts = r.delivered.shape[0]
    links = [
        {"src": s, "dst": d, "pdr": float(np.mean(r.delivered[:, j])) if attempts else None}
        for j, (s, d) in enumerate(r.links)
    ]
    sim_time = len(r.t) * T
    out = {
        "scenario": r.scenario.name,
        "seed": r.scenario.seed,
        "policy": r.scenario.controller.policy,
        "discretisation": r.scenario.controller.discretisation,
        "steps": int(len(r.t)),
        "sim_time_s": sim_time,
        "wall_time_s": r.wall_time_s,
        "real_time_factor": sim_time / r.wall_time_s if r.wall_time_s > 0 else None,
        "leader_speed_std_mps": float(np.std(r.v[:, 0])),
        "collisions": sum(v["collision"] for v in vehicles),
        "vehicles": vehicles,
        "links": links,
    }
    if r.scenario.faults or any(e["event"].startswith(("fault_", "command_", "fallback_")) for e in r.events):
        out["failsafe"] = failsafe_summary(r)
    if r.scenario.faults:
        out["faults"] = describe(FaultPlan(r.scenario))
    return out


def failsafe_summary(r: RunResult) -> dict:
    """Per follower: steps on the plant's command fallback and in the ECU's FAULT state, and the
    largest change of applied acceleration between steps (the jump a restart must not make)."""
    count = Counter((e["event"], e.get("vehicle")) for e in r.events)
    jerk = np.abs(np.diff(r.a[:, 1:], axis=0)) / r.scenario.dt if len(r.t) > 1 else np.zeros((0, r.followers))
    return {
        "crc_rejected_commands": r.counters.get("crc_rejected_commands", 0),
        "vehicles": [{"vehicle": i,
                      "command_missing": count[("command_missing", i)],
                      "fallback_decel": count[("fallback_decel", i)],
                      "fault_steps": int(np.sum(r.mode[:, i] == FAULT)),
                      "no_status_steps": int(np.sum(r.mode[:, i] == NO_STATUS)),
                      "max_jerk_mps3": float(jerk[:, i - 1].max()) if len(jerk) else 0.0}
                     for i in range(1, r.followers + 1)],
    }


def trajectory_csv(r: RunResult) -> str:
    """trajectory.csv text, one row per step and vehicle.

    Floats are written with repr() so that two runs are byte-identical exactly
    when their values are bit-identical (the lockstep-equals-twin check).
    """
    e, dv = r.spacing_error(), r.speed_error()
    names = MODE_NAMES
    n1 = r.followers + 1

    def col(a: np.ndarray) -> list[str]:  # row-major: step by step, vehicle by vehicle
        return list(map(repr, a.ravel().tolist()))

    t = np.repeat([repr(round(t, 6)) for t in r.t.tolist()], n1).tolist()
    vehicle = [str(i) for i in range(n1)] * len(r.t)
    a = col(r.a)
    # u: the command received and applied; empty where there was none (the fallback's a applied)
    u = a if np.array_equal(r.u, r.a) else ["" if x != x else repr(x) for x in r.u.ravel().tolist()]
    mode = [names[m] for m in r.mode.ravel().tolist()]
    rows = zip(t, vehicle, col(r.x), col(r.v), a, u, mode, map(str, r.alpha.ravel().tolist()),
               map(str, r.beta.ravel().tolist()), col(e), col(dv), strict=True)  # all (K, N+1) flattened
    return ",".join(TRAJECTORY_COLUMNS) + "\n" + "".join(",".join(row) + "\n" for row in rows)


def write_run(r: RunResult, folder: Path, extra: dict | None = None) -> dict:
    """Write scenario.yaml, trajectory.csv, events.jsonl and summary.json into folder."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scenario.yaml").write_text(dump_scenario(r.scenario))
    (folder / "trajectory.csv").write_text(trajectory_csv(r))
    encode = json.JSONEncoder().encode
    (folder / "events.jsonl").write_text("".join(encode(ev) + "\n" for ev in r.events))
    s = summary(r)
    if extra:
        s.update(extra)
    (folder / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    return s
