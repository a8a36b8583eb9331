"""The fault suite: every fault kind over the real processes and bus, through the pytest API.

Each test starts a short NGSIM run (6 followers, perfect channel, so every mode is decided
by the faults alone) in lockstep with the ``ecu_sim`` fixture, injects or schedules one
fault at t = 10 s (step 100) and checks the reaction the rules predict:

* the paper's switching (section III, eqs. 14-15): at step k ECU i uses the V2V frames of
  step k-1; alpha = a valid, fresh frame from i-1, beta = from i-2; CACC1 (1, 1),
  CACC2 (1, 0), CACC3 (0, 1), ACC (0, 0); follower 1 has no i-2 (CACC2 or ACC);
* the fail-safe rules of docs/faults.md: the plant holds a missing command for
  hold_s = 0.3 s (3 steps), then ramps by jerk*T = 0.25 m/s^2 per step to -2 m/s^2;
  an ECU dead-reckons a lost radar for 0.5 s (5 steps), then goes to FAULT; an ECU whose
  commands were not applied ramps from the applied acceleration by at most 0.25 m/s^2
  per step.

The controller's standstill distance is 7 m (a 2 m gap at standstill; the paper's 5 m
equals the vehicle length).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ecusim.scenario import ScenarioError

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"
K0 = 100  # the fault step (t = 10 s)
DU = 0.25  # max_jerk * T = plant jerk * T, m/s^2 per step
BASE = dict(duration=14.0, platoon={"followers": 6}, channel={"loss": {"model": "perfect"}, "outages": []},
            controller={"L": 7.0})


@pytest.fixture(autouse=True)
def _no_orphans(no_orphans):
    """No process of a run outlives its test (the ecu_sim fixture stops every run)."""


def run(ecu_sim, *faults, engine="lockstep", **kw):
    """A lockstep run of the base scenario with the given faults, to its end."""
    return ecu_sim(NGSIM, engine=engine, faults=list(faults), **{**BASE, **kw}).finish()


def healthy(out, vehicles, k_from, k_to):
    """Modes of the fault-free, perfect-channel platoon: follower 1 CACC2, the others CACC1."""
    for i in vehicles:
        want = "CACC2" if i == 1 else "CACC1"
        got = out.modes(i, k_from * 0.1, k_to * 0.1)
        assert got == [want] * len(got), (i, got)


def by_step(frames):
    """(step, frame) pairs: a frame belongs to the last SIM_Sync before it."""
    k, out = None, []
    for f in frames:
        if f.name == "SIM_Sync":
            k = f.signals["Step"]
        out.append((k, f))
    return out


def continuous(a, k_from, k_to, bound=DU + 1e-9):
    """The applied acceleration never changes by more than ``bound`` per step in [k_from, k_to)."""
    jumps = np.abs(np.diff(a[k_from - 1:k_to]))
    assert jumps.max() <= bound, f"jump {jumps.max():.3f} m/s^2 at step {k_from + int(jumps.argmax())}"


def plant_fallback(a, k0, k_end):
    """The plant's rule for a command missing over [k0, k_end): hold a[k0-1] for 3 steps, then
    -0.25 m/s^2 per step down to -2 m/s^2 (hand-computed sequence)."""
    held = a[k0 - 1]
    want = []
    for m in range(1, k_end - k0 + 1):
        if m <= 3:
            want.append(held)
        else:
            prev = want[-1]
            want.append(prev - DU if prev - DU > -2.0 else -2.0)
    return np.array(want)


# ---- V2V -------------------------------------------------------------------------------


def test_link_down_switches_the_receiver_to_cacc3_for_the_outage(ecu_sim):
    out = run(ecu_sim, {"kind": "link_down", "src": 2, "dst": 3, "at_step": K0, "steps": 10})
    # link 2 -> 3 lost for the BSMs of steps 100..109: ECU 3 has beta (from 1) but not alpha
    assert out.modes(3, 10.1, 11.0) == ["CACC3"] * 10
    assert out.mode(3, at=10.0) == "CACC1" and out.mode(3, at=11.1) == "CACC1"
    healthy(out, [1, 2, 4, 5, 6], 1, 139)
    assert [e["step"] for e in out.events("fault_start")] == [K0]
    assert [e["step"] for e in out.events("fault_end")] == [K0 + 10]
    sim_fault = [f.signals for f in out.frames("SIM_Fault")]
    assert [(s["Kind"], s["Phase"], s["Step"]) for s in sim_fault] == [(1, 1, 100), (1, 2, 110)]


def test_v2v_blackout_drops_every_follower_to_acc(ecu_sim):
    out = run(ecu_sim, {"kind": "v2v_blackout", "at_step": K0, "steps": 5})
    for i in range(1, 7):
        assert out.modes(i, 10.1, 10.5) == ["ACC"] * 5, i
    healthy(out, range(1, 7), 106, 139)
    assert not out.collisions()


def test_burst_loss_modes_follow_the_delivered_links_step_by_step(ecu_sim):
    out = run(ecu_sim, {"kind": "burst_loss", "p_good_to_bad": 0.3, "p_bad_to_good": 0.3, "at_step": K0, "steps": 30})
    # the deliveries as the plant saw them on the bus (V2V_Rx frames per step)
    rx = {}
    for k, f in by_step(out.frames()):
        if f.name and f.name.startswith("V2V_Rx_"):
            src, dst = map(int, f.name.split("_")[2:])
            rx.setdefault(k, set()).add((src, dst))
    lost = [(k, i) for k in range(K0, K0 + 30) for i in range(1, 7) if (i - 1, i) not in rx.get(k, set())]
    assert lost, "a 30-step Gilbert-Elliott episode with p_gb = 0.3 loses links"
    assert all(len(rx.get(k, ())) == 11 for k in range(1, K0)) and all(len(rx.get(k, ())) == 11 for k in range(K0 + 30, 139))
    names = {(1, 1): "CACC1", (1, 0): "CACC2", (0, 1): "CACC3", (0, 0): "ACC"}
    for k in range(K0, K0 + 31):
        for i in range(1, 7):
            alpha = int((i - 1, i) in rx.get(k - 1, ()))
            beta = int(i >= 2 and (i - 2, i) in rx.get(k - 1, ()))
            assert out.mode(i, at=k * 0.1) == names[(alpha, beta)], (k, i)


# ---- ECU processes ---------------------------------------------------------------------


def test_ecu_crash_kills_the_process_and_the_followers_switch_within_one_step(ecu_sim):
    r = ecu_sim(NGSIM, **BASE)
    r.step_to(10.0)
    pid = r._sup.nodes["ecu4"].proc.pid
    r.inject("ecu_crash", vehicle=4)
    assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
    out = r.finish()
    # BSM_4 of step 100 never comes: at step 101 ECU 5 has beta (from 3) only, ECU 6 alpha only
    assert out.mode(5, at=10.0) == "CACC1" and out.mode(5, at=10.1) == "CACC3"
    assert out.mode(6, at=10.1) == "CACC2"
    assert set(out.modes(4, 10.0)) == {"NONE"}  # no status from a dead ECU
    assert set(out.modes(5, 10.1)) == {"CACC3"} and set(out.modes(6, 10.1)) == {"CACC2"}
    a4 = out.trajectory(4)["a"]
    np.testing.assert_allclose(a4[K0:K0 + 20], plant_fallback(a4, K0, K0 + 20), atol=1e-12)
    assert [e["step"] for e in out.events("command_missing", vehicle=4)] == [K0]
    assert [e["step"] for e in out.events("fallback_decel", vehicle=4)] == [K0 + 3]
    kill = out.events("process_kill")
    assert len(kill) == 1 and kill[0]["node"] == "ecu4" and kill[0]["pid"] == pid
    assert not out.collisions()
    # the plant's command monitor reports vehicle 4 on the bus: HOLD 3 steps, then DECEL
    mon = [f.signals for f in out.frames("PLANT_CmdMonitor") if f.signals["Vehicle"] == 4]
    assert [m["State"] for m in mon[:5]] == [1, 1, 1, 2, 2] and mon[0]["Step"] == K0


def test_ecu_hang_stops_and_continues_the_process_and_the_command_resumes_without_a_jump(ecu_sim):
    r = ecu_sim(NGSIM, **BASE)
    r.step_to(10.0)
    pid = r._sup.nodes["ecu4"].proc.pid
    r.inject("ecu_hang", vehicle=4, steps=10)
    r.step_to(10.5)
    state = [line for line in Path(f"/proc/{pid}/status").read_text().splitlines() if line.startswith("State:")]
    assert "T" in state[0].split()[1]  # really stopped (SIGSTOP)
    out = r.finish()
    assert set(out.modes(4, 10.0, 10.9)) == {"NONE"}
    # the same process answers again at step 110; it read the V2V of step 109 with its backlog
    assert out.mode(4, at=11.0) == "CACC1"
    assert out.modes(5, 10.1, 11.0) == ["CACC3"] * 10
    a4 = out.trajectory(4)["a"]
    np.testing.assert_allclose(a4[K0:K0 + 10], plant_fallback(a4, K0, K0 + 10), atol=1e-12)
    continuous(a4, K0, 139)
    life = [e for e in out.events() if e.get("node") == "ecu4" and e["event"].startswith("process_")]
    assert [e["event"] for e in life] == ["process_start", "process_stop", "process_continue", "process_exit"]
    assert life[-1]["exitcode"] == 0 and {e["pid"] for e in life} == {pid}  # one process, ended normally
    assert out.events("transfer_on", vehicle=4)[0]["step"] == K0 + 10


def test_a_resumed_ecu_answers_nothing_it_slept_through_and_sees_faults_injected_at_resume(ecu_sim):
    """ECU 3 stopped for 15 s (150 steps of frames queue up), its commands corrupted over the last
    5 steps of the hang, and a frame_drop of its command injected at the step it resumes: its
    late answers never reach the plant (no crc_reject, no stale command), the injected fault acts
    at once, and the run equals the twin."""
    faults = [{"kind": "ecu_hang", "vehicle": 3, "at_step": 20, "steps": 150},
              {"kind": "frame_corrupt", "message": "ECU_AccelCmd_3", "at_step": 165, "steps": 5}]
    outs = []
    for engine in ("lockstep", "twin"):
        r = ecu_sim(NGSIM, engine=engine, faults=faults, **{**BASE, "duration": 20.0})
        r.step_to(step=170)
        time.sleep(0.3 if engine == "lockstep" else 0.0)  # time for a resumed ECU to answer, if it would
        r.inject("frame_drop", message="ECU_AccelCmd_3", steps=3)
        outs.append(r.finish())
    bus, twin = outs
    assert not bus.events("crc_reject") and bus.summary["stale_commands"] == 0
    assert [e["step"] for e in bus.events("command_restored", vehicle=3)] == [173]
    np.testing.assert_array_equal(bus.a, twin.a)
    np.testing.assert_array_equal(bus.mode_codes, twin.mode_codes)


def test_overlapping_process_faults_are_refused_in_one_line(ecu_sim):
    r = ecu_sim(NGSIM, faults=[{"kind": "ecu_hang", "vehicle": 2, "at_step": 50, "steps": 30}], **BASE)
    r.step_to(6.0)
    with pytest.raises(ScenarioError) as exc:
        r.inject("ecu_crash", vehicle=2)
    assert str(exc.value) == "fault: faults.1: overlaps faults.0 on ecu2 (steps 50..80); one process fault at a time"
    out = r.finish()  # the run goes on without it
    assert [e["kind"] for e in out.events("fault_start")] == ["ecu_hang"]


def test_ecu_restart_rejoins_from_the_bus_in_acc_and_ramps_from_the_applied_command(ecu_sim):
    out = run(ecu_sim, {"kind": "ecu_restart", "vehicle": 4, "at_step": K0, "steps": 10})
    restart = out.events("process_restart")
    kill = out.events("process_kill")
    assert len(restart) == len(kill) == 1 and restart[0]["pid"] != kill[0]["pid"] and restart[0]["step"] == K0 + 10
    # the new process has received no V2V yet at its first step: ACC, then CACC1
    assert out.mode(4, at=10.9) == "NONE" and out.mode(4, at=11.0) == "ACC" and out.mode(4, at=11.1) == "CACC1"
    a4 = out.trajectory(4)["a"]
    continuous(a4, K0, 139)
    # meanwhile the plant held, then braked vehicle 4
    np.testing.assert_allclose(a4[K0:K0 + 10], plant_fallback(a4, K0, K0 + 10), atol=1e-12)
    assert out.events("transfer_on", vehicle=4)[0]["step"] == K0 + 10
    assert not out.collisions()


# ---- bus and frames --------------------------------------------------------------------


def test_frame_corrupt_on_a_command_every_corrupted_frame_is_rejected_and_counted(ecu_sim):
    out = run(ecu_sim, {"kind": "frame_corrupt", "message": "ECU_AccelCmd_3", "at_step": K0, "steps": 10})
    frames = by_step([f for f in out.frames() if f.name in ("SIM_Sync", "ECU_AccelCmd_3")])
    bad = [k for k, f in frames if f.name == "ECU_AccelCmd_3" and not f.e2e_ok]
    good = [k for k, f in frames if f.name == "ECU_AccelCmd_3" and f.e2e_ok]
    assert bad == list(range(K0, K0 + 10))  # every corrupted frame is on the bus, and fails E2E
    assert len(good) == 140 - 10
    assert out.summary["rejected_commands"] == 10
    assert [e["step"] for e in out.events("crc_reject", vehicle=3)] == bad
    a3 = out.trajectory(3)["a"]
    np.testing.assert_allclose(a3[K0:K0 + 10], plant_fallback(a3, K0, K0 + 10), atol=1e-12)
    mon = [f.signals for f in out.frames("PLANT_CmdMonitor") if f.signals["Vehicle"] == 3 and f.signals["Step"] < K0 + 10]
    assert [m["RejectedCmds"] for m in mon] == [1] * 10
    continuous(a3, K0, 139)


def test_frame_corrupt_on_a_bsm_is_caught_by_the_receivers(ecu_sim):
    out = run(ecu_sim, {"kind": "frame_corrupt", "message": "V2V_BSM_2", "at_step": K0, "steps": 5})
    # the channel forwards the corrupted BSMs; ECU 3 (hop 1) and ECU 4 (hop 2) reject them
    assert out.modes(3, 10.1, 10.5) == ["CACC3"] * 5 and out.modes(4, 10.1, 10.5) == ["CACC2"] * 5
    healthy(out, [1, 2, 5, 6], 1, 139)
    status3 = [(k, f.signals["RejectedFrames"]) for k, f in by_step(
        [f for f in out.frames() if f.name in ("SIM_Sync", "ECU_Status_3")]) if f.name == "ECU_Status_3"]
    assert [n for k, n in status3 if K0 + 1 <= k <= K0 + 5] == [1] * 5
    assert all(n == 0 for k, n in status3 if k <= K0 or k > K0 + 5)
    rejected = sorted((e["step"], e["vehicle"], e["frames"]) for e in out.events("v2v_rejected"))
    assert rejected == [(k, i, 1) for k in range(K0 + 1, K0 + 6) for i in (3, 4)]


def test_frame_drop_of_a_command_takes_it_off_the_bus(ecu_sim):
    out = run(ecu_sim, {"kind": "frame_drop", "message": "ECU_AccelCmd_2", "at_step": K0, "steps": 5})
    steps = [k for k, f in by_step([f for f in out.frames() if f.name in ("SIM_Sync", "ECU_AccelCmd_2")])
             if f.name == "ECU_AccelCmd_2"]
    assert steps == [k for k in range(140) if not K0 <= k < K0 + 5]
    a2 = out.trajectory(2)["a"]
    np.testing.assert_allclose(a2[K0:K0 + 5], plant_fallback(a2, K0, K0 + 5), atol=1e-12)
    assert [e["step"] for e in out.events("command_restored", vehicle=2)] == [K0 + 5]
    continuous(a2, K0, 139)
    healthy(out, range(1, 7), 1, 139)  # V2V is untouched


def test_babbling_node_floods_the_bus_and_the_platoon_does_not_notice(ecu_sim):
    out = run(ecu_sim, {"kind": "babbling_node", "frame_id": 0, "rate_hz": 4000, "at_step": K0, "steps": 20})
    twin = run(ecu_sim, engine="twin")  # the same run without the babbler
    frames = by_step(out.frames())
    babble = [k for k, f in frames if f.frame_id == 0]
    assert len(babble) > 20, len(babble)
    assert min(babble) >= K0 - 1 and max(babble) <= K0 + 20  # between the supervisor's start and stop
    # acceptance filters keep the flood out of every node: the run equals the fault-free twin
    np.testing.assert_array_equal(out.x, twin.x)
    np.testing.assert_array_equal(out.mode_codes, twin.mode_codes)
    ev = out.events("babbler_stop")
    assert len(ev) == 1 and ev[0]["frames"] >= len(babble)


def test_node_bus_off_of_an_ecu_cuts_and_restores_its_connection(ecu_sim):
    r = ecu_sim(NGSIM, **BASE)
    r.step_to(10.0)
    pid = r._sup.nodes["ecu4"].proc.pid
    r.inject("node_bus_off", node="ecu4", steps=10)
    out = r.finish()
    assert r._sup.nodes["ecu4"].proc.pid == pid  # the process lived on
    assert [e["event"] for e in out.events() if e["event"] in ("bus_off", "bus_on")] == ["bus_off", "bus_on"]
    assert set(out.modes(4, 10.0, 10.9)) == {"NONE"}
    assert out.modes(5, 10.1, 11.0) == ["CACC3"] * 10
    # back on the bus at step 110 it has missed the V2V of step 109: ACC, then CACC1
    assert out.mode(4, at=11.0) == "ACC" and out.mode(4, at=11.1) == "CACC1"
    continuous(out.trajectory(4)["a"], K0, 139)
    ecu4_frames = [k for k, f in by_step(out.frames()) if f.name == "ECU_Status_4"]
    assert not any(K0 <= k < K0 + 10 for k in ecu4_frames)


def test_node_bus_off_of_the_channel_leaves_every_follower_without_v2v(ecu_sim):
    out = run(ecu_sim, {"kind": "node_bus_off", "node": "channel", "at_step": K0, "steps": 5})
    for i in range(1, 7):
        assert out.modes(i, 10.1, 10.5) == ["ACC"] * 5, i
    healthy(out, range(1, 7), 106, 139)
    done = [f.signals["Step"] for f in out.frames("CHAN_Done")]
    assert done == [k for k in range(140) if not K0 <= k < K0 + 5]


# ---- sensors ---------------------------------------------------------------------------


def test_lost_ego_frames_brake_the_vehicle_to_standstill_not_beyond(ecu_sim):
    """PLANT_Ego_3 dropped for 8 s: 5 steps of dead reckoning, then FAULT braking at 2 m/s^2,
    which stops at the speed the ECU estimates from its own commands."""
    out = run(ecu_sim, {"kind": "frame_drop", "message": "PLANT_Ego_3", "at_step": K0, "steps": 80}, duration=20.0)
    assert out.modes(3, 10.0, 10.4) == ["CACC1"] * 5 and set(out.modes(3, 10.5, 17.9)) == {"FAULT"}
    assert [e["step"] for e in out.events("ego_hold_on", vehicle=3)] == [K0]
    v3 = out.trajectory(3)["v"]
    assert v3[K0] > 8.0 and v3[K0 + 75] == pytest.approx(0.0, abs=0.01)  # stopped
    assert v3.min() >= -0.001  # and did not reverse
    assert not out.collisions()



def test_radar_dropout_within_the_timeout_is_dead_reckoned(ecu_sim):
    out = run(ecu_sim, {"kind": "radar_dropout", "vehicle": 3, "at_step": K0, "steps": 3})
    valid = [f.signals["Valid"] for f in out.frames("PLANT_Radar_3")]
    assert valid == [1] * K0 + [0] * 3 + [1] * 37
    healthy(out, range(1, 7), 1, 139)  # no mode change: the V2V links are fine
    on, off = out.events("radar_hold_on", vehicle=3), out.events("radar_hold_off", vehicle=3)
    assert [e["step"] for e in on] == [K0] and [e["step"] for e in off] == [K0 + 3]
    assert not out.events("mode_switch", vehicle=3, to="FAULT")


def test_radar_dropout_beyond_the_timeout_goes_to_fault_and_brakes(ecu_sim):
    out = run(ecu_sim, {"kind": "radar_dropout", "vehicle": 3, "at_step": K0, "steps": 10})
    # 5 steps of dead reckoning (age 1..5), FAULT at age 6..10, the controller again at step 110
    assert out.modes(3, 10.0, 10.4) == ["CACC1"] * 5
    assert out.modes(3, 10.5, 10.9) == ["FAULT"] * 5
    assert out.mode(3, at=11.0) == "CACC1"
    a3 = out.trajectory(3)["a"]
    # FAULT ramps from the applied acceleration toward -2 m/s^2 by 0.25 per step
    for k in range(K0 + 5, K0 + 10):
        assert a3[k] == pytest.approx(max(a3[k - 1] - DU, -2.0), abs=1e-9), k
    continuous(a3, K0, 139)
    assert out.events("transfer_on", vehicle=3)[0]["step"] == K0 + 10
    assert not out.collisions()


def test_radar_noise_perturbs_the_measured_range_by_sigma(ecu_sim):
    out = run(ecu_sim, {"kind": "radar_noise", "vehicle": 5, "sigma_range": 0.5, "sigma_rate": 0.1,
                        "at_step": 20, "steps": 100})
    rng = np.array([f.signals["Range"] for f in out.frames("PLANT_Radar_5")])
    true_gap = out.x[:, 4] - out.x[:, 5] - 5.0
    resid = rng - true_gap
    assert np.abs(resid[:20]).max() <= 0.0051 and np.abs(resid[120:]).max() <= 0.0051  # bus quantisation only
    noisy = resid[20:120]
    # 100 samples of N(0, 0.5): std within 0.5 +- 0.12 and mean within +-0.15 (about 3 standard errors)
    assert 0.38 < noisy.std() < 0.62 and abs(noisy.mean()) < 0.15


# ---- real time -------------------------------------------------------------------------


def realtime_up(tmp_path, duration, faults):
    """`ecu-sim up` of a real-time (speedup 1) run of 3 followers with ``faults``; its run folder."""
    import yaml

    data = yaml.safe_load(NGSIM.read_text())
    data.update(duration=duration, platoon={"followers": 3}, channel={"loss": {"model": "perfect"}},
                controller={"L": 7.0}, timing={"mode": "realtime", "speedup": 1.0}, faults=faults,
                leader={"profile": str(ROOT / "scenarios/data/ngsim_i80_leader.csv")}, dbc=str(ROOT / "dbc/platoon.dbc"))
    sc = tmp_path / "rt.yaml"
    sc.write_text(yaml.safe_dump(data))
    p = subprocess.run([sys.executable, "-m", "ecusim.cli", "up", str(sc), "--out", str(tmp_path / "up"), "--port", "0",
                        "--no-figures", "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return tmp_path / "up"


def test_v2v_delay_beyond_the_freshness_window_drops_followers_to_acc(tmp_path):
    """Real time (speedup 1): BSMs forwarded 0.35 s late carry the counter of step k-4 or older
    when SIM_Sync(k) comes, so every follower is in ACC; 0.04 s late they still make it."""
    folder = realtime_up(tmp_path, 5.0, [{"kind": "v2v_delay", "delay": 0.35, "start": 1.0, "duration": 1.5},
                                         {"kind": "v2v_delay", "delay": 0.04, "start": 3.0, "duration": 1.5}])
    rows = (folder / "trajectory.csv").read_text().splitlines()[1:]
    mode = {(round(float(r.split(",")[0]), 1), int(r.split(",")[1])): r.split(",")[6] for r in rows}
    for i in (1, 2, 3):
        # inside the 0.35 s window (after the last on-time frames are used up): ACC
        assert {mode[(k / 10, i)] for k in range(16, 25)} == {"ACC"}, i
        # before, after, and during the 0.04 s window: the healthy modes
        want = "CACC2" if i == 1 else "CACC1"
        assert {mode[(k / 10, i)] for k in list(range(3, 10)) + list(range(31, 45))} == {want}, i
    ev = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    assert [e["kind"] for e in ev if e["event"] == "fault_start"] == ["v2v_delay", "v2v_delay"]


# ---- the twin is the same run ----------------------------------------------------------


def test_lockstep_with_faults_equals_the_twin(ecu_sim):
    faults = [
        {"kind": "ecu_crash", "vehicle": 6, "at_step": 120},
        {"kind": "ecu_hang", "vehicle": 2, "at_step": 30, "steps": 8},
        {"kind": "ecu_restart", "vehicle": 3, "at_step": 60, "steps": 7},
        {"kind": "link_down", "src": 3, "dst": 5, "at_step": 40, "steps": 20},
        {"kind": "burst_loss", "at_step": 80, "steps": 25},
        {"kind": "frame_corrupt", "message": "V2V_BSM_1", "at_step": 50, "steps": 4},
        {"kind": "frame_drop", "message": "PLANT_Ego_4", "at_step": 90, "steps": 8},
        {"kind": "node_bus_off", "node": "ecu5", "at_step": 70, "steps": 6},
        {"kind": "radar_noise", "vehicle": 2, "at_step": 100, "steps": 30},
        {"kind": "radar_dropout", "vehicle": 4, "at_step": 20, "steps": 7},
    ]
    kw = dict(BASE, channel={"loss": {"model": "distance", "range_m": 40.0, "m": 3, "interference": 0.01,
                                      "interference_range_m": 100.0}})
    bus = run(ecu_sim, *faults, **kw)
    twin = run(ecu_sim, *faults, engine="twin", **kw)
    for name in ("x", "v", "a", "mode_codes", "alpha", "beta"):
        np.testing.assert_array_equal(getattr(bus, name), getattr(twin, name), err_msg=name)
    sim_events = {"mode_switch", "fault_start", "fault_end", "command_missing", "fallback_decel", "command_restored",
                  "crc_reject", "v2v_rejected",
                  "radar_hold_on", "radar_hold_off", "ego_hold_on", "ego_hold_off", "transfer_on", "transfer_off"}
    key = (lambda e: json.dumps(e, sort_keys=True))
    assert sorted(map(key, (e for e in bus.events() if e["event"] in sim_events))) == \
        sorted(map(key, (e for e in twin.events() if e["event"] in sim_events)))


def test_process_faults_act_on_the_wall_clock_in_real_time(tmp_path):
    """Real time: the supervisor acts half a period before the fault's step on the plant's clock."""
    folder = realtime_up(tmp_path, 3.0, [{"kind": "ecu_crash", "vehicle": 2, "start": 1.0},
                                         {"kind": "ecu_hang", "vehicle": 3, "start": 1.0, "duration": 1.0}])
    ev = [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()]
    kinds = [(e["event"], e.get("node")) for e in ev if e["event"].startswith("process_") and e.get("node") != "plant"]
    assert ("process_kill", "ecu2") in kinds and ("process_stop", "ecu3") in kinds and ("process_continue", "ecu3") in kinds
    # the first command that is missing is that of step 10 (or the next, if the kill was late)
    first = {e["vehicle"]: e["step"] for e in ev if e["event"] == "command_missing"}
    assert 10 <= first[2] <= 11 and 10 <= first[3] <= 11
    restored = [e for e in ev if e["event"] == "command_restored"]
    # SIGCONT at step 19.5 with the resume step 20: it answers from step 20 on (21 if it is late)
    assert [e["vehicle"] for e in restored] == [3] and 20 <= restored[0]["step"] <= 21
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["collisions"] == 0 and summary["run"]["status"] == 0
