"""The in-process frame engine (the real plant, channel and ECU cores on real frames, in bus
order) and the twin (its fast path for fault-free steps, the frame engine for the others).

The twin must equal the frame engine bit for bit, for a fault-free run and for every fault
kind the in-process engines carry out; the same check over real processes and the real hub
is in the integration tests (test_up.py, test_faults.py).
"""

from pathlib import Path

import numpy as np
import pytest

from bus.codec import Codec
from ecusim import testing
from ecusim.engine import FrameEngine
from ecusim.metrics import trajectory_csv
from ecusim.scenario import load_scenario
from ecusim.twin import Twin, run_twin

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"


def assert_same(a, b) -> None:
    assert trajectory_csv(a) == trajectory_csv(b)
    assert (a.delivered == b.delivered).all()
    assert a.events == b.events
    assert a.counters == b.counters


@pytest.mark.parametrize("scenario,update", [
    ("ngsim.yaml", {}),
    ("ngsim-fift.yaml", {}),
    ("ngsim.yaml", {"controller": {"discretisation": "literal"}}),
])
def test_frame_engine_equals_twin(scenario, update):
    sc = load_scenario(ROOT / "scenarios" / scenario)
    sc = sc.model_copy(update={"duration": 30.0})
    if update:
        sc = sc.model_copy(update={"controller": sc.controller.model_copy(update=update["controller"])})
    codec = Codec.load(sc.dbc)
    twin = run_twin(sc, codec)
    engine = FrameEngine(sc, codec)
    engine.step_to(engine.steps)
    assert_same(engine.result(), twin)
    # per step: 2N sensor frames + leader BSM + sync, 3N ECU frames, deliveries + CHAN_Done
    N = sc.platoon.followers
    assert engine.frames == 300 * (2 * N + 2 + 3 * N + 1) + int(twin.delivered.sum())


# Every fault kind the in-process engines carry out (v2v_delay needs a wall clock, babbling_node
# a bus; the CAN medium's kinds, dos_flood and bus_off_attack among them, are in test_medium_lockstep.py
# and test_attack_up.py), at step 50 for 20 steps unless permanent, on 6 followers with the distance loss model.
FAULTS = [
    {"kind": "link_down", "src": 2, "dst": 3},
    {"kind": "v2v_blackout"},
    {"kind": "burst_loss"},
    {"kind": "ecu_crash", "vehicle": 4},
    {"kind": "ecu_hang", "vehicle": 3},
    {"kind": "ecu_restart", "vehicle": 2},
    {"kind": "frame_corrupt", "message": "ECU_AccelCmd_3", "bits": 1},
    {"kind": "frame_corrupt", "message": "V2V_BSM_2", "bits": 3},
    {"kind": "frame_corrupt", "message": "V2V_BSM_0", "bits": 2},
    {"kind": "frame_drop", "message": "ECU_AccelCmd_3"},
    {"kind": "frame_drop", "message": "V2V_BSM_1"},
    {"kind": "frame_drop", "message": "PLANT_Radar_2"},
    {"kind": "frame_drop", "message": "PLANT_Ego_4"},
    {"kind": "node_bus_off", "node": "ecu3"},
    {"kind": "node_bus_off", "node": "channel"},
    {"kind": "radar_dropout", "vehicle": 2},
    {"kind": "radar_noise", "vehicle": 5},
    {"kind": "spoof", "message": "ECU_AccelCmd_3", "offset": {"AccelCmd": 1.5}},  # attacks (issue 14)
    {"kind": "spoof", "message": "V2V_Rx_2_3", "values": {"Accel": -2.0}},
    {"kind": "replay", "message": "ECU_AccelCmd_4", "steps_back": 16},
    {"kind": "falsify", "message": "V2V_BSM_2", "offset": {"Position": 5.0}},
]


def _faulty(fault: dict):
    f = {**fault, "at_step": 50}
    if f["kind"] != "ecu_crash":
        f["steps"] = 20
    return testing.scenario(NGSIM, duration=15.0, platoon={"followers": 6}, controller={"L": 7.0}, faults=[f])


@pytest.mark.parametrize("fault", FAULTS, ids=lambda f: "-".join(str(v) for v in f.values()))
def test_twin_equals_frame_engine_for_every_fault_kind(fault):
    sc = _faulty(fault)
    codec = Codec.load(sc.dbc)
    engine = FrameEngine(sc, codec)
    engine.step_to(engine.steps)
    reference = engine.result()
    twin = Twin(sc, codec)
    twin.step_to(twin.steps)
    assert_same(twin.result(), reference)
    # the fault changed the run, so the comparison covers its rules ...
    clean = run_twin(sc.model_copy(update={"faults": ()}), codec)
    assert (trajectory_csv(clean) != trajectory_csv(reference) or clean.events != reference.events
            or not (clean.delivered == reference.delivered).all())
    # ... and the twin ran the faulty steps on the frame engine, the others on its fast path
    assert 0 < twin.frames < engine.frames


def test_injected_fault_equal_in_both_engines():
    sc = testing.scenario(NGSIM, duration=12.0, platoon={"followers": 5}, controller={"L": 7.0})
    codec = Codec.load(sc.dbc)
    twin, engine = Twin(sc, codec), FrameEngine(sc, codec)
    for run in (twin, engine):
        run.step_to(40)
        run.inject({"kind": "ecu_hang", "vehicle": 2, "steps": 10})
        run.step_to(60)
        run.inject({"kind": "frame_drop", "message": "V2V_BSM_3", "steps": 5})
        run.step_to(run.steps)
    assert_same(twin.result(), engine.result())
    modes = twin.result().mode
    assert (modes[40:50, 2] == -2).all() and modes[50, 2] != -2  # NONE while hung (the plan's rule)
    assert np.count_nonzero(twin.result().delivered[60:65, :] == 0) > 0


def test_every_fault_kind_is_in_the_schema_the_protocol_and_this_suite():
    from typing import get_args

    from bus.protocol import FAULT_KINDS
    from ecusim.scenario import FaultConfig

    union = get_args(FaultConfig)[0]
    schema = {cls.model_fields["kind"].annotation.__args__[0] for cls in get_args(union)}
    assert schema == set(FAULT_KINDS)
    # every kind the in-process engines carry out is compared above (the other two need a bus or a
    # clock; bit_errors, dos_flood, bus_off_attack, and babbling_node in lockstep, need the CAN
    # medium: test_medium_lockstep.py)
    assert {f["kind"] for f in FAULTS} == set(FAULT_KINDS) - {"v2v_delay", "babbling_node", "bit_errors",
                                                              "dos_flood", "bus_off_attack"}


def _random_faults(rng: np.random.Generator) -> list[dict]:
    """1-3 faults of random kinds, windows of 1-8 steps from step 0 on, some back to back; one
    process fault per process (the schema refuses overlaps)."""
    faults, taken = [], set()
    k = int(rng.integers(0, 4))
    for _ in range(int(rng.integers(1, 4))):
        f = dict(FAULTS[int(rng.integers(len(FAULTS)))])
        target = f.get("vehicle", f.get("node"))
        if f["kind"] in ("ecu_crash", "ecu_hang", "ecu_restart", "node_bus_off"):
            if target in taken:
                continue
            taken.add(target)
        f["at_step"] = k
        if f["kind"] != "ecu_crash":
            f["steps"] = int(rng.integers(1, 9))
            k += int(rng.integers(0, f["steps"] + 3))  # the next may start inside, at the end or after
        faults.append(f)
        if f["kind"] == "ecu_crash":
            break
    return faults


@pytest.mark.parametrize("seed", range(12))
def test_twin_equals_frame_engine_for_random_fault_mixes(seed):
    rng = np.random.default_rng(seed)
    loss = [{"model": "distance", "range_m": 40.0, "m": 3, "interference": 0.01, "interference_range_m": 100.0},
            {"model": "bernoulli", "loss_1hop": 0.2}][seed % 2]
    sc = testing.scenario(NGSIM, duration=3.0, seed=seed, platoon={"followers": 6}, controller={"L": 7.0},
                          channel={"loss": loss}, faults=_random_faults(rng))
    codec = Codec.load(sc.dbc)
    engine = FrameEngine(sc, codec)
    engine.step_to(engine.steps)
    twin = Twin(sc, codec)
    twin.step_to(twin.steps)
    assert_same(twin.result(), engine.result())
