"""What the SecOC-style authentication costs (issue 14, item 5; docs/security.md "Cost").

    PYTHONPATH=. .venv/bin/python benchmarks/secoc_cost.py [--frames 20000] [--repeats 7] [--runs 3]
                                                           [--rt-seconds 20] [--speedup 1]
                                                           [--skip-up] [--skip-realtime] [--out FILE]

(a) CPU time per frame of bus/secoc.py alone (``time.process_time``, the median of ``--repeats``
    runs of ``--frames`` frames each): signing (``Authenticator.secure``: one AES-128-CMAC over
    DataID || payload || FV, truncated) of a command (4 bytes) and of a BSM (8 bytes), and
    verifying (``Verifier.authentic`` then ``Verifier.cryptographic``: the receiver's pairing
    with one pending authentic PDU, the freshness check and one CMAC); for scale, what a step of
    the 9-follower platoon signs and verifies (2N + 1 signed: N commands and N + 1 BSMs; 3N - 1
    verified: N commands at the plant, at most 2N - 1 forwards at the ECUs).
(b) ``ecu-sim up scenarios/ngsim.yaml --port 0 -q --no-figures`` in lockstep, security off and on
    (``security: {enabled: true}``), interleaved, ``--runs`` each: the median wall time of the whole
    command and of the stepping (summary.json ``wall_time_s``), and the real-time factor.
(c) Real time (``timing: {mode: realtime, speedup: S}``, ``--rt-seconds`` simulated), security off
    and on, interleaved, ``--runs`` each: SIM_Sync jitter p50 / p99 / max and deadline misses
    (summary.json ``timing``), the median of the runs' figures and the worst.

Every loop is bounded by its options. This machine is shared and noisy: read the medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from bus import secoc
from bus.codec import Codec

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"
OUT = ROOT / "benchmarks" / "results" / "secoc_cost.txt"
KEY = bytes(range(16))


def _median_us(fn: Callable[[int], None], frames: int, repeats: int) -> float:
    """The median over ``repeats`` of the CPU time of ``fn(frames)`` per frame, in microseconds."""
    fn(min(frames, 1000))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.process_time_ns()
        fn(frames)
        times.append((time.process_time_ns() - t0) / frames / 1e3)
    return statistics.median(times)


def crypto(frames: int, repeats: int, followers: int) -> list[str]:
    codec = Codec.load(ROOT / "dbc" / "platoon.dbc")
    cmd = bytes(codec.encode("ECU_AccelCmd_3", {"AccelCmd": -0.25}, counter=5).data)
    bsm = bytes(codec.encode("V2V_BSM_2", {"Position": 123.45, "Accel": 0.5}, counter=5).data)
    auth = secoc.Authenticator(KEY, 3)

    def sign(payload: bytes) -> Callable[[int], None]:
        def run(n: int) -> None:
            secure = auth.secure
            for k in range(n):
                secure(payload, k)
        return run

    def verify(payload: bytes) -> Callable[[int], None]:
        pdus = [auth.secure(payload, k) for k in range(frames)]

        def run(n: int) -> None:
            ver: secoc.Verifier[int] = secoc.Verifier(secoc.Authenticator(KEY, 3))
            for k in range(n):
                ver.authentic(payload, k, k)
                if ver.cryptographic(pdus[k], k) is None:
                    raise SystemExit("a genuine frame did not verify")
        return run

    def key_schedule(n: int) -> None:
        for _ in range(n):
            secoc.Authenticator(KEY, 3)

    s_cmd, s_bsm = _median_us(sign(cmd), frames, repeats), _median_us(sign(bsm), frames, repeats)
    v_cmd, v_bsm = _median_us(verify(cmd), frames, repeats), _median_us(verify(bsm), frames, repeats)
    ks = _median_us(key_schedule, max(1, frames // 10), repeats)
    n = followers
    signed = s_cmd * n + s_bsm * (n + 1)  # N commands, N + 1 BSMs (the leader's by the plant)
    verified = v_cmd * n + v_bsm * (2 * n - 1)  # N commands at the plant, 2N - 1 forwards at the ECUs
    return [
        f"(a) CPU time per frame, bus/secoc.py alone (median of {repeats} x {frames} frames, process time)",
        f"    sign   ECU_AccelCmd (4 bytes): {s_cmd:6.2f} us    V2V_BSM (8 bytes): {s_bsm:6.2f} us",
        f"    verify ECU_AccelCmd (4 bytes): {v_cmd:6.2f} us    V2V_Rx  (8 bytes): {v_bsm:6.2f} us"
        "  (pairing + freshness + CMAC)",
        f"    an Authenticator's key schedule (once per sender and message): {ks:.2f} us",
        f"    per step of the {n}-follower platoon: {2 * n + 1} signed + {3 * n - 1} verified = "
        f"{(signed + verified) / 1e3:.3f} ms of CPU (of a 100 ms step)",
    ]


def _scenario(folder: Path, security: bool, realtime: float | None, seconds: float | None) -> Path:
    """scenarios/ngsim.yaml with absolute paths, security on or off, optionally in real time."""
    data = yaml.safe_load(NGSIM.read_text())
    data["leader"]["profile"] = str(NGSIM.parent / data["leader"]["profile"])
    data["dbc"] = str((NGSIM.parent / data["dbc"]).resolve())
    if security:
        data["security"] = {"enabled": True}
    if realtime is not None:
        data["timing"] = {"mode": "realtime", "speedup": realtime}
    if seconds is not None:
        data["duration"] = seconds
    name = f"{'on' if security else 'off'}-{'rt' if realtime else 'ls'}.yaml"
    path = folder / name
    path.write_text(yaml.safe_dump(data))
    return path


def _up(scenario: Path, out: Path, timeout: float) -> tuple[float, dict[str, Any]]:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "ecusim.cli", "up", str(scenario), "--port", "0", "-q",
                           "--no-figures", "--out", str(out)], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)
    wall = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    if proc.returncode != 0 and not summary.get("timing"):
        raise SystemExit(f"ecu-sim up {scenario.name} failed ({proc.returncode}): {proc.stderr.strip()[-500:]}")
    return wall, summary


def lockstep(folder: Path, runs: int) -> list[str]:
    paths = {on: _scenario(folder, on, None, None) for on in (False, True)}
    walls: dict[bool, list[float]] = {False: [], True: []}
    steps: dict[bool, list[float]] = {False: [], True: []}
    frames: dict[bool, int] = {}
    sim = 0.0
    for n in range(runs):
        for on in (False, True):  # interleaved: the machine's drift hits both alike
            wall, s = _up(paths[on], folder / f"ls-{on}-{n}", timeout=600)
            walls[on].append(wall)
            steps[on].append(s["wall_time_s"])
            sim = s["sim_time_s"]
            frames[on] = sum(ch["frames"] for ch in s["bus"]["channels"].values())
    lines = [f"(b) ecu-sim up scenarios/ngsim.yaml, lockstep ({sim:.0f} s simulated), interleaved, median of {runs}"]
    for on in (False, True):
        w, st = statistics.median(walls[on]), statistics.median(steps[on])
        lines.append(f"    security {'on ' if on else 'off'}: whole command {w:6.2f} s "
                     f"({min(walls[on]):.2f}-{max(walls[on]):.2f}), stepping {st:6.2f} s "
                     f"({min(steps[on]):.2f}-{max(steps[on]):.2f}) -> {sim / st:5.1f}x real time; "
                     f"{frames[on]} frames on the bus, {st / frames[on] * 1e6:.1f} us of stepping per frame")
    ratio = statistics.median(steps[True]) / statistics.median(steps[False])
    lines.append(f"    stepping with security / without: {ratio:.2f}; frames with / without: "
                 f"{frames[True] / frames[False]:.2f} (the SEC frames: one per command, BSM and forward)")
    return lines


def realtime(folder: Path, runs: int, seconds: float, speedup: float) -> list[str]:
    paths = {on: _scenario(folder, on, speedup, seconds) for on in (False, True)}
    got: dict[bool, list[dict[str, Any]]] = {False: [], True: []}
    for n in range(runs):
        for on in (False, True):
            _, s = _up(paths[on], folder / f"rt-{on}-{n}", timeout=seconds / speedup * 3 + 120)
            got[on].append(s["timing"])
    lines = [f"(c) real time, speedup {speedup:g}, {seconds:.0f} s simulated ({seconds / speedup:.0f} s wall), "
             f"interleaved, {runs} runs each: SIM_Sync jitter (median of the runs; worst run)"]
    for on in (False, True):
        ts = got[on]

        def med(key: str, ts: list[dict[str, Any]] = ts) -> float:
            return statistics.median(t["jitter_ms"][key] for t in ts)

        misses = [t["deadline_misses"] for t in ts]
        lines.append(f"    security {'on ' if on else 'off'}: p50 {med('p50'):.2f} ms, p99 {med('p99'):.2f} ms, "
                     f"max {med('max'):.2f} ms (worst {max(t['jitter_ms']['max'] for t in ts):.2f} ms); "
                     f"deadline misses {misses} (of {int(seconds / 0.1) * 9} commands a run)")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--runs", type=int, default=3, help="up runs per setting (default 3)")
    ap.add_argument("--rt-seconds", type=float, default=20.0)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--skip-up", action="store_true", help="only (a)")
    ap.add_argument("--skip-realtime", action="store_true", help="(a) and (b)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if not (1 <= args.frames <= 1_000_000 and 1 <= args.repeats <= 100 and 1 <= args.runs <= 20
            and 1 <= args.rt_seconds <= 600 and 0.1 <= args.speedup <= 10):
        ap.error("--frames 1..1e6, --repeats 1..100, --runs 1..20, --rt-seconds 1..600, --speedup 0.1..10")
    lines = crypto(args.frames, args.repeats, 9)
    print("\n".join(lines), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_up:
            more = lockstep(Path(tmp), args.runs)
            print("\n".join(more), flush=True)
            lines += more
            if not args.skip_realtime:
                more = realtime(Path(tmp), args.runs, args.rt_seconds, args.speedup)
                print("\n".join(more), flush=True)
                lines += more
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"written to {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
