"""examples/python_ecu: an ECU outside the project (python-can's stock socketcand client, cantools,
the DBC) as follower 3 gives the built-in ECU's trajectory.csv, byte for byte.

The unit tests check the example's pieces against a second method: its E2E CRC against a bitwise
CRC-8 written from the AUTOSAR profile 2 definition (anchored on the catalogue's check value),
its frames against the project's codec, its fail-safe application against ecu.logic on random
sensor sequences with lost and invalid frames. The integration tests run it over real processes
and the real hub and compare the run with the twin."""

import importlib.util
import json
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
import yaml
from conftest import up_with_outside

from bus.codec import Codec
from bus.protocol import MODE_CHOICES
from bus.timing import Lockstep, Realtime
from ecu.controller import ControllerParams
from ecu.logic import EcuLogic, FailSafeParams

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "platoon.dbc"
EXAMPLE = ROOT / "examples" / "python_ecu" / "cacc_ecu.py"
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
CLI = [sys.executable, "-m", "ecusim.cli"]


def _example():
    spec = importlib.util.spec_from_file_location("cacc_ecu", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["cacc_ecu"] = mod  # (dataclasses look their module up there)
    spec.loader.exec_module(mod)
    return mod


ex = _example()


# ---- the pieces, against a second method ------------------------------------------------------


def crc8_profile2(data: bytes) -> int:
    """CRC-8 of AUTOSAR E2E profile 2, bit by bit: polynomial 0x2F, init 0xFF, not reflected,
    final XOR 0xFF."""
    r = 0xFF
    for b in data:
        r ^= b
        for _ in range(8):
            r = ((r << 1) ^ 0x2F) & 0xFF if r & 0x80 else (r << 1) & 0xFF
    return r ^ 0xFF


def test_bitwise_crc_has_the_catalogued_check_value():
    # CRC-8/AUTOSAR in the CRC catalogue (reveng): check = 0xDF for b"123456789"
    assert crc8_profile2(b"123456789") == 0xDF


def test_example_frames_carry_the_profile2_crc_and_counter():
    db = ex.cantools.database.load_file(str(DBC))
    frames = ex.Frames(db, 3)
    rng = random.Random(7)
    # E2EDataID of ECU_AccelCmd_i is i, of V2V_BSM_j 0x80 + j (bus/protocol.py, the DBC's attributes)
    assert frames.data_id["ECU_AccelCmd_3"] == 3 and frames.data_id["V2V_BSM_3"] == 0x83
    assert frames.data_id["V2V_Rx_2_3"] == 0x82 and frames.data_id["V2V_Rx_1_3"] == 0x81  # the sender's
    assert "ECU_Status_3" not in frames.data_id  # counter, no CRC
    for _ in range(200):
        k = rng.randrange(0, 1 << 20)
        cmd = frames.encode("ECU_AccelCmd_3", {"AccelCmd": rng.uniform(-5, 5)}, k)
        bsm = frames.encode("V2V_BSM_3", {"Position": rng.uniform(-1e4, 1e4), "Accel": rng.uniform(-5, 5)}, k)
        for name, msg, data_id in (("ECU_AccelCmd_3", cmd, 3), ("V2V_BSM_3", bsm, 0x83)):
            data = bytes(msg.data)
            assert data[1] & 0x0F == k % 16  # the alive counter: low nibble of byte 1
            assert data[0] == crc8_profile2(data[1:] + bytes([data_id]))
            assert frames.e2e_ok(name, data)
            flipped = bytearray(data)
            flipped[rng.randrange(1, len(data))] ^= 1 << rng.randrange(8)
            assert not frames.e2e_ok(name, bytes(flipped))


def test_example_frames_equal_the_codecs():
    codec = Codec.load(DBC)
    frames = ex.Frames(ex.cantools.database.load_file(str(DBC)), 3)
    rng = random.Random(11)
    for _ in range(300):
        k = rng.randrange(0, 1 << 20)
        big = rng.random() < 0.2  # beyond the signals' ranges: both saturate
        u = rng.uniform(-50, 50) if big else rng.uniform(-5, 5)
        values = {
            "V2V_BSM_3": {"Position": rng.uniform(-3e7, 3e7) if big else rng.uniform(-1e4, 1e4), "Accel": u},
            "ECU_AccelCmd_3": {"AccelCmd": u},
            "ECU_Status_3": {"Mode": rng.choice([0, 1, 2, 3, 7]), "Alpha": rng.randrange(2), "Beta": rng.randrange(2),
                             "SpacingError": rng.uniform(-500, 500) if big else rng.uniform(-5, 5),
                             "RejectedFrames": rng.randrange(256), "Step": k & 0xFFFF,
                             "RadarHold": rng.randrange(2), "EgoHold": rng.randrange(2), "Transfer": rng.randrange(2),
                             "Distrust": rng.randrange(2)},
        }
        for name, vals in values.items():
            assert bytes(frames.encode(name, vals, k).data) == bytes(codec.encode(name, vals, counter=k).data), name
        q = frames.quantizer("ECU_AccelCmd_3", "AccelCmd")
        assert q(u) == codec.quantizer("ECU_AccelCmd_3", "AccelCmd")(u)


@pytest.mark.parametrize(("policy", "discretisation"), [("dift", "exact"), ("fift", "exact"), ("dift", "literal")])
def test_example_application_equals_ecu_logic(policy, discretisation):
    # the same random sequence of sensor frames (some lost, some invalid), V2V accelerations (some
    # missing) and applied accelerations (mostly the last command, sometimes not: a lost command)
    # through both; every output must be the same float
    codec = Codec.load(DBC)
    q = codec.quantizer("ECU_AccelCmd_3", "AccelCmd")
    w = {"CACC1": 0.8, "CACC2": 0.8, "CACC3": 0.9, "ACC": 1.45}
    ref = EcuLogic(ControllerParams(policy=policy, discretisation=discretisation, L=7.0), FailSafeParams(), 3, q)
    app = ex.Application(ex.ControllerParams(w=w, policy=policy, discretisation=discretisation, L=7.0),
                         ex.FailSafeParams(), 3, q)
    rng = random.Random(3)
    x, v, faults = 0.0, 20.0, 0
    for k in range(3000):
        lost = k % 400 > 380  # a long outage: hold, then FAULT, then the transfer back
        radar = None if lost or rng.random() < 0.05 else (rng.uniform(5, 40), rng.uniform(-2, 2),
                                                         0 if rng.random() < 0.05 else 1)
        applied = ref.u_sent if ref.u_sent is not None and rng.random() < 0.95 else rng.uniform(-3, 3)
        x += v * 0.1
        v = max(0.0, v + rng.uniform(-0.2, 0.2))
        ego = None if (k % 700 > 690 or rng.random() < 0.05) else (x, v, applied)
        a1 = None if rng.random() < 0.2 else rng.uniform(-3, 3)
        a2 = None if rng.random() < 0.3 else rng.uniform(-3, 3)
        want = ref.step(k, radar, ego, a1, a2)
        got = app.step(k, radar, ego, a1, a2)
        assert (got.u, got.mode, got.alpha, got.beta, got.e, got.flags, got.position) == \
            (want.u, MODE_CHOICES[want.mode], want.alpha, want.beta, want.e, want.flags, want.position), k
        faults += want.mode == 7
    assert faults > 20  # the FAULT branch ran


@pytest.mark.parametrize("speedup", [None, 1.0, 4.0])
def test_example_timing_equals_bus_timing(speedup):
    # freshness and the next tick, lockstep (None) and real time, against bus.timing on random inputs
    ref = Lockstep() if speedup is None else Realtime(period_s=0.1 / speedup)
    mine = ex.Timing() if speedup is None else ex.Timing(realtime=True, period_s=0.1 / speedup)
    rng = random.Random(5)
    for _ in range(20000):
        k, counter = rng.randrange(1, 5000), rng.randrange(16)
        age, used = rng.uniform(-0.05, 0.4), rng.choice([None, rng.randrange(16)])
        assert mine.fresh(counter, k, age, used) == ref.v2v_fresh(counter, k, age, used)
        last, elapsed = rng.randrange(0, 5000), rng.uniform(0, 1.0)
        nxt = last + rng.randrange(-2, 40)
        assert mine.next_step(nxt, last, elapsed) == ref.next_step(nxt, last, elapsed)


def test_example_takes_fresh_frames_and_refuses_what_the_built_in_ecu_refuses():
    codec = Codec.load(DBC)
    frames = ex.Frames(ex.cantools.database.load_file(str(DBC)), 3)
    q = frames.quantizer("ECU_AccelCmd_3", "AccelCmd")
    w = {"CACC1": 0.8, "CACC2": 0.8, "CACC3": 0.9, "ACC": 1.45}
    ecu = ex.Ecu(frames, ex.Application(ex.ControllerParams(w=w), ex.FailSafeParams(), 3, q), ex.Timing())
    rx_2_3 = 0x480 + 2 * 3 + (3 - 2 - 1)  # V2V_Rx_src_dst = 0x480 + 2 dst + (dst - src - 1)

    def sync(k, applied=0.0):
        ecu.handle(codec.encode("PLANT_Radar_3", {"Range": 20.0, "RangeRate": 0.0, "Valid": 1}))
        ecu.handle(codec.encode("PLANT_Ego_3", {"Position": 0.0, "Speed": 15.0, "Accel": applied}))
        return ecu.handle(codec.encode("SIM_Sync", {"Step": k}))

    def v2v(counter):
        bsm = codec.encode("V2V_BSM_2", {"Position": 10.0, "Accel": 0.5}, counter=counter)
        ecu.handle(can.Message(arbitration_id=rx_2_3, data=bsm.data, is_extended_id=False))

    out = sync(0)
    assert [f.arbitration_id for f in out] == [0x403, 0x103, 0x603]  # BSM, command, status, in that order
    u0 = codec.decode(out[1]).signals["AccelCmd"]
    v2v(0)
    out = sync(1, u0)  # fresh: counter 0 = that of step k-1
    status = codec.decode(out[2]).signals
    assert (status["Alpha"], status["Mode"], status["Counter"], status["Step"]) == (1, 1, 1, 1)  # CACC2
    u1 = codec.decode(out[1]).signals["AccelCmd"]
    # lockstep takes only SIM_Sync(k + 1); a refused one leaves the step's sensor frames waiting, so
    # the second radar and ego frames count as duplicates (the last one is used)
    assert sync(1, u1) == [] and sync(3, u1) == [] and ecu.refused == {"step": 2, "duplicate": 2}
    v2v(0)  # counter 0 at step 2: stale
    status = codec.decode(sync(2, u1)[2]).signals
    assert (status["Alpha"], status["Mode"], status["RejectedFrames"]) == (0, 3, 1)  # ACC, one frame rejected
    bad = bytearray(codec.encode("V2V_BSM_2", {"Position": 10.0, "Accel": 0.5}, counter=2).data)
    bad[7] ^= 0x10
    ecu.handle(can.Message(arbitration_id=rx_2_3, data=bad, is_extended_id=False))  # counter right, CRC wrong
    status = codec.decode(sync(3, codec.decode(out[1]).signals["AccelCmd"])[2]).signals
    assert (status["Alpha"], status["RejectedFrames"]) == (0, 1)
    ecu.handle(can.Message(arbitration_id=0x203, data=b"\x00\x01", is_extended_id=False))  # not the DBC's length
    assert ecu.refused["length"] == 1
    assert ecu.handle(codec.encode("SIM_Sync", {"Step": 0xFFFFFFFF})) == [] and ecu.ended


# ---- over real processes ---------------------------------------------------------------------


def _scenario(tmp_path, duration=None, faults=None):
    data = yaml.safe_load((ROOT / "scenarios" / "ngsim.yaml").read_text())
    data["leader"]["profile"] = str(ROOT / "scenarios" / "data" / "ngsim_i80_leader.csv")
    data["dbc"] = str(DBC)
    if duration is not None:
        data["duration"] = duration
    if faults is not None:
        data["faults"] = faults
        data["controller"]["L"] = 7.0  # as the fault scenarios: a 2 m gap at standstill
    path = tmp_path / "scenario.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _run_with_example(scenario: Path, out: Path, vehicle: int, *example_args: str):
    """`ecu-sim up SCENARIO --external ecu<vehicle>` with the example started on the supervisor's
    `connect to socketcand HOST:PORT channel CH` line; up and the example must end well (the
    end-of-run SIM_Sync ends the example). Every process is killed at the end (conftest)."""

    def start(host, port, channel):
        return subprocess.Popen([sys.executable, str(EXAMPLE), "--host", host, "--port", str(port),
                                 "--channel", channel, "--vehicle", str(vehicle), "--stats", *example_args],
                                cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    t0 = time.monotonic()
    up, (example,) = up_with_outside(scenario, out, start, "--external", f"ecu{vehicle}", timeout=120)
    wall = time.monotonic() - t0
    _, err = example.communicate(timeout=10)
    assert up.returncode == 0, up.stderr
    assert example.returncode == 0, err
    return up, err, wall


def _twin(scenario: Path, out: Path) -> bytes:
    proc = subprocess.run(CLI + ["twin", str(scenario), "--out", str(out), "--no-figures"], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return (out / "trajectory.csv").read_bytes()


def _modes(trajectory: bytes, vehicle: int) -> set[str]:
    rows = trajectory.decode().splitlines()
    col = rows[0].split(",").index("mode")
    return {r.split(",")[col] for r in rows[1:] if r.split(",")[1] == str(vehicle)}


def _external(out: Path, steps: int, rejected: int = 0) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["steps"] == steps
    assert summary["rejected_commands"] == rejected and summary["stale_commands"] == 0
    ext = summary["external"]
    assert ext["nodes"] == ["ecu3"] and ext["late_steps"] == 0 and ext["late"] == {"ecu3": 0}  # every step in time
    assert len(ext["connected"]) == 1 and "ecu3" not in summary["run"]["processes"]
    return summary


def test_example_as_ecu3_gives_the_twins_trajectory(tmp_path):
    # the paper's run (scenarios/ngsim.yaml, the whole 240 s): the lossy channel takes ECU 3
    # through every mode, and every later follower depends on what it sent
    sc = _scenario(tmp_path)
    up, err, wall = _run_with_example(sc, tmp_path / "up", 3)
    got = (tmp_path / "up" / "trajectory.csv").read_bytes()
    want = _twin(sc, tmp_path / "twin")
    assert _modes(want, 3) == {"CACC1", "CACC2", "CACC3", "ACC"}
    assert got == want
    assert "device under test ecu3: connect to socketcand 127.0.0.1:" in up.stdout
    assert "device under test ecu3: answered 2400 of 2400 steps in time" in up.stdout
    assert "end of run after 2400 steps; 0 V2V frames rejected" in err
    _external(tmp_path / "up", 2400)
    print(f"up with the example as ECU 3: {wall:.1f} s wall; {err.strip().splitlines()[-1]}")


def test_example_fail_safe_rules_give_the_twins_trajectory(tmp_path):
    # faults carried out by the plant, the channel and other ECUs, none by the example itself (the
    # supervisor refuses faults that act in an outside node): ECU 3 dead-reckons its radar, goes to
    # FAULT and brakes, ramps back (transfer), rejects corrupted V2V, loses a link, takes noisy radar
    faults = [
        {"kind": "radar_dropout", "vehicle": 3, "start": 5.0, "duration": 2.0},  # hold, FAULT, transfer
        {"kind": "frame_corrupt", "message": "V2V_BSM_2", "start": 16.0, "duration": 1.0},  # E2E reject
        {"kind": "link_down", "src": 1, "dst": 3, "start": 18.0, "duration": 2.0},
        {"kind": "radar_noise", "vehicle": 3, "start": 22.0, "duration": 5.0},
        {"kind": "radar_dropout", "vehicle": 3, "start": 30.0, "duration": 0.3},  # hold only
        {"kind": "frame_corrupt", "message": "ECU_AccelCmd_4", "start": 33.0, "duration": 0.5},
        {"kind": "frame_drop", "message": "PLANT_Ego_3", "start": 36.0, "duration": 0.3},  # ego hold
    ]
    sc = _scenario(tmp_path, duration=40.0, faults=faults)
    _, err, _ = _run_with_example(sc, tmp_path / "up", 3, "--L", "7")
    got = (tmp_path / "up" / "trajectory.csv").read_bytes()
    want = _twin(sc, tmp_path / "twin")
    assert "FAULT" in _modes(want, 3)
    assert got == want
    # V2V_BSM_2 corrupted for 10 steps: ECU 3 rejects its forward on each of them when delivered (the
    # channel forwards it unchanged); the twin records one v2v_rejected event per step with a rejection
    events = [json.loads(line) for line in (tmp_path / "twin" / "events.jsonl").read_text().splitlines()]
    ecu3 = [e for e in events if e.get("vehicle") == 3]
    assert {"radar_hold_on", "radar_hold_off", "ego_hold_on", "ego_hold_off", "transfer_on", "transfer_off"} <= {
        e["event"] for e in ecu3}
    rejected = sum(e["frames"] for e in ecu3 if e["event"] == "v2v_rejected")
    assert 0 < rejected <= 10 and f"{rejected} V2V frames rejected" in err
    _external(tmp_path / "up", 400, rejected=5)  # ECU 4's corrupted commands, 0.5 s


# ---- docs/device-under-test.md says what the DBC and the example say --------------------------

DOC = ROOT / "docs" / "device-under-test.md"


def test_doc_frame_tables_are_the_dbcs():
    spec = importlib.util.spec_from_file_location("frame_table", ROOT / "examples" / "python_ecu" / "frame_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = DOC.read_text()
    begin, end = "<!-- frame-table vehicle=3 -->\n", "<!-- end frame-table -->"
    section = text[text.index(begin) + len(begin):text.index(end)]
    assert section == mod.frame_tables(ex.cantools.database.load_file(str(DBC)), 3)


def test_doc_worked_e2e_examples():
    # raw values by hand: -1.25 / 0.001 = -1250 = 0xFB1E; 123.45 / 0.01 = 12345 = 0x3039; 0.5 / 0.001 = 500 = 0x01F4,
    # little-endian; counters 5 and 21 mod 16 = 5; the CRC bytes from the bitwise CRC over bytes 1.. + DataID
    cmd = bytes([0x05, 0x1E, 0xFB])
    bsm = bytes([0x05, 0x39, 0x30, 0x00, 0x00, 0xF4, 0x01])
    assert crc8_profile2(cmd + b"\x03") == 0x85 and crc8_profile2(bsm + b"\x83") == 0x08
    frames = ex.Frames(ex.cantools.database.load_file(str(DBC)), 3)
    assert bytes(frames.encode("ECU_AccelCmd_3", {"AccelCmd": -1.25}, 5).data) == b"\x85" + cmd
    assert bytes(frames.encode("V2V_BSM_3", {"Position": 123.45, "Accel": 0.5}, 21).data) == b"\x08" + bsm
    text = DOC.read_text()
    assert "`103#85051EFB`" in text and "`403#080539300000F401`" in text
