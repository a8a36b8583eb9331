"""Outside nodes (devices under test) in `ecu-sim up`: the scenario's rules, the plant's answer
time, and whole runs with a node started from outside (here the project's own ECU and channel,
run by `ecu-sim node`, so the result must be the twin's byte for byte)."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import ngsim_data as _data
from conftest import ngsim_scenario as _scenario
from conftest import up_with_outside

from bus.codec import Codec
from bus.protocol import LEADER_MODE
from ecusim import external, params
from ecusim.clock import LockstepDriver, Outside, StepTimeout
from ecusim.faults import FaultPlan
from ecusim.scenario import ScenarioError, load_scenario, parse_scenario, with_overrides
from plant.node import PlantStepper

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "platoon.dbc"


def _refused(**changes) -> str:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_data(**changes), ROOT / "scenarios")
    return str(exc.value)


# ---- the scenario's rules -----------------------------------------------------------------------

def test_external_is_a_list_or_a_mapping():
    sc = parse_scenario(_data(external=["ecu3", "channel"]), ROOT / "scenarios")
    assert sc.external.nodes == ("ecu3", "channel")
    assert sc.external.answer_timeout_s == 1.0
    sc = parse_scenario(_data(external={"nodes": ["ecu9"], "answer_timeout_s": 0.25}), ROOT / "scenarios")
    assert sc.external.nodes == ("ecu9",) and sc.external.answer_timeout_s == 0.25
    assert external.vehicles(sc) == [9]


@pytest.mark.parametrize("nodes, words", [
    (["ecu10"], "ecu10 does not exist (followers: 9"),
    (["plant"], "'plant' is not a node an outside device can be"),
    (["ecu0"], "'ecu0' is not a node"),
    (["ecu2", "ecu2"], "ecu2 is named twice"),
])
def test_external_names_nodes_that_exist(nodes, words):
    assert words in _refused(external=nodes)


def test_external_is_refused_where_it_cannot_take_part():
    assert "lockstep on the CAN medium" in _refused(external=["ecu3"], bus={"medium": "can"})
    # a fault the outside node would have to carry out itself
    crash = {"kind": "ecu_crash", "vehicle": 3, "start": 5.0}
    assert "ecu_crash acts in ecu3, which is external" in _refused(external=["ecu3"], faults=[crash])
    drop = {"kind": "frame_drop", "message": "ECU_AccelCmd_3", "start": 5.0, "duration": 1.0}
    assert "frame_drop acts in ecu3" in _refused(external=["ecu3"], faults=[drop])
    link = {"kind": "link_down", "src": 1, "dst": 2, "start": 5.0, "duration": 1.0}
    assert "link_down acts in channel" in _refused(external=["channel"], faults=[link])
    # ... but the same faults on built-in nodes are fine, and so are the plant's
    parse_scenario(_data(external=["ecu4"], faults=[crash, drop, link]), ROOT / "scenarios")
    radar = {"kind": "radar_dropout", "vehicle": 3, "start": 5.0, "duration": 1.0}
    ego = {"kind": "frame_drop", "message": "PLANT_Ego_3", "start": 5.0, "duration": 1.0}  # the plant sends it
    leader = {"kind": "frame_corrupt", "message": "V2V_BSM_0", "start": 5.0, "duration": 1.0}
    parse_scenario(_data(external=["ecu3"], faults=[radar, ego, leader]), ROOT / "scenarios")


def test_a_fault_injected_into_an_outside_node_is_refused():
    sc = parse_scenario(_data(external=["ecu3"]), ROOT / "scenarios")
    plan = FaultPlan(sc)
    with pytest.raises(ScenarioError, match="ecu_hang acts in ecu3, which is external"):
        plan.add({"kind": "ecu_hang", "vehicle": 3, "duration": 1.0}, now=10)
    plan.add({"kind": "ecu_hang", "vehicle": 2, "duration": 1.0}, now=10)


def test_the_command_line_adds_outside_nodes_and_checks_them():
    sc = load_scenario(ROOT / "scenarios" / "ngsim.yaml")
    assert with_overrides(sc, external=["ecu3"]).external.nodes == ("ecu3",)
    with pytest.raises(ScenarioError, match="--external: .*ecu12 does not exist"):
        with_overrides(sc, external=["ecu12"])


def test_the_contract_is_the_built_in_nodes_frames():
    sc = load_scenario(ROOT / "scenarios" / "ngsim.yaml")
    codec = Codec.load(DBC)
    c = external.contract(sc, codec, "ecu3")
    # DESIGN section 3: ECU i takes SIM_Sync, its radar and ego frames and the V2V frames from i-1, i-2
    assert set(c.reads) == {"SIM_Sync", "PLANT_Radar_3", "PLANT_Ego_3", "V2V_Rx_2_3", "V2V_Rx_1_3"}
    assert c.sends == ("V2V_BSM_3", "ECU_AccelCmd_3", "ECU_Status_3")
    ch = external.contract(sc, codec, "channel")
    assert set(ch.reads) == {"SIM_Sync", *(f"V2V_BSM_{j}" for j in range(10))}
    # every link to the next two followers (17 for 9 followers: 2 per sender, 1 from vehicle 8) and CHAN_Done
    assert len(ch.sends) == 2 * 9 - 1 + 1 and ch.sends[-1] == "CHAN_Done"
    lines = external.announcement(sc.model_copy(update={"external": sc.external.model_copy(
        update={"nodes": ("ecu3",)})}), codec, "127.0.0.1", 4242, "vcan0")
    assert lines[0] == "device under test ecu3: connect to socketcand 127.0.0.1:4242 channel vcan0 (lockstep)"
    assert "ECU_AccelCmd_3 0x103" in lines[3]


def test_a_socket_of_this_process_is_not_outside():
    srv = socket.create_server(("127.0.0.1", 0))
    cli = socket.create_connection(srv.getsockname())
    conn, peer = srv.accept()
    try:
        hub = srv.getsockname()
        assert external.is_outside(peer, hub, [os.getpid()])[0] is False
        outside, who = external.is_outside(peer, hub, [1])
        assert outside is True and f"pid {os.getpid()}" in who
        cli.close()
        conn.close()
        time.sleep(0.05)
        assert external.is_outside(peer, hub, [os.getpid()])[0] is None  # gone (closed or in TIME_WAIT)
    finally:
        cli.close()
        conn.close()
        srv.close()


# ---- the plant's answer time ----------------------------------------------------------------------

def _stepper(sc):
    codec = Codec.load(DBC)
    return codec, PlantStepper(codec, params.plant_params(sc), None, params.timing(sc))


def _answers(codec, stepper, vehicles, k=0):
    for i in vehicles:
        stepper.handle(codec.encode(f"ECU_AccelCmd_{i}", {"AccelCmd": 0.5}, counter=k))
        stepper.handle(codec.encode(f"ECU_Status_{i}", {"Mode": 0, "Alpha": 1, "Beta": 1, "SpacingError": 0,
                                                        "RejectedFrames": 0, "Step": k, "RadarHold": 0,
                                                        "EgoHold": 0, "Transfer": 0, "Distrust": 0}, counter=k))


def test_a_step_closes_without_an_outside_node_once_its_answer_time_is_over():
    sc = parse_scenario(_data(external=["ecu3"]), ROOT / "scenarios")
    codec, st = _stepper(sc)
    st.begin()
    _answers(codec, st, [1, 2, 4, 5, 6, 7, 8, 9])
    st.handle(codec.encode("CHAN_Done", {"Step": 0, "Delivered": 17, "Dropped": 0}))
    assert not st.complete  # it waits for ECU 3
    st.waive([3], False)
    assert st.complete
    assert st.late_answers == {"ecu3": 1}
    late = [e for e in st.events if e["event"] == "answer_late"]
    assert late == [{"t": 0.0, "step": 0, "event": "answer_late", "node": "ecu3",
                     "missing": ["ECU_AccelCmd_3", "ECU_Status_3"]}]
    _answers(codec, st, [3])  # after its time: late, not applied, no status taken
    assert st.u[2] is None and st.late_cmds == 1 and st.record.M[0, 3] == LEADER_MODE
    st.finish()
    # the command monitor (docs/faults.md): a missing command first holds the last applied, 0 at step 0
    assert st.record.A[0, 3] == 0.0 and st.record.A[0, 1] == 0.5


def test_an_outside_node_that_answered_in_time_is_not_late():
    sc = parse_scenario(_data(external=["ecu3", "channel"]), ROOT / "scenarios")
    codec, st = _stepper(sc)
    st.begin()
    _answers(codec, st, range(1, 10))
    st.waive([3], True)  # the answer time passes with only CHAN_Done missing
    assert st.complete and st.late_answers == {"channel": 1}


def test_an_outside_node_silent_as_long_as_the_step_timeout_ends_the_run():
    sc = parse_scenario(_data(external=["ecu3"]), ROOT / "scenarios")
    codec, st = _stepper(sc)
    drv = LockstepDriver(1.0, None, FaultPlan(sc), set(), lambda *a, **k: None, Outside((3,), False, 0.25))
    for k in range(4):  # 1 s of step timeout / 0.25 s of answer time: the 4th late step in a row ends it
        st.begin()
        _answers(codec, st, [1, 2, 4, 5, 6, 7, 8, 9], k)
        st.handle(codec.encode("CHAN_Done", {"Step": k, "Delivered": 17, "Dropped": 0}))
        st.waive([3], False)
        if k < 3:
            drv._check_silence(st)
            st.finish()
    with pytest.raises(StepTimeout, match="device under test ecu3: no answer to the last 4 steps"):
        drv._check_silence(st)


# ---- whole runs -----------------------------------------------------------------------------------

def _node(scenario, *args):
    def start(host, port, channel):
        return [subprocess.Popen([sys.executable, "-m", "ecusim.cli", "node", a[0], str(scenario), *a[1:],
                                  "--host", host, "--port", str(port)], cwd=ROOT, stdout=subprocess.DEVNULL)
                for a in args]
    return start


def _twin_trajectory(tmp_path, **changes):
    out = tmp_path / "twin"
    proc = subprocess.run([sys.executable, "-m", "ecusim.cli", "twin", str(_scenario(tmp_path, "plain", **changes)),
                           "--out", str(out), "--no-figures"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return (out / "trajectory.csv").read_bytes()


def test_up_with_an_outside_ecu_and_channel_equals_the_twin(tmp_path):
    scenario = _scenario(tmp_path)
    out = tmp_path / "run"
    up, nodes = up_with_outside(scenario, out, _node(scenario, ["channel"], ["ecu", "--vehicle", "3"]),
                                "--external", "ecu3", "--external", "channel", timeout=60)
    assert up.returncode == 0, up.stderr
    assert [n.returncode for n in nodes] == [0, 0]  # they saw the end of the run and ended
    assert "waiting up to 60 s for 2 outside node(s)" in up.stdout
    assert "device under test ecu3: answered 200 of 200 steps in time; channel: answered 200 of 200" in up.stdout
    assert (out / "trajectory.csv").read_bytes() == _twin_trajectory(tmp_path)
    s = json.loads((out / "summary.json").read_text())
    assert s["external"]["nodes"] == ["ecu3", "channel"] and s["external"]["late_steps"] == 0
    assert len(s["external"]["connected"]) == 2 and all("pid" in c for c in s["external"]["connected"])
    assert "ecu3" not in s["run"]["processes"] and "channel" not in s["run"]["processes"]


def test_a_hung_outside_ecu_is_held_by_the_plant_and_the_run_goes_on(tmp_path):
    scenario = _scenario(tmp_path, external={"nodes": ["ecu3"], "answer_timeout_s": 0.1})
    out = tmp_path / "run"

    def hang(procs):  # once connected: let it run, stop it for a while, let it go on
        time.sleep(0.3)
        procs[0].send_signal(signal.SIGSTOP)
        time.sleep(0.8)
        procs[0].send_signal(signal.SIGCONT)

    up, _ = up_with_outside(scenario, out, _node(scenario, ["ecu", "--vehicle", "3"]), timeout=60, on_connected=hang)
    assert up.returncode == 0, up.stderr
    s = json.loads((out / "summary.json").read_text())
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    late = [e["step"] for e in events if e.get("event") == "answer_late"]
    # 0.8 s stopped at 0.1 s a step: about 8 steps late (a little more or less with the machine's noise)
    assert 4 <= len(late) <= 20 and s["external"]["late"] == {"ecu3": len(late)}
    assert f"ecu3: answered {200 - len(late)} of 200 steps in time" in up.stdout
    # the command monitor (docs/faults.md): vehicle 3's last applied acceleration held for hold_s,
    # then a ramp toward -decel at the plant's jerk limit
    fs = parse_scenario(_data(), ROOT / "scenarios").failsafe.plant
    hold, du = round(fs.hold_s / 0.1), fs.jerk * 0.1
    traj = np.genfromtxt(out / "trajectory.csv", delimiter=",", names=True, dtype=None, encoding="ascii")
    a3 = traj["a"][traj["vehicle"] == 3]
    first, before = late[0], a3[late[0] - 1]
    assert late[:hold + 1] == list(range(first, first + hold + 1))
    assert [a3[k] for k in late[:hold]] == [before] * hold
    assert a3[first + hold] == pytest.approx(max(before - du, -fs.decel), abs=1e-9)
    assert s["collisions"] == 0


def test_an_outside_node_that_never_connects_is_one_line(tmp_path):
    scenario = _scenario(tmp_path, external={"nodes": ["ecu3"], "connect_timeout_s": 0.5})
    proc = subprocess.run([sys.executable, "-m", "ecusim.cli", "up", str(scenario), "--out", str(tmp_path / "run"),
                           "--port", "0", "--no-figures", "--quiet"], capture_output=True, text=True, timeout=30,
                          cwd=ROOT)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith(
        "ecu-sim up: run failed: external: 1 of 1 outside node(s) (ecu3) did not open vcan0 in rawmode on 127.0.0.1:")
    assert "within 0.5 s" in proc.stderr and "Traceback" not in proc.stderr
    assert "device under test ecu3: connect to socketcand 127.0.0.1:" in proc.stdout
