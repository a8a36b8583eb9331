"""Authentication in the engines: the cores sign and verify real frames (bus/secoc.py); a
fault-free run is unchanged by it, a corrupted frame fails its MAC instead of its CRC with the same
reaction, a forged frame that comes first is not taken, and `ecu-sim up` equals the twin."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest
from test_up import _scenario, _twin, _up

from bus import secoc
from bus.codec import Codec
from bus.sniffer import Decoder
from ecu.node import EcuCore
from ecusim import params, testing
from ecusim.engine import FrameEngine, run_frames
from ecusim.metrics import summary, trajectory_csv
from ecusim.twin import run_twin

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"
ON = {"enabled": True}


def test_a_fault_free_ngsim_run_is_the_same_with_authentication():
    """The whole 240 s NGSIM run on the frame engine, every command and V2V frame signed and
    verified, equals the twin without authentication; the bus carries one SEC frame more per
    command, BSM and forward."""
    off = testing.scenario(NGSIM)
    on = testing.scenario(NGSIM, security=ON)
    codec = Codec.load(off.dbc)
    plain = run_twin(off, codec)
    engine = FrameEngine(on, codec)
    engine.step_to(engine.steps)
    signed = engine.result()
    assert trajectory_csv(signed) == trajectory_csv(plain)
    assert (signed.delivered == plain.delivered).all() and signed.events == plain.events
    assert signed.counters == {**plain.counters, "mac_rejected_commands": 0, "mac_rejected_v2v": {}}
    n, steps, delivered = on.platoon.followers, engine.steps, int(plain.delivered.sum())
    # per step (test_engines): 2N sensors + leader BSM + sync, 3N ECU frames, forwards + CHAN_Done;
    # with SecOC: SEC_BSM_0, N SEC_BSM_i + N SEC_AccelCmd_i, a SEC_Rx per forward
    assert engine.frames == steps * (2 * n + 2 + 3 * n + 1) + delivered + steps * (1 + 2 * n) + delivered
    assert summary(run_twin(on, codec))["security"] == {
        "profile": "cmac40-fv16", "messages": ["ECU_AccelCmd", "V2V_BSM"], "window_steps": 0,
        "mac_rejected_commands": 0, "mac_rejected_v2v": {}}


def _faulty(security: dict | None):
    faults = [{"kind": "frame_corrupt", "message": "ECU_AccelCmd_3", "at_step": 50, "steps": 20},
              {"kind": "frame_corrupt", "message": "V2V_BSM_2", "at_step": 100, "steps": 10, "bits": 2},
              {"kind": "frame_corrupt", "message": "V2V_BSM_0", "at_step": 120, "steps": 3},
              {"kind": "frame_drop", "message": "V2V_BSM_4", "at_step": 150, "steps": 5},
              {"kind": "ecu_restart", "vehicle": 5, "at_step": 170, "steps": 10},
              {"kind": "ecu_hang", "vehicle": 1, "at_step": 200, "steps": 10}]
    extra = {} if security is None else {"security": security}
    return testing.scenario(NGSIM, duration=25.0, platoon={"followers": 6}, controller={"L": 7.0},
                            channel={"loss": {"model": "perfect"}}, faults=faults, **extra)


def test_with_faults_a_mac_rejection_replaces_each_crc_rejection_and_nothing_else_changes():
    """Corruption acts on the wire, after signing: a corrupted command or BSM fails its MAC (SecOC
    checks before E2E), and is treated as the E2E check would have: the same trajectory, the same
    events but mac_reject for crc_reject. The twin equals the frame engine with authentication."""
    codec = Codec.load(ROOT / "dbc" / "platoon.dbc")
    plain = run_twin(_faulty(None), codec)
    signed = run_twin(_faulty(ON), codec)
    framed = run_frames(_faulty(ON), codec)
    assert trajectory_csv(signed) == trajectory_csv(framed) == trajectory_csv(plain)
    assert signed.events == framed.events and signed.counters == framed.counters
    crc = [e for e in plain.events if e["event"] == "crc_reject"]
    mac = [e for e in signed.events if e["event"] == "mac_reject"]
    assert [e["step"] for e in crc] == list(range(50, 70))
    assert mac == [{**e, "event": "mac_reject", "frames": 1} for e in crc]
    assert [e for e in signed.events if e["event"] != "mac_reject"] == [
        e for e in plain.events if e["event"] != "crc_reject"]
    assert signed.counters["mac_rejected_commands"] == 20 and signed.counters["crc_rejected_commands"] == 0
    # V2V: BSM_2 corrupted in steps 100..109 is rejected at 101..110 by ECU 3 (hop 1) and ECU 4
    # (hop 2); the leader's BSM (120..122) by ECUs 1 and 2; no other frame fails
    assert signed.counters["mac_rejected_v2v"] == {"ecu1": 3, "ecu2": 3, "ecu3": 10, "ecu4": 10}
    v2v = sorted((e["step"], e["vehicle"]) for e in signed.events if e["event"] == "v2v_rejected")
    assert v2v == sorted([(k, i) for k in range(101, 111) for i in (3, 4)] + [(k, i) for k in range(121, 124)
                                                                                for i in (1, 2)])


def _engine(followers: int = 3) -> FrameEngine:
    return FrameEngine(testing.scenario(NGSIM, duration=2.0, platoon={"followers": followers}, security=ON))


def test_the_plant_applies_the_authenticated_command_not_the_forgery_before_it():
    """A forged ECU_AccelCmd_2 with a valid E2E header comes first (without authentication it
    would be applied: README, foreign frames); the real one and its SEC_AccelCmd_2 follow: the
    real command is applied, the forgery is a mac_reject at the end of the step."""
    eng = _engine()
    st, codec = eng.stepper, eng.codec
    keys = params.security(eng.sc).keys
    st.begin()
    forged = codec.encode("ECU_AccelCmd_2", {"AccelCmd": 3.0}, counter=0)
    assert codec.decode(forged).e2e_ok
    real = codec.encode("ECU_AccelCmd_2", {"AccelCmd": -0.25}, counter=0)
    sec = secoc.sec_frame(codec.message("SEC_AccelCmd_2").frame_id, secoc.Authenticator(keys["ecu2"], 2),
                          bytes(real.data), 0)
    for frame in (forged, real, sec):
        st.handle(frame)
    assert st.u == [None, -0.25, None]
    st.finish()
    assert st.record.A[0, 2] == -0.25
    assert [(e["vehicle"], e["frames"]) for e in st.events if e["event"] == "mac_reject"] == [(2, 1)]
    assert st.mac_rejected_cmds == 1 and st.conflicts == 0


def test_the_ecu_takes_the_authenticated_v2v_frame_not_the_forgery_after_it():
    """ECU 2 gets V2V_Rx_1_2 of step 0, then a forged copy (Accel + 3), then the real SEC_Rx_1_2:
    it keeps the real frame, and at step 1 reports the forgery as a rejected frame with alpha = 1."""
    eng = _engine()
    codec = eng.codec
    keys = params.security(eng.sc).keys
    ecu = EcuCore(codec, eng.ctrl, 2, secoc=eng.secoc)
    ecu.handle(codec.encode("SIM_Sync", {"Step": 0}))
    real = codec.encode("V2V_Rx_1_2", {"Position": -20.0, "Accel": -0.5}, counter=0)
    forged = codec.encode("V2V_Rx_1_2", {"Position": -20.0, "Accel": 2.5}, counter=0)
    sec = secoc.sec_frame(codec.message("SEC_Rx_1_2").frame_id, secoc.Authenticator(keys["ecu1"], 0x81),
                          bytes(real.data), 0)
    for frame in (real, forged, sec):
        assert ecu.handle(frame) == []
    assert ecu.rx[1].accel == -0.5
    out = ecu.handle(codec.encode("SIM_Sync", {"Step": 1}))
    status = codec.decode(out[-1]).signals
    assert (status["Alpha"], status["RejectedFrames"]) == (1, 1)
    assert ecu.mac_rejected == 1 and ecu.refused == {"mac": 1}
    assert [codec.decode(f).name for f in out] == ["V2V_BSM_2", "SEC_BSM_2", "ECU_AccelCmd_2", "SEC_AccelCmd_2",
                                                   "ECU_Status_2"]
    # a replay of step 0's pair at step 1 (its E2E is valid) is not taken either
    for frame in (real, sec):
        ecu.handle(frame)
    assert 1 not in ecu.rx


def test_up_lockstep_equals_the_twin_with_authentication(tmp_path, no_orphans):
    """Over real processes and the real hub, keys from a key file: trajectory.csv byte for byte
    and the simulated events as the twin's, the bus log's SEC frames verify (MAC ok) but the
    corrupted ones, and no file of the run folder holds a key."""
    keys = {name: bytes([i]) * 16 for i, name in enumerate(secoc.senders(9), start=0x41)}
    key_file = tmp_path / "keys.yaml"
    key_file.write_text("".join(f"{name}: '{key.hex()}'\n" for name, key in keys.items()))
    faults = [{"kind": "frame_corrupt", "message": "ECU_AccelCmd_3", "at_step": 40, "steps": 5},
              {"kind": "frame_corrupt", "message": "V2V_BSM_2", "at_step": 60, "steps": 4}]
    sc = _scenario(tmp_path, duration=20.0, faults=faults, security={"enabled": True, "key_file": str(key_file)},
                   **{"channel.loss": {"model": "perfect"}})  # (every link delivers: the counts by hand)
    proc = _up(sc, tmp_path / "up")
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "up" / "trajectory.csv").read_bytes() == _twin(sc, tmp_path / "twin")

    def events(folder: Path) -> list[dict]:
        return [e for e in map(json.loads, (folder / "events.jsonl").read_text().splitlines()) if "t_wall" not in e]

    got = events(tmp_path / "up")
    def key(e: dict) -> str:  # (the ECUs' statuses race: the events of a step come in any order)
        return json.dumps(e, sort_keys=True)

    assert sorted(map(key, got)) == sorted(map(key, events(tmp_path / "twin")))
    assert [e["step"] for e in got if e["event"] == "mac_reject"] == list(range(40, 45))
    up_summary = json.loads((tmp_path / "up" / "summary.json").read_text())
    twin_summary = json.loads((tmp_path / "twin" / "summary.json").read_text())
    assert up_summary["security"] == twin_summary["security"] == {
        "profile": "cmac40-fv16", "messages": ["ECU_AccelCmd", "V2V_BSM"], "window_steps": 0,
        "mac_rejected_commands": 5, "mac_rejected_v2v": {"ecu3": 4, "ecu4": 4}}
    # the bus statistics name the SEC frames: one per step each (corrupted or not), 200 steps
    ids = {i["name"]: i["frames"] for ch in up_summary["bus"]["channels"].values() for i in ch["ids"]}
    assert ids["SEC_AccelCmd_3"] == ids["SEC_BSM_0"] == ids["SEC_BSM_9"] == ids["SEC_Rx_2_3"] == 200
    for folder in (tmp_path / "up", tmp_path / "twin"):
        for path in folder.iterdir():
            if path.is_file() and path.suffix in (".json", ".jsonl", ".yaml", ".csv", ".log"):
                text = path.read_text(errors="replace").lower()
                assert not any(key.hex() in text for key in keys.values()), path
    # the recorded bus log through the sniffer's decoder with the keys: MAC ok but the corrupted frames
    codec = Codec.load(ROOT / "dbc" / "platoon.dbc")
    decoder = Decoder(codec, keys)
    verdicts: dict[str, int] = {}
    failed = []
    for frame in can.LogReader(str(tmp_path / "up" / "bus.log")):
        decoder.observe(frame)
        verdict = decoder.mac_verdict(frame)
        if verdict is not None:
            verdicts[verdict] = verdicts.get(verdict, 0) + 1
            if verdict != "MAC ok":
                failed.append(codec.decode(frame).name)
    # 5 corrupted commands, 4 corrupted BSMs and their forwards to ECU 3 and ECU 4
    assert sorted(failed) == sorted(["SEC_AccelCmd_3"] * 5 + ["SEC_BSM_2", "SEC_Rx_2_3", "SEC_Rx_2_4"] * 4)
    assert verdicts["MAC ok"] > 200 * (1 + 2 * 9)


@pytest.mark.parametrize("messages", [["ECU_AccelCmd"], ["V2V_BSM"]])
def test_one_protected_message_alone(messages):
    """Only the named message gets SEC frames: the other is sent and taken as without authentication."""
    sc = testing.scenario(NGSIM, duration=3.0, platoon={"followers": 3}, security={"enabled": True,
                                                                                   "messages": messages})
    eng = FrameEngine(sc)
    ecu = eng.ecus[2]
    sent = {n for n in ecu.sends if n.startswith("SEC_")}
    assert sent == ({"SEC_AccelCmd_2"} if messages == ["ECU_AccelCmd"] else {"SEC_BSM_2"})
    assert bool(eng.stepper.verifiers) == (messages == ["ECU_AccelCmd"]) and bool(eng.channel.id_sec) == (
        messages == ["V2V_BSM"])
    eng.step_to(eng.steps)
    assert trajectory_csv(eng.result()) == trajectory_csv(run_twin(testing.scenario(
        NGSIM, duration=3.0, platoon={"followers": 3})))
