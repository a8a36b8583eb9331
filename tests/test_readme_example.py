"""The worked example of the README's "Fault injection" section, verbatim: it must keep working."""

from pathlib import Path

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "ngsim.yaml"


def test_crash_of_ecu4_at_10s(ecu_sim):
    run = ecu_sim(SCENARIO, duration=20.0, platoon={"followers": 6}, controller={"L": 7.0})
    run.step_to(10.0)                          # lockstep over the real processes; pauses before step 100
    run.inject("ecu_crash", vehicle=4)         # SIGKILL to the ecu4 process, now
    out = run.finish()                         # runs to the end, stops every process

    # ECU 5 loses its i-1 link at once: CACC3 if the i-2 link (from 3) is up, else ACC
    assert out.mode(5, at=10.1) in ("CACC3", "ACC")
    assert out.mode(4, at=10.1) == "NONE"      # a dead ECU sends no status
    # the plant holds vehicle 4's last command for 0.3 s, then brakes it at 2 m/s^2
    assert [e["step"] for e in out.events("fallback_decel", vehicle=4)] == [103]
    assert not out.collisions() and out.min_gap() > 0
    assert out.frames("SIM_Fault")[0].signals["Kind"] == 5  # ECU_CRASH, announced on the bus
