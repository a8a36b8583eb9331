"""Attacks in `ecu-sim up` (issue 14): the hub's attacker node, on the ideal medium (its frames
right after their trigger in the hub's one order) and on the CAN medium in lockstep (a
participant of the simulated time with delay 0), equal to the twin's byte for byte."""

import json

import pytest
from test_up import _scenario, _twin, _up


def _events(folder):
    """The run's simulated events (the supervisor's wall-clock ones left out)."""
    return [json.loads(line) for line in (folder / "events.jsonl").read_text().splitlines()
            if "t_wall" not in json.loads(line)]


@pytest.mark.parametrize("duration,bus,faults", [
    (20.0, {}, [
        {"kind": "spoof", "message": "ECU_AccelCmd_3", "values": {"AccelCmd": 3.0}, "start": 5.0, "duration": 3.0},
        {"kind": "spoof", "message": "V2V_Rx_2_3", "offset": {"Accel": -3.0}, "start": 10.0, "duration": 3.0},
        {"kind": "replay", "message": "ECU_AccelCmd_4", "steps_back": 16, "start": 14.0, "duration": 2.0}]),
    (7.0, {"medium": "can", "interface": "hub"}, [
        {"kind": "spoof", "message": "ECU_AccelCmd_3", "values": {"AccelCmd": 3.0}, "start": 1.0, "duration": 1.0},
        {"kind": "spoof", "message": "V2V_Rx_2_3", "offset": {"Accel": -3.0}, "start": 2.5, "duration": 1.0},
        {"kind": "replay", "message": "ECU_AccelCmd_4", "steps_back": 16, "start": 3.0, "duration": 1.0},
        {"kind": "falsify", "message": "V2V_BSM_2", "offset": {"Accel": 2.0}, "start": 4.0, "duration": 0.5},
        {"kind": "dos_flood", "start": 4.5, "duration": 0.5},
        {"kind": "bus_off_attack", "message": "ECU_AccelCmd_6", "start": 5.5, "duration": 0.5}]),
], ids=["ideal", "can-medium"])
def test_lockstep_up_equals_the_twin_under_attack(tmp_path, no_orphans, duration, bus, faults):
    sc = _scenario(tmp_path, duration=duration, faults=faults, **({"bus": bus} if bus else {}))
    proc = _up(sc, tmp_path / "up")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "up" / "trajectory.csv").read_bytes() == _twin(sc, tmp_path / "twin")
    assert _events(tmp_path / "up") == _events(tmp_path / "twin")
    up, twin = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("up", "twin"))
    assert up["attack"] == twin["attack"]
    # the command spoof: one forged frame right after each SIM_Sync of its window (30 or 10 steps),
    # each applied, the real command its conflict
    assert up["attack"][0]["injected"] == round(faults[0]["duration"] / 0.1)
    conflicts = [e for e in _events(tmp_path / "up") if e["event"] == "command_conflict" and e["vehicle"] == 3]
    assert len(conflicts) == up["attack"][0]["injected"] and {e["applied"] for e in conflicts} == {3.0}
