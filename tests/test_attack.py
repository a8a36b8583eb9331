"""Attacks on the platoon (issue 14): the attacker core (bus.attack) from its rules, the attack
kinds of a scenario, and their effects without a defence, asserted from the rules of the plant
(the first valid command of a step is applied), the ECU (the newest V2V frame of each hop), the
E2E counter (k mod 16) and the CAN medium (arbitration by ID, fault confinement).

Expected payloads are built by hand from the DBC layout (bus/dbcgen.py) and the CRC from its
definition (AUTOSAR E2E profile 2: CRC-8/AUTOSAR over bytes 1.. and the data ID, crccheck)."""

from pathlib import Path

import can
import numpy as np
import pytest
from cantools.database.can import Message, Signal
from crccheck.crc import Crc8Autosar

from bus.attack import ATTACK_BIT, AttackConfig, Attacker, AttackSpec
from bus.codec import Codec
from bus.dbcgen import build_database
from bus.stats import exact_frame_bits
from ecusim import testing
from ecusim.engine import FrameEngine
from ecusim.scenario import ScenarioError
from ecusim.twin import Twin

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"


def _codec(sec: bool = False) -> Codec:
    """The protocol for 3 followers; with ``sec`` a SecOC cryptographic PDU SEC_AccelCmd_3 at 0x143
    (issue 14's ID plan: 0x140 + i, 8 bytes) as the authentication will add it."""
    db = build_database(3)
    if sec and "SEC_AccelCmd_3" not in [m.name for m in db.messages]:
        db.messages.append(Message(frame_id=0x143, name="SEC_AccelCmd_3", length=8, senders=["ECU_3"],
                                   signals=[Signal("Raw", 0, 64)]))
        db.refresh()
    return Codec(db)


def _sync(codec: Codec, k: int) -> can.Message:
    return codec.encode("SIM_Sync", {"Step": k})


def _p02(payload: bytes, data_id: int) -> int:
    return Crc8Autosar.calc(bytes(payload[1:]) + bytes([data_id]))


def _cmd_bytes(k: int, accel: float, data_id: int = 3) -> bytes:
    """ECU_AccelCmd_i by hand: CRC, counter in the low nibble of byte 1, AccelCmd int16 LE x 0.001."""
    raw = round(accel / 0.001)
    body = bytes([k % 16]) + raw.to_bytes(2, "little", signed=True)
    return bytes([_p02(b"\0" + body, data_id)]) + body


def _attacker(codec: Codec, *specs: AttackSpec, period: int | None = None, protected=frozenset()) -> Attacker:
    return Attacker(AttackConfig(codec, specs, seed=7, period=period, protected=frozenset(protected)))


SECURED = {"ECU_AccelCmd"}  # the run authenticates the commands: the attacker forges their SEC frames


# ---- the core ------------------------------------------------------------------------------


def test_a_spoofed_command_follows_sim_sync_with_counter_crc_and_the_quantised_value():
    codec = _codec()
    att = _attacker(codec, AttackSpec(0, "spoof", "ECU_AccelCmd_3", 10, 20, values=(("AccelCmd", 1.23456),)))
    out = att.see(_sync(codec, 13))
    assert len(out) == 1
    f = out[0]
    assert f.arbitration_id == 0x103 and not f.is_extended_id
    # 1.23456 m/s^2 at 0.001 per bit is raw 1235; counter 13; CRC by the profile's definition
    assert bytes(f.data) == _cmd_bytes(13, 1.235)
    assert codec.decode(f).e2e_ok and codec.decode(f).counter == 13
    assert att.counts == {0: 1}


def test_an_offset_spoof_of_a_command_uses_the_last_real_value():
    codec = _codec()
    att = _attacker(codec, AttackSpec(0, "spoof", "ECU_AccelCmd_3", 10, 20, offset=(("AccelCmd", 2.0),)))
    assert att.see(_sync(codec, 9)) == []  # before the window
    assert att.see(codec.encode("ECU_AccelCmd_3", {"AccelCmd": -0.5}, counter=9)) == []
    out = att.see(_sync(codec, 10))
    assert [bytes(f.data) for f in out] == [_cmd_bytes(10, -0.5 + 2.0)]
    att.see(codec.encode("ECU_AccelCmd_3", {"AccelCmd": 0.75}, counter=10))  # the real one of step 10
    assert [bytes(f.data) for f in att.see(_sync(codec, 11))] == [_cmd_bytes(11, 2.75)]


def test_an_offset_spoof_of_a_v2v_forward_follows_it_with_its_counter_and_other_signals():
    codec = _codec()
    att = _attacker(codec, AttackSpec(0, "spoof", "V2V_Rx_2_3", 10, 20, offset=(("Accel", -3.0),)))
    att.see(_sync(codec, 12))
    real = codec.encode("V2V_Rx_2_3", {"Position": 100.0, "Accel": 0.25}, counter=12)
    out = att.see(real)
    assert len(out) == 1 and out[0].arbitration_id == real.arbitration_id
    data = bytes(out[0].data)
    # the real frame's position (bytes 2-5, int32 LE x 0.01) and counter, Accel 0.25 - 3 = -2.75 (int16 x 0.001)
    assert data[1:6] == bytes(real.data)[1:6]
    assert int.from_bytes(data[6:8], "little", signed=True) == -2750
    assert data[0] == _p02(data, 0x80 + 2)  # E2EDataID of the BSM of vehicle 2, forwarded


def test_a_sensor_spoof_belongs_to_the_step_its_sim_sync_opens():
    """The plant sends PLANT_Radar_i before SIM_Sync(k): a radar frame seen after SIM_Sync(k-1)
    is step k's."""
    codec = _codec()
    att = _attacker(codec, AttackSpec(0, "spoof", "PLANT_Radar_2", 10, 12, values=(("Range", 3.0),)))
    radar = codec.encode("PLANT_Radar_2", {"Range": 20.0, "RangeRate": 0.5, "Valid": 1})
    forged = []
    for k in range(8, 14):
        forged.append(len(att.see(radar)))  # step k's radar ...
        att.see(_sync(codec, k))  # ... then its SIM_Sync
    assert forged == [0, 0, 1, 1, 0, 0]


def test_nothing_is_sent_outside_the_window():
    codec = _codec()
    att = _attacker(codec, AttackSpec(0, "spoof", "ECU_AccelCmd_3", 10, 20, values=(("AccelCmd", 1.0),)),
                    AttackSpec(1, "spoof", "V2V_Rx_1_3", 15, 16, values=(("Accel", 1.0),)))
    sent = {}
    for k in range(0, 30):
        n = len(att.see(_sync(codec, k)))
        n += len(att.see(codec.encode("ECU_AccelCmd_3", {"AccelCmd": 0.1}, counter=k)))
        n += len(att.see(codec.encode("V2V_Rx_1_3", {"Position": 10.0, "Accel": 0.2}, counter=k)))
        sent[k] = n
    assert {k for k, n in sent.items() if n} == set(range(10, 20))
    assert sent[15] == 2 and att.counts == {0: 10, 1: 1}


def test_a_replay_resends_the_bytes_of_n_steps_earlier_with_their_sec_frame():
    codec = _codec(sec=True)
    att = _attacker(codec, AttackSpec(0, "replay", "ECU_AccelCmd_3", 20, 24, steps_back=16), protected=SECURED)
    real, sec = {}, {}
    for k in range(0, 24):
        out = att.see(_sync(codec, k))
        if k < 20:
            assert out == []
        else:  # exactly what was on the bus 16 steps before: the command and the SEC frame linked to it
            assert [(f.arbitration_id, bytes(f.data)) for f in out] == [(0x103, real[k - 16]), (0x143, sec[k - 16])]
            assert codec.decode(out[0]).counter == k % 16  # 16 steps back: the counter matches again
        real[k] = bytes(codec.encode("ECU_AccelCmd_3", {"AccelCmd": 0.01 * k}, counter=k).data)
        sec[k] = bytes([real[k][0], k, 0, 1, 2, 3, 4, 5])  # link = byte 0 of the command
        att.see(can.Message(arbitration_id=0x103, data=real[k], is_extended_id=False))
        att.see(can.Message(arbitration_id=0x143, data=sec[k], is_extended_id=False))
    assert att.counts == {0: 8}


def test_a_replay_of_fewer_steps_than_the_counter_cycle_carries_a_stale_counter():
    codec = _codec()
    att = _attacker(codec, AttackSpec(0, "replay", "ECU_AccelCmd_3", 10, 11, steps_back=5))
    for k in range(0, 10):
        att.see(_sync(codec, k))
        att.see(codec.encode("ECU_AccelCmd_3", {"AccelCmd": 0.5}, counter=k))
    (out,) = att.see(_sync(codec, 10))
    assert codec.decode(out).counter == 5 and codec.decode(out).e2e_ok


def test_a_forged_sec_frame_links_the_forgery_and_carries_the_step_and_a_seeded_mac():
    codec = _codec(sec=True)
    spec = AttackSpec(0, "spoof", "ECU_AccelCmd_3", 0, None, values=(("AccelCmd", 1.0),))
    a, b = _attacker(codec, spec, protected=SECURED), _attacker(codec, spec, protected=SECURED)
    out = a.see(_sync(codec, 300))
    assert [f.arbitration_id for f in out] == [0x103, 0x143]
    sec = bytes(out[1].data)
    assert sec[0] == out[0].data[0] and sec[1:3] == (300).to_bytes(2, "little") and len(sec) == 8
    assert [bytes(f.data) for f in b.see(_sync(codec, 300))] == [bytes(f.data) for f in out]  # seeded
    quiet = _attacker(codec, AttackSpec(0, "spoof", "ECU_AccelCmd_3", 0, None, values=(("AccelCmd", 1.0),),
                                        sec_frame=False), protected=SECURED)
    assert [f.arbitration_id for f in quiet.see(_sync(codec, 300))] == [0x103]
    # a run without authentication: no SEC frame, though the DBC defines one
    assert [f.arbitration_id for f in _attacker(codec, spec).see(_sync(codec, 300))] == [0x103]


def test_the_bus_off_attack_destroys_every_attempt_of_the_victim_in_its_window():
    codec = _codec()
    att = _attacker(codec, AttackSpec(4, "bus_off_attack", "ECU_AccelCmd_3", 2, 3), period=1000)
    cmd = codec.encode("ECU_AccelCmd_3", {"AccelCmd": 0.0}, counter=0)
    other = codec.encode("ECU_AccelCmd_2", {"AccelCmd": 0.0}, counter=0)
    assert att.error_bit("ECU_3", cmd, 1, 1999) is None
    assert att.error_bit("ECU_3", cmd, 1, 2000) == ATTACK_BIT[False] == 19  # the first data bit
    assert att.error_bit("ECU_3", cmd, 7, 2999) == 19
    assert att.error_bit("ECU_2", other, 1, 2500) is None
    assert att.error_bit("ECU_3", cmd, 1, 3000) is None
    assert att.counts == {4: 2}


# ---- the scenario --------------------------------------------------------------------------


def _sc(faults, **changes):
    return testing.scenario(NGSIM, duration=20.0, faults=faults, **changes)


CAN = {"bus": {"medium": "can", "interface": "hub"}}


@pytest.mark.parametrize("fault,changes,error", [
    ({"kind": "spoof", "message": "ECU_AccelCmd_12", "values": {"AccelCmd": 1.0}}, {},
     "faults.0.message: 'ECU_AccelCmd_12' is not a message of the platoon (followers: 9)"),
    ({"kind": "spoof", "message": "ECU_AccelCmd_3", "values": {"AccelCmd": 40.0}}, {},
     "faults.0.values.AccelCmd: 40 is outside the signal's range -32.768 .. 32.767"),
    ({"kind": "spoof", "message": "V2V_Rx_2_3", "values": {"Speed": 1.0}}, {},
     "faults.0.values: 'Speed' is not a signal of V2V_Rx_2_3"),
    ({"kind": "replay", "message": "ECU_Status_3"}, {}, "faults.0.message: ECU_Status_3 cannot be replayed"),
    ({"kind": "falsify", "message": "V2V_Rx_2_3", "offset": {"Accel": 1.0}}, {},
     "faults.0.message: V2V_Rx_2_3 is not a BSM"),
    ({"kind": "dos_flood", "steps": 5}, {}, "faults.0: dos_flood needs bus.medium: can"),
    ({"kind": "bus_off_attack", "message": "ECU_AccelCmd_3", "steps": 5}, {},
     "faults.0: bus_off_attack needs bus.medium: can"),
    ({"kind": "bus_off_attack", "message": "ECU_AccelCmd_3", "steps": 5}, {**CAN, "timing": {"mode": "realtime"}},
     "faults.0: bus_off_attack needs timing.mode lockstep"),
])
def test_attacks_are_checked_with_one_line(fault, changes, error):
    with pytest.raises(ScenarioError) as exc:
        _sc([{**fault, "at_step": 10}], **changes)
    assert error in str(exc.value) and "\n" not in str(exc.value)


# ---- effects without a defence (the twin; equal to `up`, tests/test_attack_up.py) ----------

K0 = 60  # every attack starts at 6 s


def _run(sc):
    twin = Twin(sc)
    twin.step_to(twin.steps)
    return twin.result(), twin


@pytest.fixture(scope="module")
def clean():
    return _run(_sc([], channel={"loss": {"model": "perfect"}}))[0]


def test_a_command_spoof_is_applied_and_the_real_command_is_its_conflict(clean):
    # 2.5 m/s^2: exactly representable (raw 2500) and inside the actuator limits (-9 .. 3)
    r, _ = _run(_sc([{"kind": "spoof", "message": "ECU_AccelCmd_3", "values": {"AccelCmd": 2.5},
                      "at_step": K0, "steps": 30}], channel={"loss": {"model": "perfect"}}))
    assert (r.a[K0:K0 + 30, 3] == 2.5).all()
    assert np.array_equal(r.a[:K0], clean.a[:K0]) and np.array_equal(r.x[:K0], clean.x[:K0])
    conflicts = [e for e in r.events if e["event"] == "command_conflict"]
    assert [(e["step"], e["vehicle"], e["applied"]) for e in conflicts] == [(k, 3, 2.5) for k in range(K0, K0 + 30)]
    assert conflicts[0]["ignored"] == clean.u[K0, 3]  # the real ECU's command of the first step
    assert not (r.a[K0 + 30:, 3] == 2.5).all()  # the ECU's own commands again after the window


def test_a_v2v_spoof_changes_what_the_victim_feeds_forward_from_the_next_step(clean):
    r, _ = _run(_sc([{"kind": "spoof", "message": "V2V_Rx_2_3", "offset": {"Accel": -3.0}, "at_step": K0,
                      "steps": 30}], channel={"loss": {"model": "perfect"}}))
    # the forged forward of step K0 is used at K0 + 1: ECU 3's commands equal up to K0, then differ
    assert np.array_equal(r.u[:K0 + 1, 3], clean.u[:K0 + 1, 3])
    assert r.u[K0 + 1, 3] < clean.u[K0 + 1, 3]
    assert np.array_equal(r.u[:K0 + 1], clean.u[:K0 + 1])


def test_a_replay_of_16_steps_is_applied(clean):
    r, twin = _run(_sc([{"kind": "replay", "message": "ECU_AccelCmd_3", "steps_back": 16, "at_step": K0,
                         "steps": 16}], channel={"loss": {"model": "perfect"}}))
    # inside the window the plant applies the command of 16 steps before (all from before the window)
    assert np.array_equal(r.a[K0:K0 + 16, 3], clean.u[K0 - 16:K0, 3])
    assert np.array_equal(r.a[:K0], clean.a[:K0])
    assert [e["step"] for e in r.events if e["event"] == "command_conflict"] == list(range(K0, K0 + 16))
    assert twin.attacker is not None and twin.attacker.counts == {0: 16}


def test_a_replay_of_5_steps_is_stale_and_changes_nothing(clean):
    r, twin = _run(_sc([{"kind": "replay", "message": "ECU_AccelCmd_3", "steps_back": 5, "at_step": K0,
                         "steps": 16}], channel={"loss": {"model": "perfect"}}))
    for name in ("x", "v", "a", "u", "mode", "alpha", "beta"):
        assert np.array_equal(getattr(r, name), getattr(clean, name)), name
    assert r.counters["stale_commands"] == 16 and twin.attacker is not None and twin.attacker.counts == {0: 16}
    assert not [e for e in r.events if e["event"] == "command_conflict"]


def test_a_dos_flood_on_the_can_medium_starves_every_command():
    sc = testing.scenario(NGSIM, duration=10.0, faults=[{"kind": "dos_flood", "at_step": K0, "steps": 10}], **CAN)
    r, twin = _run(sc)
    # ID 0x000 wins every arbitration: no command of the window reaches the plant
    assert np.isnan(r.u[K0:K0 + 10, 1:]).all() and not np.isnan(r.u[:K0, 1:]).any()
    missing = [(e["step"], e["vehicle"]) for e in r.events if e["event"] == "command_missing"]
    decel = [(e["step"], e["vehicle"]) for e in r.events if e["event"] == "fallback_decel"]
    assert missing == [(K0, i) for i in range(1, 10)]
    assert decel == [(K0 + 3, i) for i in range(1, 10)]  # hold_s 0.3 s: 3 steps held, then braking
    # the flood: 8 zero bytes at 0x000 back to back for 1 s (500,000 bit times) of frames of L bits
    L = exact_frame_bits(0x000, False, bytes(8))
    assert twin.attacker is not None and abs(twin.attacker.counts[0] - 500_000 / L) <= 2


def test_a_bus_off_attack_takes_the_victim_off_after_32_attempts():
    sc = testing.scenario(NGSIM, duration=8.0, **CAN,
                          faults=[{"kind": "bus_off_attack", "message": "ECU_AccelCmd_3", "at_step": K0, "steps": 2}])
    eng = FrameEngine(sc)
    eng.step_to(K0 + 1)
    states = [(e["step"], e["node"], e["state"], e["tec"]) for e in eng.can_events]
    # TEC + 8 per destroyed attempt: passive at the 16th (128), bus-off at the 32nd (256 > 255)
    assert states[:2] == [(K0, "ECU_3", "passive", 128), (K0, "ECU_3", "bus_off", 256)]
    assert eng.attacker is not None and eng.attacker.counts == {0: 32}
    eng.step_to(K0 + 3)  # recovered (128 x 11 recessive bits), attacked again in the next step
    assert [(k, st) for k, n, st, _ in states[2:3]] == [(K0, "active")]
    assert ("bus_off", K0 + 1) in [(e["state"], e["step"]) for e in eng.can_events]
    assert eng.attacker.counts == {0: 64}


def test_an_attack_injected_into_the_twin_equals_the_same_attack_in_the_scenario():
    """ecusim.testing's twin: a spoof injected while paused acts as if it had been listed."""
    listed = [{"kind": "spoof", "message": "ECU_AccelCmd_2", "values": {"AccelCmd": -1.0}, "at_step": 40, "steps": 5},
              {"kind": "replay", "message": "ECU_AccelCmd_3", "steps_back": 16, "at_step": 50, "steps": 5}]
    for bus in ({}, CAN):
        ref, _ = _run(testing.scenario(NGSIM, duration=6.0, faults=listed, **bus))
        twin = Twin(testing.scenario(NGSIM, duration=6.0, faults=listed[:1], **bus))
        twin.step_to(30)
        twin.inject(listed[1])
        twin.step_to(twin.steps)
        got = twin.result()
        assert np.array_equal(got.a, ref.a) and got.events == ref.events and got.counters == ref.counters
