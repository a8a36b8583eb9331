"""Outside nodes that misbehave: a device under test whose commands fail their E2E check, one that
reboots while the run waits for it, one that floods; the channel's and the plant's answer time
under load. The device is the project's own ECU core behind a raw client (tests/faulty_dut.py)."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import CONNECT_RE, Raw, default_sigint, up_with_outside
from conftest import ngsim_data as _data
from conftest import ngsim_scenario as _scenario

from bus.channel import ChannelCore
from bus.codec import Codec
from ecusim import params
from ecusim.clock import LockstepDriver, Outside, StepTimeout
from ecusim.faults import FaultPlan
from ecusim.scenario import parse_scenario
from ecusim.supervisor import RunFailed, Supervisor
from plant.node import PlantStepper

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "platoon.dbc"
CODEC = Codec.load(DBC)


def _status(i, k):
    return CODEC.encode(f"ECU_Status_{i}", {"Mode": 0, "Alpha": 1, "Beta": 1, "SpacingError": 0, "RejectedFrames": 0,
                                            "Step": k, "RadarHold": 0, "EgoHold": 0, "Transfer": 0, "Distrust": 0}, counter=k)


def _cmd(i, k, u=0.5, counter=None):
    return CODEC.encode(f"ECU_AccelCmd_{i}", {"AccelCmd": u}, counter=k if counter is None else counter)


def _stepper(sc):
    return PlantStepper(CODEC, params.plant_params(sc), None, params.timing(sc), outside=[int(n[3:]) for n in
                                                                                    sc.external.nodes])


def _all_but(st, vehicle, k=0):
    for i in range(1, 10):
        if i != vehicle:
            st.handle(_cmd(i, k))
            st.handle(_status(i, k))
    st.handle(CODEC.encode("CHAN_Done", {"Step": k, "Delivered": 17, "Dropped": 0}))


def _dut(scenario, *args):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def start(host, port, channel):
        return subprocess.Popen([sys.executable, str(ROOT / "tests" / "faulty_dut.py"), str(scenario), "--host", host,
                                 "--port", str(port), "--channel", channel, *args], cwd=ROOT, env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return start


def _events(folder, kind):
    return [e for e in map(json.loads, (folder / "events.jsonl").read_text().splitlines()) if e["event"] == kind]


# ---- a command that fails its check is an answer, not silence --------------------------------------

@pytest.mark.parametrize("bad", ["crc", "counter"])
def test_an_outside_ecus_refused_command_does_not_make_the_step_wait(bad):
    """Its status (the last of its answers) is in: the step is complete without waiting for the
    answer time, the command is refused as anyone's, and the node is not late."""
    sc = parse_scenario(_data(external=["ecu3"]), ROOT / "scenarios")
    st = _stepper(sc)
    st.begin()
    _all_but(st, 3)
    cmd = _cmd(3, 0, counter=15) if bad == "counter" else _cmd(3, 0)
    if bad == "crc":
        cmd.data[0] ^= 0xFF
    st.handle(cmd)
    assert not st.complete
    st.handle(_status(3, 0))
    assert st.complete and st.late_answers == {}
    assert (st.rejected_cmds, st.stale_cmds) == ((1, 0) if bad == "crc" else (0, 1))
    # a built-in ECU is still waited for (without faults its command always comes)
    st2 = _stepper(parse_scenario(_data(), ROOT / "scenarios"))
    st2.begin()
    _all_but(st2, 3)
    st2.handle(_status(3, 0))
    assert not st2.complete


def test_a_run_whose_outside_ecu_sends_bad_crcs_is_not_ended_as_silent(tmp_path):
    """Before: without a fault in the scenario every step waited the answer time, was counted late
    and the run ended with 'no answer to the last 50 steps'; with any unrelated fault it completed."""
    scenario = _scenario(tmp_path, external={"nodes": ["ecu3"], "answer_timeout_s": 0.2})
    out = tmp_path / "run"
    up, _ = up_with_outside(scenario, out, _dut(scenario, "--mode", "crc", "--from", "150"), timeout=60)
    assert up.returncode == 0, up.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["external"]["late"] == {"ecu3": 0} and s["rejected_commands"] == 50
    assert len(_events(out, "crc_reject")) == 50 and not _events(out, "answer_late")
    assert "device under test ecu3: answered 200 of 200 steps in time" in up.stdout


# ---- a device that reboots while the run waits for it ------------------------------------------------

def test_a_client_that_closes_again_no_longer_counts_as_connected(tmp_path):
    """Two outside nodes; one device connects, closes, connects again (a reboot): that is one
    node, not two, and the run does not start without the second."""
    scenario = _scenario(tmp_path, external={"nodes": ["ecu3", "ecu5"], "connect_timeout_s": 2.0})
    up = subprocess.Popen([sys.executable, "-m", "ecusim.cli", "up", str(scenario), "--out", str(tmp_path / "run"),
                           "--port", "0", "--no-figures", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    clients = []
    try:
        assert up.stdout is not None
        for line in up.stdout:
            m = re.search(CONNECT_RE, line)
            if m:
                break
        first = Raw(int(m.group(2))).rawmode()
        time.sleep(0.3)  # the supervisor counts it
        first.close()
        time.sleep(0.3)
        clients.append(Raw(int(m.group(2))).rawmode())
        out, err = up.communicate(timeout=30)
    finally:
        for c in clients:
            c.close()
        if up.poll() is None:
            up.kill()
            up.wait()
    assert up.returncode == 1, out + err
    assert "outside node left: " in out
    assert "external: 1 of 2 outside node(s) (ecu3, ecu5) did not open vcan0 in rawmode" in err
    assert not (tmp_path / "run" / "trajectory.csv").exists()  # the plant never started


# ---- the channel's deadline is for the outside ECU's BSM only -----------------------------------------

def _bsm(j, k):
    return CODEC.encode(f"V2V_BSM_{j}", {"Position": 10.0 * j, "Accel": 0.0}, counter=k)


def test_the_channel_stops_waiting_at_its_deadline_only_for_outside_bsms():
    sc = parse_scenario(_data(), ROOT / "scenarios")
    core = ChannelCore(CODEC, params.channel(sc), 9, outside=[3])
    assert core.handle(_bsm(0, 0)) == []
    assert core.handle(CODEC.encode("SIM_Sync", {"Step": 0})) == []
    for j in (1, 4, 5, 6, 7, 8, 9):
        assert core.handle(_bsm(j, 0)) == []
    assert core.close() == [] and core.open  # built-in ECU 2's BSM is still waited for
    assert core.handle(_bsm(3, 0)) == []  # ECU 3's, after its deadline: late
    out = core.handle(_bsm(2, 0))
    assert out and out[-1].arbitration_id == CODEC.message("CHAN_Done").frame_id and not core.open
    assert CODEC.message("V2V_Rx_3_4").frame_id not in {f.arbitration_id for f in out}
    # without outside nodes (real time) the deadline decides at once
    rt = ChannelCore(CODEC, params.channel(sc), 9)
    rt.handle(CODEC.encode("SIM_Sync", {"Step": 0}))
    assert rt.close()[-1].arbitration_id == CODEC.message("CHAN_Done").frame_id


def test_an_answer_time_too_short_for_the_machine_costs_only_the_outside_vehicle(tmp_path):
    """answer_timeout_s 1 ms: the outside ECU 3 is late in most steps, but the built-in ECUs
    ahead of it are waited for by the channel as always: vehicles 1 and 2 are the twin's."""
    scenario = _scenario(tmp_path, external={"nodes": ["ecu3"], "answer_timeout_s": 0.001})
    out = tmp_path / "run"
    up, _ = up_with_outside(scenario, out, _dut(scenario), timeout=60)
    assert up.returncode == 1 and "closed without its answers by step" in up.stderr  # the 10 % rule
    twin = tmp_path / "twin"
    subprocess.run([sys.executable, "-m", "ecusim.cli", "twin", str(_scenario(tmp_path, "plain")), "--out", str(twin),
                    "--no-figures"], check=True, capture_output=True, timeout=60, cwd=ROOT)

    def rows(folder, vehicles):
        t = np.genfromtxt(folder / "trajectory.csv", delimiter=",", names=True, dtype=None, encoding="ascii")
        return t[np.isin(t["vehicle"], vehicles)]

    ran = rows(out, [0, 1, 2])
    assert len(ran) >= 3 * 15 and (ran == rows(twin, [0, 1, 2])[:len(ran)]).all()


# ---- the plant reads what came in time before it declares the answer time over ------------------------

class _SlowBus:
    """A bus whose first wait oversleeps the answer time (a loaded machine) while every answer arrives."""

    def __init__(self, frames, oversleep):
        self.frames, self.oversleep, self.slept = list(frames), oversleep, False

    def recv(self, timeout):
        if timeout and not self.slept:
            self.slept = True
            time.sleep(self.oversleep)
        return self.frames.pop(0) if self.frames else None

    def send(self, msgs):
        pass


def test_answers_that_came_in_time_are_read_before_the_step_is_declared_late():
    sc = parse_scenario(_data(external=["ecu3"], duration=0.1), ROOT / "scenarios")
    st = _stepper(sc)
    frames = [_cmd(i, 0) for i in range(1, 10)] + [_status(i, 0) for i in range(1, 10)]
    frames.append(CODEC.encode("CHAN_Done", {"Step": 0, "Delivered": 17, "Dropped": 0}))
    drv = LockstepDriver(1.0, None, FaultPlan(sc), set(), lambda *a, **k: None, Outside((3,), False, 0.02))
    drv.drive(st, _SlowBus(frames, 0.05), lambda: None)
    assert st.done and st.late_answers == {} and not [e for e in st.events if e["event"] == "answer_late"]


# ---- a flood ------------------------------------------------------------------------------------------

def test_a_flood_of_duplicate_commands_is_counted_not_logged_frame_by_frame(caplog):
    sc = parse_scenario(_data(external=["ecu3"]), ROOT / "scenarios")
    st = _stepper(sc)
    for k in range(3):
        st.begin()
        for _ in range(500):
            st.handle(_cmd(3, k))
        _all_but(st, 3, k)
        st.handle(_status(3, k))
        assert st.complete
        st.finish()
    assert st.conflicts == 3 * 499
    assert len([e for e in st.events if e["event"] == "command_conflict"]) == 3  # one per step
    assert len([r for r in caplog.records if "a second ECU_AccelCmd_3" in r.getMessage()]) == 1


# ---- the wording of the late rule in real time ------------------------------------------------------

def test_the_late_rule_in_real_time_names_the_deadline_not_the_lockstep_answer_time(tmp_path):
    sc = parse_scenario(_data(external=["ecu3"], timing={"mode": "realtime", "speedup": 2}), ROOT / "scenarios")
    sup = Supervisor(sc, CODEC, tmp_path)
    sup.plant = SimpleNamespace(last={"summary": {"steps": 100, "timing": {"deadline_misses": 30},
                                                  "external": {"late": {"ecu3": 30}}}})
    with pytest.raises(RunFailed) as exc:
        sup._check_deadlines()
    assert "30 of 100 steps" in str(exc.value) and "50 ms" in str(exc.value) and "answer time" not in str(exc.value)


# ---- the 10 % rule ends a lockstep run when it is decided ------------------------------------------

def test_an_outside_node_late_for_more_than_a_tenth_of_the_steps_ends_the_run_then():
    """Late in every other step (never 10 in a row): the run fails once more than 10 % of its
    steps were late, not after waiting out the answer time of every remaining step (before: the
    run went on, and with the defaults ran into `up --timeout` without naming the device)."""
    sc = parse_scenario(_data(external=["ecu3"], duration=3.0), ROOT / "scenarios")  # 30 steps: at most 3 late
    st = _stepper(sc)
    drv = LockstepDriver(10.0, None, FaultPlan(sc), set(), lambda *a, **k: None, Outside((3,), False, 0.25))
    for k in range(6):
        st.begin()
        _all_but(st, 3, k)
        if k % 2:
            st.handle(_cmd(3, k))
            st.handle(_status(3, k))
        else:
            st.waive([3], False)
            drv._check_silence(st)
        st.finish()
    st.begin()
    _all_but(st, 3, 6)
    st.waive([3], False)
    with pytest.raises(StepTimeout, match=r"device under test ecu3: 4 of the run's 30 steps closed without its "
                                          r"answers by step 6 .*more than 10 %"):
        drv._check_silence(st)


# ---- an answer time longer than the step timeout (a device stepped in a debugger) -------------------

class _LateBus:
    """Every built-in answer at once; the outside ECU 3's after ``delay`` s (None: never)."""

    def __init__(self, k, delay):
        self.t0, self.delay, self.sent = time.monotonic(), delay, False
        self.frames = [_cmd(i, k) for i in range(1, 10) if i != 3] + [_status(i, k) for i in range(1, 10) if i != 3]
        self.frames.append(CODEC.encode("CHAN_Done", {"Step": k, "Delivered": 17, "Dropped": 0}))

    def recv(self, timeout):
        if self.frames:
            return self.frames.pop(0)
        if self.delay is not None and not self.sent and time.monotonic() - self.t0 >= self.delay:
            self.sent = True
            self.frames = [_cmd(3, 0), _status(3, 0)]
            return self.frames.pop(0)
        time.sleep(min(timeout or 0.0, 0.01))
        return None

    def send(self, msgs):
        pass


def test_an_answer_time_longer_than_the_step_timeout_is_waited_for():
    """answer_timeout_s may be up to 60 s, the plant's step timeout is 10 s: before, a device
    answering after 10 s ended the run with the step timeout ('step 0: no ECU_AccelCmd_3 ...
    within 10 s') although it was within its answer time."""
    sc = parse_scenario(_data(external={"nodes": ["ecu3"], "answer_timeout_s": 0.4}, duration=0.1),
                        ROOT / "scenarios")
    st = _stepper(sc)
    drv = LockstepDriver(0.2, None, FaultPlan(sc), set(), lambda *a, **k: None, Outside((3,), False, 0.4))
    drv.drive(st, _LateBus(0, 0.3), lambda: None)  # in time: after the step timeout, before the answer time
    assert st.done and st.late_answers == {} and st.record.A[0, 3] == 0.5
    st = _stepper(sc)
    with pytest.raises(StepTimeout, match="device under test ecu3: no answer to the last 1 steps"):
        drv.drive(st, _LateBus(0, None), lambda: None)  # never: its own rule, not the generic timeout


def test_of_two_outside_ecus_only_the_one_without_its_status_is_late():
    sc = parse_scenario(_data(external=["ecu3", "ecu5"]), ROOT / "scenarios")
    st = _stepper(sc)
    st.begin()
    for i in (1, 2, 4, 6, 7, 8, 9):
        st.handle(_cmd(i, 0))
        st.handle(_status(i, 0))
    st.handle(CODEC.encode("CHAN_Done", {"Step": 0, "Delivered": 17, "Dropped": 0}))
    bad = _cmd(3, 0)
    bad.data[0] ^= 0xFF
    st.handle(bad)
    st.handle(_status(3, 0))  # ECU 3 answered (its command failed E2E); ECU 5 sent nothing
    assert not st.complete
    st.waive([3, 5], False)
    assert st.complete and st.late_answers == {"ecu5": 1} and st.rejected_cmds == 1
    assert [e["node"] for e in st.events if e["event"] == "answer_late"] == ["ecu5"]


# ---- Ctrl-C and SIGTERM while the run waits for the device -------------------------------------------

@pytest.mark.parametrize("sig, status, words", [(signal.SIGINT, 130, "interrupted (Ctrl-C)"),
                                                 (signal.SIGTERM, 143, "terminated (SIGTERM)")])
def test_a_signal_while_waiting_for_the_device_ends_every_process_with_one_line(tmp_path, no_orphans, sig, status,
                                                                                 words):
    scenario = _scenario(tmp_path, external=["ecu3"])
    up = subprocess.Popen([sys.executable, "-m", "ecusim.cli", "up", str(scenario), "--out", str(tmp_path / "run"),
                           "--port", "0", "--no-figures", "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint, process_group=0)
    try:
        assert up.stdout is not None
        for line in up.stdout:
            if line.startswith("waiting up to"):
                break
        os.killpg(up.pid, sig)  # a terminal's Ctrl-C reaches the whole foreground group
        out, err = up.communicate(timeout=20)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    assert up.returncode == status
    assert err.strip().splitlines() == [f"ecu-sim up: run failed: {words}"]
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["complete"] is False and s["external"]["connected"] == []


def test_a_status_before_the_command_does_not_end_the_wait_for_it():
    """The refused-command rule needs the command frame itself: a device that sends its status
    first is still waited for (its command is applied, as before)."""
    sc = parse_scenario(_data(external=["ecu3"]), ROOT / "scenarios")
    st = _stepper(sc)
    st.begin()
    _all_but(st, 3)
    st.handle(_status(3, 0))
    assert not st.complete
    st.handle(_cmd(3, 0, u=-0.25))
    assert st.complete and st.u[2] == -0.25


def test_answers_in_another_order_still_equal_the_twin(tmp_path):
    scenario = _scenario(tmp_path, external={"nodes": ["ecu3"], "answer_timeout_s": 0.5})
    out = tmp_path / "run"
    up, _ = up_with_outside(scenario, out, _dut(scenario, "--mode", "status-first"), timeout=60)
    assert up.returncode == 0, up.stderr
    twin = tmp_path / "twin"
    subprocess.run([sys.executable, "-m", "ecusim.cli", "twin", str(_scenario(tmp_path, "plain")), "--out", str(twin),
                    "--no-figures"], check=True, capture_output=True, timeout=60, cwd=ROOT)
    assert (out / "trajectory.csv").read_bytes() == (twin / "trajectory.csv").read_bytes()
    s = json.loads((out / "summary.json").read_text())
    assert s["external"]["late_steps"] == 0 and s["stale_commands"] == 0


def test_in_real_time_a_refused_command_is_wrong_not_late(tmp_path):
    """Real time: a device whose commands fail their E2E check from step 20 on answered in time;
    its steps are crc_reject events (the command monitor takes over), not late steps, and the run
    completes (40 of 540 commands missing is under the 10 % rule)."""
    scenario = _scenario(tmp_path, duration=6.0, external=["ecu3"], timing={"mode": "realtime", "speedup": 2})
    out = tmp_path / "run"
    up, _ = up_with_outside(scenario, out, _dut(scenario, "--vehicle", "3", "--mode", "crc", "--from", "20"),
                            timeout=60)
    assert up.returncode == 0, up.stderr
    s = json.loads((out / "summary.json").read_text())
    rejects = _events(out, "crc_reject")
    assert len(rejects) >= 36 and {e["vehicle"] for e in rejects} == {3}  # (a step may miss its deadline)
    misses3 = {e["step"] for e in _events(out, "deadline_miss") if e["vehicle"] == 3}
    assert s["external"]["late"]["ecu3"] == len(misses3 - {e["step"] for e in rejects})
    assert s["external"]["late"]["ecu3"] <= 5
