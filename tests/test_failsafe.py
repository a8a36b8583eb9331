"""Fail-safe rules of the ECU application (ecu.logic) and the plant's command monitor (plant.fallback).

Expected values are hand-computed from the rules in the module docstrings (docs: ecu/logic.py,
plant/fallback.py).  Parameters: ControllerParams() defaults (T = 0.1 s, h_d = 1 s, L = 5 m,
vehicle_length = 5 m, Table 1 w: CACC1/CACC2 0.8, CACC3 0.9, ACC 1.45, exact discretisation)
and FailSafeParams(sensor_timeout_s=0.5, decel=2.0, max_jerk=2.5), so:

* timeout = round(0.5 / 0.1) = 5 steps of dead reckoning, the 6th missing step is FAULT;
* the largest command change per step in FAULT and in a transfer is 2.5 * 0.1 = 0.25 m/s^2;
* with vehicle_length = L the spacing error is e = gap - h_d v, and the exact-discretisation
  command is u = (w^2 e + w range_rate + u_ff) / (1 + w h_d).  For ACC (no V2V):
  w^2 = 2.1025, 1 + w = 2.45.
"""

import pytest

from ecu.controller import Controller, ControllerParams, Mode
from ecu.logic import EGO_HOLD, FAULT, RADAR_HOLD, TRANSFER, EcuLogic, FailSafeParams, ramp
from plant.fallback import DECEL, HOLD, OK, CommandMonitor, MonitorParams

P = ControllerParams()
FS = FailSafeParams(sensor_timeout_s=0.5, decel=2.0, max_jerk=2.5)
T = 0.1
DU = 0.25  # max_jerk * T
W2_ACC, DEN_ACC = 1.45 ** 2, 1.0 + 1.45  # 2.1025, 2.45


def acc_u(e, rate=0.0):
    """The ACC command for spacing error e and range rate (no V2V, so u_ff = 0)."""
    return (W2_ACC * e + 1.45 * rate) / DEN_ACC


def logic(vehicle=1):
    return EcuLogic(P, FS, vehicle)


# ----------------------------------------------------------------------------------- basics


def test_constants():
    assert FAULT == 7
    assert {RADAR_HOLD, EGO_HOLD, TRANSFER} == {1, 2, 4}  # distinct bits of the status byte


def test_ramp():
    assert ramp(0.0, 1.0, 0.25) == 0.25
    assert ramp(0.0, -1.0, 0.25) == -0.25
    assert ramp(0.9, 1.0, 0.25) == 1.0  # within the bound: lands on the target
    assert ramp(1.25, 1.0, 0.25) == 1.0  # exactly the bound
    assert ramp(-2.0, -2.0, 0.25) == -2.0


# ------------------------------------------------------------------------ fault-free = bare controller


def test_first_step_hand_computed_cacc1():
    # vehicle 2, both predecessors heard: CACC1, w = 0.8.
    # u_ff1 = 0.1 * 0.3 = 0.03, u_ff2 = 0.1 * 0.2 = 0.02; e = 20 - 18 = 2; range rate 0.5
    # u = (0.64 * 2 + 0.8 * 0.5 + 0.05) / 1.8 = 1.73 / 1.8
    out = logic(2).step(0, (20.0, 0.5, 1), (123.0, 18.0, 0.0), 0.3, 0.2)
    assert out.u == pytest.approx(1.73 / 1.8, abs=1e-12)
    assert out.mode == int(Mode.CACC1) == 0
    assert (out.alpha, out.beta) == (1, 1)
    assert out.e == pytest.approx(2.0, abs=1e-12)
    assert out.flags == 0
    assert out.position == 123.0
    # at k = 0 the applied 0.0 differing from the command is no reason for a transfer


def _inputs(n):
    """A deterministic, varied input sequence (gap jumps, V2V links coming and going)."""
    seq = []
    for k in range(n):
        gap = 15.0 + 3.0 * ((k * 7) % 5) - 0.5 * (k % 3)  # jumps of several metres between steps
        rate = 0.4 * ((k % 4) - 1.5)
        v = 12.0 + 0.05 * k
        a1 = None if k % 5 == 3 else 0.2 * ((k % 6) - 2)
        a2 = None if k % 7 in (2, 3) else -0.1 * (k % 4)
        seq.append((gap, rate, v, a1, a2))
    return seq


@pytest.mark.parametrize("vehicle", [1, 2, 3])
def test_fault_free_run_equals_bare_controller(vehicle):
    # applied (3rd ego element) is what was sent the step before: no fault, so the output must be
    # exactly the bare controller's, even when it jumps by far more than max_jerk * T.
    ecu, ref = logic(vehicle), Controller(P, vehicle)
    applied, jumps, x = 0.0, 0, 0.0
    prev = None
    for k, (gap, rate, v, a1, a2) in enumerate(_inputs(80)):
        out = ecu.step(k, (gap, rate, 1), (x, v, applied), a1, a2)
        want = ref.step(gap, rate, v, a1, a2)
        ref.applied(want.u)
        assert out.u == want.u, k
        assert out.mode == int(want.mode) and (out.alpha, out.beta) == (want.alpha, want.beta), k
        assert out.e == want.e and out.flags == 0 and out.position == x, k
        if prev is not None and abs(out.u - prev) > DU:
            jumps += 1
        prev = applied = out.u
        x += T * v
    assert jumps > 10  # the sequence really exercises changes a transfer would have limited


def test_fault_free_literal_discretisation_equals_bare_controller():
    p = ControllerParams(discretisation="literal")
    ecu, ref = EcuLogic(p, FS, 2), Controller(p, 2)
    applied = 0.0
    for k, (gap, rate, v, a1, a2) in enumerate(_inputs(20)):
        out = ecu.step(k, (gap, rate, 1), (0.0, v, applied), a1, a2)
        want = ref.step(gap, rate, v, a1, a2)
        ref.applied(want.u)
        assert out.u == want.u, k
        applied = out.u


# ----------------------------------------------------------------------------------- radar hold


def test_radar_dead_reckoning_then_fault_ramp():
    ecu = logic(1)
    # k = 0: e = 20 - 18 = 2, rate 0.5: u0 = (2.1025 * 2 + 1.45 * 0.5) / 2.45 = 4.93 / 2.45
    out = ecu.step(0, (20.0, 0.5, 1), (0.0, 18.0, 0.0), None, None)
    assert out.u == pytest.approx(4.93 / 2.45, abs=1e-12)
    assert out.mode == int(Mode.ACC) and out.flags == 0
    u = out.u
    # k = 1..5: no frame (odd k) or Valid = 0 with garbage (even k): range = 20 + 0.5 * 0.1 * age,
    # rate held at 0.5 -> e = 2 + 0.05 age
    for age in range(1, 6):
        radar = None if age % 2 else (99.0, 9.0, 0)
        out = ecu.step(age, radar, (0.0, 18.0, u), None, None)
        e = 2.0 + 0.05 * age
        assert out.flags == RADAR_HOLD, age
        assert out.mode == int(Mode.ACC), age
        assert out.e == pytest.approx(e, abs=1e-12), age
        assert out.u == pytest.approx(acc_u(e, 0.5), abs=1e-12), age
        u = out.u
    # u5 = (2.1025 * 2.25 + 0.725) / 2.45 = 5.455625 / 2.45
    assert u == pytest.approx(5.455625 / 2.45, abs=1e-12)
    # k = 6: the 6th step without a valid frame: FAULT, ramp from the applied u5 toward -2
    expected = u
    for k in range(6, 30):
        out = ecu.step(k, None, (0.0, 18.0, u), None, None)
        expected = max(expected - DU, -2.0)
        assert out.mode == FAULT, k
        assert out.e == 0.0, k
        assert out.u == pytest.approx(expected, abs=1e-9), k
        u = out.u
    assert ecu.step(30, None, (0.0, 18.0, u), None, None).u == pytest.approx(-2.0, abs=1e-12)
    # hand check of the first FAULT step: 5.455625 / 2.45 - 0.25
    ecu2 = logic(1)
    ecu2.step(0, (20.0, 0.5, 1), (0.0, 18.0, 0.0), None, None)
    u = 4.93 / 2.45
    for age in range(1, 6):
        u = ecu2.step(age, None, (0.0, 18.0, u), None, None).u
    assert ecu2.step(6, None, (0.0, 18.0, u), None, None).u == pytest.approx(5.455625 / 2.45 - 0.25, abs=1e-12)


def test_radar_back_within_timeout_is_normal():
    ecu = logic(1)
    ecu.step(0, (10.0, 0.0, 1), (0.0, 10.0, 0.0), None, None)  # e = 0 -> u = 0
    for k in (1, 2, 3):
        assert ecu.step(k, None, (0.0, 10.0, 0.0), None, None).flags == RADAR_HOLD
    out = ecu.step(4, (12.0, 0.0, 1), (0.0, 10.0, 0.0), None, None)
    assert out.flags == 0 and out.mode == int(Mode.ACC)
    assert out.u == pytest.approx(acc_u(2.0), abs=1e-12)  # 4.205 / 2.45, no transfer: applied == sent


@pytest.mark.parametrize("radar", [None, (30.0, 1.0, 0)])
def test_no_valid_radar_ever_is_fault(radar):
    ecu = logic(1)
    # k = 0: no valid frame ever -> FAULT at once; ramp from the applied 0.0: -0.25, -0.5, ...
    u, applied = None, 0.0
    for k in range(4):
        out = ecu.step(k, radar, (0.0, 10.0, applied), None, None)
        assert out.mode == FAULT, k
        assert out.u == pytest.approx(-0.25 * (k + 1), abs=1e-12), k
        applied = u = out.u
    assert u == pytest.approx(-1.0, abs=1e-12)


def test_fault_ramps_from_the_applied_acceleration_not_the_last_command():
    ecu = logic(1)
    ecu.step(0, (10.0, 0.0, 1), (0.0, 10.0, 0.0), None, None)  # u = 0
    for k in range(1, 6):
        assert ecu.step(k, None, (0.0, 10.0, 0.0), None, None).u == pytest.approx(0.0, abs=1e-12)
    # k = 6: FAULT, and the plant says it applied 1.0 (not our 0.0): start from 1.0 -> 0.75
    out = ecu.step(6, None, (0.0, 10.0, 1.0), None, None)
    assert out.mode == FAULT
    assert out.u == pytest.approx(0.75, abs=1e-12)


def test_fault_never_reverses():
    # FAULT from k = 0 (no radar).  k = 0: v = 0.05, -v/T = -0.5 > -2; ramp 0 -> -0.25
    #   (v + T u = 0.025 >= 0).  k = 1: v = 0.025, -v/T = -0.25: stays -0.25 (v + T u = 0).
    #   k = 2: v = 0, -v/T = 0: the command may not brake any more -> 0.0.
    ecu = logic(1)
    out = ecu.step(0, None, (0.0, 0.05, 0.0), None, None)
    assert out.u == pytest.approx(-0.25, abs=1e-12)
    out = ecu.step(1, None, (0.0, 0.025, -0.25), None, None)
    assert out.u == pytest.approx(-0.25, abs=1e-12)
    out = ecu.step(2, None, (0.0, 0.0, -0.25), None, None)
    assert out.u == pytest.approx(0.0, abs=1e-12)
    # braking hard at low speed: applied -2.0 at v = 0.1 -> at most -v/T = -1.0 (speed exactly 0)
    ecu = logic(1)
    out = ecu.step(0, None, (0.0, 0.1, -2.0), None, None)
    assert out.mode == FAULT
    assert out.u == pytest.approx(-1.0, abs=1e-12)
    assert 0.1 + T * out.u >= -1e-12
    # a longer braking to standstill: speed integrated from the commands never goes below 0
    ecu, v, applied = logic(1), 3.0, 0.5
    for k in range(80):
        out = ecu.step(k, None, (0.0, v, applied), None, None)
        assert out.mode == FAULT and out.u >= -2.0 - 1e-12
        assert v + T * out.u >= -1e-12, k
        v, applied = max(0.0, v + T * out.u), out.u
    assert v == pytest.approx(0.0, abs=1e-9)


def test_leaving_fault_is_bumpless():
    ecu = logic(1)
    ecu.step(0, (10.0, 0.0, 1), (0.0, 10.0, 0.0), None, None)  # u = 0
    u = 0.0
    for k in range(1, 6):  # hold
        u = ecu.step(k, None, (0.0, 10.0, u), None, None).u
    for k, want in zip(range(6, 10), (-0.25, -0.5, -0.75, -1.0)):  # FAULT
        out = ecu.step(k, None, (0.0, 10.0, u), None, None)
        assert out.mode == FAULT and out.u == pytest.approx(want, abs=1e-12), k
        u = out.u
    # k = 10: radar back, controller wants 0 (e = 0, rate 0); start from the applied -1.0
    for k, want, flags in ((10, -0.75, TRANSFER), (11, -0.5, TRANSFER), (12, -0.25, TRANSFER), (13, 0.0, 0),
                           (14, 0.0, 0)):
        out = ecu.step(k, (10.0, 0.0, 1), (0.0, 10.0, u), None, None)
        assert out.mode == int(Mode.ACC), k
        assert out.u == pytest.approx(want, abs=1e-12), k
        assert out.flags == flags, k
        u = out.u


# ------------------------------------------------------------------------------------- ego hold


def test_ego_dead_reckoning_then_fault():
    ecu = logic(1)
    # k = 0: gap 11, v 10 -> e = 1, u0 = 2.1025 / 2.45
    out = ecu.step(0, (11.0, 0.0, 1), (0.0, 10.0, 0.0), None, None)
    u0 = 2.1025 / 2.45
    assert out.u == pytest.approx(u0, abs=1e-12)
    # k = 1: no ego: v1 = 10 + 0.1 u0, x1 = 0 + 0.1 * 10 + 0.5 * 0.01 * u0; e1 = 11 - v1
    out = ecu.step(1, (11.0, 0.0, 1), None, None, None)
    v1 = 10.0 + 0.1 * u0
    assert v1 == pytest.approx(10.08581632653, abs=1e-10)
    assert out.flags == EGO_HOLD
    assert out.e == pytest.approx(11.0 - v1, abs=1e-12)
    assert out.u == pytest.approx(acc_u(11.0 - v1), abs=1e-12)
    assert out.u == pytest.approx(0.7845189, abs=1e-7)  # 0.85816327 * 0.91418367 = 0.7723469 + 0.0121719
    assert out.position == pytest.approx(1.0 + 0.005 * u0, abs=1e-12)
    # k = 2..5: speed = last speed + T * last command, each step
    v, u = v1, out.u
    for k in range(2, 6):
        out = ecu.step(k, (11.0, 0.0, 1), None, None, None)
        v += T * u
        assert out.flags == EGO_HOLD, k
        assert out.u == pytest.approx(acc_u(11.0 - v), abs=1e-12), k
        u = out.u
    # k = 6: timeout: FAULT, ramp from the last command (no applied value reported)
    out = ecu.step(6, (11.0, 0.0, 1), None, None, None)
    assert out.mode == FAULT
    assert out.u == pytest.approx(u - DU, abs=1e-12)
    out2 = ecu.step(7, (11.0, 0.0, 1), None, None, None)
    assert out2.u == pytest.approx(u - 2 * DU, abs=1e-12)


# ------------------------------------------------------------------------------- bumpless transfer


def test_transfer_when_applied_differs():
    ecu = logic(1)
    for k in range(3):
        assert ecu.step(k, (10.0, 0.0, 1), (0.0, 10.0, 0.0), None, None).u == pytest.approx(0.0, abs=1e-12)
    # k = 3: the plant applied 0.6 although we sent 0 (our frames were lost): 0.6 -> 0.35 -> 0.10 -> 0
    for k, applied, want, flags in ((3, 0.6, 0.35, TRANSFER), (4, 0.35, 0.10, TRANSFER), (5, 0.10, 0.0, 0),
                                    (6, 0.0, 0.0, 0)):
        out = ecu.step(k, (10.0, 0.0, 1), (0.0, 10.0, applied), None, None)
        assert out.u == pytest.approx(want, abs=1e-12), k
        assert out.flags == flags, k
        assert out.mode == int(Mode.ACC), k


def test_transfer_threshold_is_half_a_command_step():
    # k = 0: u = 0.  k = 1: gap 12 -> controller 2 * 2.1025 / 2.45 = 1.71632653 (a jump > 0.25)
    jump = 4.205 / 2.45
    same, differs = logic(1), logic(1)
    ref = Controller(P, 1)
    ref.step(10.0, 0.0, 10.0, None, None)
    want = ref.step(12.0, 0.0, 10.0, None, None).u
    assert want == pytest.approx(jump, abs=1e-12)
    for ecu in (same, differs):
        ecu.step(0, (10.0, 0.0, 1), (0.0, 10.0, 0.0), None, None)
    out = same.step(1, (12.0, 0.0, 1), (0.0, 10.0, 0.0004), None, None)  # |0.0004 - 0| <= 0.0005: no fault
    assert out.u == want and out.flags == 0
    out = differs.step(1, (12.0, 0.0, 1), (0.0, 10.0, 0.0006), None, None)  # > 0.0005: transfer
    assert out.u == pytest.approx(0.0006 + 0.25, abs=1e-12)
    assert out.flags == TRANSFER


def test_restarted_ecu_ramps_from_applied():
    # a new EcuLogic whose first step is k = 50: start from the applied -0.4 toward the controller's
    # 4.205 / 2.45 = 1.7163: -0.15, 0.10, 0.35, 0.60, 0.85, 1.10, 1.35, 1.60, then 1.7163 (within 0.25)
    target = 4.205 / 2.45
    ecu, applied = logic(1), -0.4
    expected = [-0.15, 0.10, 0.35, 0.60, 0.85, 1.10, 1.35, 1.60]
    for n, want in enumerate(expected):
        out = ecu.step(50 + n, (12.0, 0.0, 1), (500.0, 10.0, applied), None, None)
        assert out.u == pytest.approx(want, abs=1e-9), n
        assert out.flags == TRANSFER and out.mode == int(Mode.ACC), n
        applied = out.u
    out = ecu.step(58, (12.0, 0.0, 1), (500.0, 10.0, applied), None, None)
    assert out.u == pytest.approx(target, abs=1e-12) and out.flags == 0
    # the same inputs at k = 0 (a normal start): the controller's output at once
    out = logic(1).step(0, (12.0, 0.0, 1), (500.0, 10.0, -0.4), None, None)
    assert out.u == pytest.approx(target, abs=1e-12) and out.flags == 0


# ------------------------------------------------------------------------------ command monitor


def test_monitor_hold_then_ramp_then_restore():
    # hold_s = 0.3 -> 3 steps of hold; jerk 2.5 -> 0.25 per step toward -2.0
    mon = CommandMonitor(1, T, MonitorParams(hold_s=0.3, decel=2.0, jerk=2.5))
    out, ev = mon.apply(0, [0.4], [20.0])
    assert out == [0.4] and ev == [] and mon.state == [OK]
    for k in (1, 2, 3):
        out, ev = mon.apply(k, [None], [20.0])
        assert out == [0.4], k
        assert mon.state == [HOLD], k
        if k == 1:
            assert ev == [{"t": 0.1, "step": 1, "event": "command_missing", "vehicle": 1, "held_u": 0.4}]
        else:
            assert ev == [], k
    expected = [0.15, -0.10, -0.35, -0.60, -0.85, -1.10, -1.35, -1.60, -1.85, -2.0, -2.0, -2.0]
    for k, want in zip(range(4, 16), expected):
        out, ev = mon.apply(k, [None], [20.0])
        assert out == [pytest.approx(want, abs=1e-9)], k
        assert mon.state == [DECEL], k
        if k == 4:
            assert len(ev) == 1 and ev[0]["event"] == "fallback_decel" and ev[0]["step"] == 4
            assert ev[0]["vehicle"] == 1 and ev[0]["from_u"] == pytest.approx(0.4) and ev[0]["decel"] == 2.0
            assert ev[0]["t"] == pytest.approx(0.4)
        else:
            assert ev == [], k
    # k = 16: a command again (15 missing steps: 1..15): applied as given, no ramp from -2
    out, ev = mon.apply(16, [0.7], [20.0])
    assert out == [0.7]
    assert mon.state == [OK]
    assert len(ev) == 1
    assert ev[0]["event"] == "command_restored" and ev[0]["step"] == 16 and ev[0]["vehicle"] == 1
    assert ev[0]["missing_steps"] == 15 and ev[0]["applied"] == 0.7
    out, ev = mon.apply(17, [0.6], [20.0])
    assert out == [0.6] and ev == []


def test_monitor_standstill_clamp():
    # v = 0.05 m/s: the deceleration is limited to v/T = 0.5 m/s^2 (speed reaches exactly 0)
    mon = CommandMonitor(1, T, MonitorParams(0.3, 2.0, 2.5))
    mon.apply(0, [0.4], [0.05])
    for k in (1, 2, 3):
        assert mon.apply(k, [None], [0.05])[0] == [0.4]
    got = [mon.apply(k, [None], [0.05])[0][0] for k in range(4, 9)]
    assert got == pytest.approx([0.15, -0.10, -0.35, -0.5, -0.5], abs=1e-9)
    for a in got:
        assert 0.05 + T * a >= -1e-12
    # at standstill no braking at all (never reverse)
    out, _ = mon.apply(9, [None], [0.0])
    assert out[0] == pytest.approx(0.0, abs=1e-12)


def test_monitor_no_hold_time_brakes_at_once():
    mon = CommandMonitor(1, T, MonitorParams(hold_s=0.0, decel=2.0, jerk=2.5))
    mon.apply(0, [1.0], [20.0])
    out, ev = mon.apply(1, [None], [20.0])
    assert out == [pytest.approx(0.75)]
    assert [e["event"] for e in ev] == ["command_missing", "fallback_decel"]
    assert all(e["step"] == 1 for e in ev)


def test_monitor_restore_during_hold_and_followers_independent():
    mon = CommandMonitor(2, T, MonitorParams(0.3, 2.0, 2.5))
    out, ev = mon.apply(0, [0.2, -0.3], [10.0, 10.0])
    assert out == [0.2, -0.3] and ev == []
    out, ev = mon.apply(1, [None, -0.1], [10.0, 10.0])
    assert out == [0.2, -0.1]
    assert [(e["event"], e["vehicle"], e["step"]) for e in ev] == [("command_missing", 1, 1)]
    out, ev = mon.apply(2, [None, 0.0], [10.0, 10.0])
    assert out == [0.2, 0.0] and ev == []
    out, ev = mon.apply(3, [0.5, None], [10.0, 10.0])  # 1 back after 2 steps (still in hold); 2 missing
    assert out == [0.5, 0.0]
    assert [(e["event"], e["vehicle"]) for e in ev] == [("command_restored", 1), ("command_missing", 2)]
    assert ev[0]["missing_steps"] == 2 and ev[0]["applied"] == 0.5 and ev[1]["held_u"] == 0.0
    assert mon.state == [OK, HOLD]
