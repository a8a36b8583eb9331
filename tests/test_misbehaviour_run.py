"""Misbehaviour detection in a run (security.misbehaviour): an insider's falsified BSM is
distrusted by its follower at the step the window rule gives (ecu/misbehaviour.py), its link then
counts as down, and a fault-free run raises no alarm."""

import numpy as np
from conftest import ROOT, ngsim_data

from ecusim import params
from ecusim.scenario import parse_scenario
from ecusim.twin import run_twin

DETECT = {"misbehaviour": {"enabled": True}}


def _run(**changes):
    sc = parse_scenario(ngsim_data(**changes), ROOT / "scenarios")
    return sc, run_twin(sc, params.load_codec(sc))


def test_a_falsified_acceleration_is_distrusted_at_the_third_false_bsm():
    # ECU 2 (an insider) adds 2 m/s^2 to its BSM's Accel from step 300 for 50 steps; ECU 3 receives
    # the BSM of step k-1 at step k, so its residuals are false from step 301 and the window mean
    # of 10 passes 0.5 m/s^2 with the third (0.6): v2v_distrust at 303, alpha 0 from then
    lie = {"kind": "falsify", "message": "V2V_BSM_2", "at_step": 300, "steps": 50, "offset": {"Accel": 2.0}}
    sc, r = _run(duration=60.0, faults=[lie], security=DETECT, channel={"loss": {"model": "perfect"}})
    ev = [e for e in r.events if e["event"] in ("v2v_distrust", "v2v_trust")]
    assert ev[0] == {"t": 30.3, "step": 303, "event": "v2v_distrust", "vehicle": 3}
    assert {e["vehicle"] for e in ev} == {3}  # ECU 4 gets BSM_2 as hop 2, which the radar cannot check
    assert (r.alpha[303:350, 3] == 0).all() and (r.alpha[250:303, 3] == 1).all()
    # trusted again: false residuals at steps 301..350 (the BSMs of 300..349); the window of 349..358
    # is the first with only two (0.4 <= 0.5), and 20 consistent steps 358..377 restore the trust
    assert ev[-1]["event"] == "v2v_trust" and ev[-1]["step"] == 358 + 20 - 1
    # the same lie without detection: ECU 3 keeps feeding it forward (alpha 1 throughout)
    _, blind = _run(duration=60.0, faults=[lie], channel={"loss": {"model": "perfect"}})
    assert (blind.alpha[300:350, 3] == 1).all() and not np.array_equal(blind.a[:, 3], r.a[:, 3])


def test_no_false_alarm_in_fault_free_runs():
    for seed in (1, 2):
        _, r = _run(seed=seed, security=DETECT)
        assert not [e for e in r.events if e["event"] == "v2v_distrust"], seed
