"""Lockstep over the CAN medium (``bus.medium: can``) in the in-process engines.

The frame engine runs every step on the medium in simulated bit times (bus.simclock); the twin
runs the steps the medium cannot change on its fast path. Expected reactions come from the
rules: ISO 11898-1 fault confinement (TEC +8 per error, -1 per success, passive above 127,
bus-off above 255), arbitration by ID, the step's phases (docs/can-timing.md) and the plant's
command monitor (hold ``hold_s`` = 0.3 s = 3 steps, then brake).
"""

from pathlib import Path

import numpy as np
import pytest

from bus.codec import Codec
from ecusim import testing
from ecusim.engine import FrameEngine
from ecusim.metrics import trajectory_csv
from ecusim.twin import Twin, run_twin
from test_engines import FAULTS, assert_same

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"
CAN = {"medium": "can"}
BIT = 1 / 500_000  # s per bit at the DBC's 500 kbit/s


def _run(sc, codec=None):
    engine = FrameEngine(sc, codec)
    engine.step_to(engine.steps)
    return engine


def _events(result, kind):
    return [e for e in result.events if e["event"] == kind]


def test_ngsim_on_the_can_medium_equals_the_ideal_medium():
    """9 followers at 500 kbit/s fit their phases with room to spare (worst-case frame lengths:
    the plant's 9 x (105 + 135) + 135 = 2295 bits before SIM_Sync at 10,000), so the medium
    changes nothing the nodes use: the frame engine on the medium, the twin on the medium and the
    ideal medium agree bit for bit; and the twin ran its fast path (frames only at the edges)."""
    ideal = testing.scenario(NGSIM, duration=20.0)
    sc = testing.scenario(NGSIM, duration=20.0, bus=CAN)
    codec = Codec.load(sc.dbc)
    engine = _run(sc, codec)
    twin = Twin(sc, codec)
    twin.step_to(twin.steps)
    assert twin.fits
    assert_same(engine.result(), run_twin(ideal, codec))
    assert_same(twin.result(), engine.result())
    assert twin.frames == 0 and engine.error_frames == 0
    # every frame of the run went over the medium: the plant's 19 per step, the ECUs' 27, the forwards
    med = engine.medium
    assert med.node_state("PLANT").sent == 200 * 19
    assert sum(med.node_state(f"ECU_{i}").sent for i in range(1, 10)) == 200 * 27
    assert med.node_state("CHANNEL").sent == int(engine.result().delivered.sum())


MEDIUM_FAULTS = [f for f in FAULTS if f["kind"] != "node_bus_off"] + [
    {"kind": "node_bus_off", "node": "ecu3"},
    {"kind": "node_bus_off", "node": "channel"},
    {"kind": "babbling_node", "frame_id": 0},
    {"kind": "babbling_node", "frame_id": 0x300},
    {"kind": "bit_errors", "node": "ecu2", "rate": 0.5},
    {"kind": "bit_errors", "frame_id": 0x403, "count": 40},
    {"kind": "bit_errors", "node": "plant", "count": 3},
    {"kind": "dos_flood"},  # attacks (issue 14)
    {"kind": "bus_off_attack", "message": "ECU_AccelCmd_3"},
]


@pytest.mark.parametrize("fault", MEDIUM_FAULTS, ids=lambda f: "-".join(str(v) for v in f.values()))
def test_twin_equals_frame_engine_on_the_can_medium(fault):
    f = {**fault, "at_step": 50}
    if f["kind"] != "ecu_crash":
        f["steps"] = 10
    sc = testing.scenario(NGSIM, duration=8.0, platoon={"followers": 6}, controller={"L": 7.0}, bus=CAN, faults=[f])
    codec = Codec.load(sc.dbc)
    engine = _run(sc, codec)
    twin = Twin(sc, codec)
    twin.step_to(twin.steps)
    assert_same(twin.result(), engine.result())
    assert 0 < twin.frames < engine.frames  # the fault's steps on the medium, the others fast


def test_the_medium_faults_exist_only_on_the_can_medium():
    with pytest.raises(Exception, match="bit_errors needs bus.medium: can"):
        testing.scenario(NGSIM, faults=[{"kind": "bit_errors", "node": "ecu1", "count": 1, "at_step": 1}])


def test_a_babbling_node_at_id_0_starves_every_frame():
    """A babbler at 0x000 always has a frame pending and wins every arbitration: from t_50 no
    vehicle frame goes over the bus until it stops at t_60. Every follower's command misses
    each of the 10 steps (90 deadline misses), the monitor holds 3 steps and brakes from step
    53, and the run is the same twice and in the twin."""
    sc = testing.scenario(NGSIM, duration=8.0, bus={**CAN, "tx_queue": 32},
                          faults=[{"kind": "babbling_node", "frame_id": 0, "at_step": 50, "steps": 10}])
    engine = _run(sc)
    r = engine.result()
    misses = _events(r, "deadline_miss")
    assert sorted((e["step"], e["vehicle"]) for e in misses) == [(k, i) for k in range(50, 60) for i in range(1, 10)]
    assert np.isnan(r.u[50:60, 1:]).all() and not np.isnan(r.u[:50, 1:]).any()
    assert sorted((e["step"], e["vehicle"]) for e in _events(r, "fallback_decel")) == [(53, i) for i in range(1, 10)]
    # 0x000 frames back to back for 10 steps: 8 zero bytes are 127 bits with their stuff bits,
    # so 10 x 50,000 / 127 = 3937 of them (the one on the wire at t_60 completes: +1)
    assert engine.medium.node_state("BABBLER").sent == 500_000 // 127 + 1
    # the plant queues 19 frames a step (and from step 51 a monitor frame per follower): its
    # 32-frame queue fills up during step 51 and loses the rest
    assert engine.medium.node_state("PLANT").overflow > 0
    assert_same(_run(sc).result(), r)
    twin = Twin(sc)
    twin.step_to(twin.steps)
    assert_same(twin.result(), r)


def test_one_bit_error_is_retransmitted_and_decays_the_error_counter():
    """One destroyed attempt of ECU 3 at step 10: its TEC goes to 8 (rule 3), then -1 for each of
    its 3 frames that step (rule 7): 5, then 2 after step 11 and 0 after step 12; the others'
    REC goes 1 then back to 0 with their next reception (rule 8). The retransmission fits the
    step, so the run equals the fault-free one."""
    base = testing.scenario(NGSIM, duration=3.0, bus=CAN)
    sc = testing.scenario(base, faults=[{"kind": "bit_errors", "node": "ecu3", "count": 1, "at_step": 10}])
    engine = FrameEngine(sc)
    med = engine.medium
    tec = []
    for k in range(10, 14):
        engine.step_to(k + 1)
        tec.append(med.node_state("ECU_3").tec)
    assert tec == [5, 2, 0, 0]
    c = med.node_state("ECU_3")
    assert (c.errors, c.retransmissions, engine.error_frames) == (1, 1, 1)
    assert all(med.node_state(n).rec == 0 for n in med.nodes)
    engine.step_to(engine.steps)
    clean = run_twin(base)
    assert trajectory_csv(engine.result()) == trajectory_csv(clean)


def test_node_bus_off_is_reached_through_errors_and_recovers_by_the_rules():
    """Every frame of ECU 3 destroyed from step 50 for 5 steps: error passive after exactly 16
    errors (TEC 128), bus-off after 32 (TEC 256), then (recovery auto) error active with
    TEC = REC = 0 once 128 x 11 recessive bits have passed, in the same step (the bus idles
    for far longer than 1408 bit times before t_k + T); its command misses steps 50..54."""
    sc = testing.scenario(NGSIM, duration=7.0, bus=CAN,
                          faults=[{"kind": "node_bus_off", "node": "ecu3", "at_step": 50, "steps": 5}])
    engine = _run(sc)
    r = engine.result()
    states = [(e["step"], e["state"], e["tec"], e["rec"]) for e in _events(r, "can_state")]
    assert states == [s for k in range(50, 55) for s in ((k, "passive", 128, 0), (k, "bus_off", 256, 0),
                                                          (k, "active", 0, 0))]
    for e in _events(r, "can_state"):
        assert e["step"] * 0.1 < e["t"] < (e["step"] + 1) * 0.1
    bus_off = [e["t"] for e in _events(r, "can_state") if e["state"] == "bus_off"]
    active = [e["t"] for e in _events(r, "can_state") if e["state"] == "active"]
    assert all(b + 1408 * BIT - 1e-9 <= a for b, a in zip(bus_off, active, strict=True))
    assert sorted((e["step"], e["vehicle"]) for e in _events(r, "deadline_miss")) == [(k, 3) for k in range(50, 55)]
    c = engine.medium.node_state("ECU_3")
    assert (c.errors, c.bus_off_count, c.recoveries) == (5 * 32, 5, 5)


def test_bus_off_with_recovery_on_request_waits_for_the_fault_to_end():
    """recovery: request: ECU 3 stays bus-off from step 50 until the fault ends at step 55, then
    recovers 1408 bit times or more after t_55 (its request)."""
    sc = testing.scenario(NGSIM, duration=7.0, bus={**CAN, "recovery": "request"},
                          faults=[{"kind": "node_bus_off", "node": "ecu3", "at_step": 50, "steps": 5}])
    r = _run(sc).result()
    states = [(e["step"], e["state"]) for e in _events(r, "can_state")]
    assert states == [(50, "passive"), (50, "bus_off"), (55, "active")]
    t_active = _events(r, "can_state")[-1]["t"]
    assert 5.5 + 1408 * BIT - 1e-9 <= t_active < 5.6
    assert sorted(e["step"] for e in _events(r, "deadline_miss")) == list(range(50, 55))


def test_the_twin_runs_no_fast_step_when_a_transmit_queue_is_too_small():
    """tx_queue 8: the plant's 19 frames of a step cannot all wait at its controller, so the
    medium loses some every step; the twin must not take its fast path (it would not lose them)."""
    sc = testing.scenario(NGSIM, duration=2.0, bus={**CAN, "tx_queue": 8})
    twin = Twin(sc)
    twin.step_to(twin.steps)
    assert not twin.fits
    engine = _run(sc)
    assert engine.medium.node_state("PLANT").overflow > 0
    assert_same(twin.result(), engine.result())
