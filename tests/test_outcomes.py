"""Truthful outcomes: ``complete`` only when every step ran with every node well; a failed run
names the node that really failed (the hub, when the bus died or froze); a real-time run whose
commands mostly missed their deadline does not report success."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import yaml
from conftest import processes_named, up_while

from ecusim import testing

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"


def _scenario(tmp_path: Path, **changes) -> Path:
    data = yaml.safe_load(NGSIM.read_text())
    data["leader"]["profile"] = str(ROOT / "scenarios" / "data" / "ngsim_i80_leader.csv")
    data["dbc"] = str(ROOT / "dbc" / "platoon.dbc")
    data.update(changes)
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _up_and(tmp_path: Path, scenario: Path, act, *extra: str) -> tuple[subprocess.CompletedProcess, dict]:
    """``ecu-sim up``; once the plant runs, ``act()``; the finished process and summary.json."""
    proc = up_while(scenario, tmp_path / "up", act, *extra)
    return proc, json.loads((tmp_path / "up" / "summary.json").read_text())


def test_a_killed_hub_is_named_as_what_failed(tmp_path, no_orphans):
    def kill_hub():
        [hub] = processes_named("ecu-sim-hub")
        os.kill(hub, signal.SIGKILL)

    proc, s = _up_and(tmp_path, _scenario(tmp_path, duration=240.0), kill_hub)
    assert proc.returncode == 1
    assert "the bus: hub (pid" in proc.stderr and "was killed by SIGKILL" in proc.stderr
    assert s["complete"] is False and "hub" in s["run"]["reason"]


def test_a_stopped_hub_is_named_not_a_step_timeout_of_the_nodes(tmp_path, no_orphans):
    stopped: list[int] = []

    def stop_hub():
        [hub] = processes_named("ecu-sim-hub")
        os.kill(hub, signal.SIGSTOP)
        stopped.append(hub)

    try:
        # (a 2 s step timeout: the plant gives up on the stopped bus sooner than the default 10 s)
        proc, s = _up_and(tmp_path, _scenario(tmp_path, duration=240.0), stop_hub, "--timeout", "60",
                          "--step-timeout", "2")
    finally:
        for pid in stopped:  # (the supervisor's SIGKILL ends it anyway; never leave it stopped)
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
    assert proc.returncode == 1
    assert "the bus: hub" in proc.stderr and "is stopped (SIGSTOP)" in proc.stderr, proc.stderr
    assert s["complete"] is False


def test_a_real_time_run_whose_commands_mostly_miss_fails(tmp_path, no_orphans):
    # 1 ms a step (speedup 100, the most a scenario may ask) for 20 followers on 2 cores: most commands miss
    sc = _scenario(tmp_path, duration=4.0, timing={"mode": "realtime", "speedup": 100.0},
                   platoon={"followers": 20})
    proc = subprocess.run([sys.executable, "-m", "ecusim.cli", "up", str(sc), "--out", str(tmp_path / "rt"),
                           "--port", "0", "--no-figures", "--quiet"], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    s = json.loads((tmp_path / "rt" / "summary.json").read_text())
    missed = s["timing"]["deadline_misses"]
    assert missed > 0.1 * 40 * 20, s["timing"]
    assert proc.returncode == 1 and "missed their deadline" in proc.stderr
    assert s["complete"] is False


def test_a_run_ended_early_is_not_complete(tmp_path, no_orphans):
    with testing.start(NGSIM, folder=tmp_path / "early", duration=10.0, platoon={"followers": 3}) as run:
        run.step_to(2.0)
        out = run.finish(early=True)
    assert len(out.t) == 20 and out.summary["complete"] is False
