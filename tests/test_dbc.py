"""The generated platoon DBC: loads strictly, stays in sync with its generator, follows the ID plan."""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import pytest

from bus import dbcgen

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "platoon.dbc"
N = 32


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC), strict=True)


def _msg_attr(message, name):
    attr = message.dbc.attributes.get(name)
    return None if attr is None else attr.value


# ---- file and generator -------------------------------------------------


def test_committed_file_loads_strict_and_covers_32_followers(db):
    names = {m.name for m in db.messages}
    for i in range(1, N + 1):
        for base in ("ECU_AccelCmd", "PLANT_Radar", "PLANT_Ego", "V2V_BSM", "ECU_Status"):
            assert f"{base}_{i}" in names
        assert f"V2V_Rx_{i - 1}_{i}" in names
        if i >= 2:
            assert f"V2V_Rx_{i - 2}_{i}" in names
    assert {"SIM_Sync", "CHAN_Done", "SIM_Fault", "PLANT_CmdMonitor", "V2V_BSM_0"} <= names
    assert "V2V_Rx_-1_1" not in names
    # 2 sync + SIM_Fault + PLANT_CmdMonitor + 4 per follower + (N + 1) BSMs + (2N - 1) forwards,
    # and a SecOC cryptographic PDU of each command, BSM and forward
    assert len(db.messages) == 4 + 4 * N + (N + 1) + (2 * N - 1) + N + (N + 1) + (2 * N - 1)
    assert [n.name for n in db.nodes] == ["PLANT", "CHANNEL"] + [f"ECU_{i}" for i in range(1, N + 1)]


def test_committed_file_matches_generator():
    committed = DBC.read_text(encoding="cp1252")  # universal newlines: robust to git eol conversion
    generated = dbcgen.build_database(N).as_dbc_string()
    assert committed.splitlines() == generated.splitlines()


def test_write_dbc_is_deterministic(tmp_path):
    a, b = tmp_path / "a.dbc", tmp_path / "sub" / "b.dbc"
    dbcgen.write_dbc(a, 5)
    dbcgen.write_dbc(b, 5)
    assert a.read_bytes() == b.read_bytes()
    db = cantools.database.load_file(str(a), strict=True)
    assert len([m for m in db.messages if m.name.startswith("ECU_AccelCmd_")]) == 5


def test_cli(tmp_path, capsys):
    out = tmp_path / "p.dbc"
    assert dbcgen.main(["--followers", "3", "--output", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and str(out) in lines[0]
    db = cantools.database.load_file(str(out), strict=True)
    assert "ECU_Status_3" in [m.name for m in db.messages]
    assert "ECU_Status_4" not in [m.name for m in db.messages]
    for bad in ("0", "64"):
        with pytest.raises(SystemExit):
            dbcgen.main(["--followers", bad, "--output", str(out)])


@pytest.mark.parametrize("n", [1, 2])
def test_small_platoons_round_trip_strict(n):
    db = dbcgen.build_database(n)
    again = cantools.database.load_string(db.as_dbc_string(), database_format="dbc", strict=True)
    assert len(again.messages) == 4 + 4 * n + (n + 1) + (2 * n - 1) + n + (n + 1) + (2 * n - 1)


def test_63_followers_fit_the_id_plan():
    db = dbcgen.build_database(63)  # Database(strict=True) checks every layout
    ids = [m.frame_id for m in db.messages]
    assert len(ids) == len(set(ids)) and max(ids) == 0x640 and 0x600 + 63 in ids
    assert db.get_message_by_name("V2V_Rx_61_63").frame_id == 0x4FF
    assert max(m.frame_id for m in db.messages if m.name.startswith("V2V_")) == 0x4FF


def test_build_rejects_out_of_range():
    for n in (0, 64):
        with pytest.raises(ValueError):
            dbcgen.build_database(n)


# ---- IDs and priorities -------------------------------------------------


def test_ids_unique_standard_and_prioritised(db):
    ids = [m.frame_id for m in db.messages]
    assert len(ids) == len(set(ids))
    assert all(0 <= i <= 0x7FF and not m.is_extended_frame for i, m in zip(ids, db.messages))

    def group(prefixes):
        return [m.frame_id for m in db.messages if m.name.startswith(prefixes)]

    order = [
        group(("SIM_Sync", "CHAN_Done", "SIM_Fault")),
        group(("ECU_AccelCmd_",)),
        group(("SEC_AccelCmd_",)),
        group(("PLANT_Radar_", "PLANT_Ego_")),
        group(("V2V_BSM_",)),
        group(("SEC_BSM_",)),
        group(("V2V_Rx_",)),
        group(("SEC_Rx_",)),
        group(("ECU_Status_", "PLANT_CmdMonitor")),
    ]
    assert sum(len(g) for g in order) == len(db.messages)
    for higher, lower in zip(order, order[1:]):
        assert max(higher) < min(lower)


@pytest.mark.parametrize("name, frame_id", [
    ("SIM_Sync", 0x010), ("CHAN_Done", 0x011),
    ("ECU_AccelCmd_1", 0x101), ("ECU_AccelCmd_32", 0x120),
    ("PLANT_Radar_7", 0x207), ("PLANT_Ego_7", 0x287),
    ("V2V_BSM_0", 0x400), ("V2V_BSM_32", 0x420),
    # 0x480 + 2*dst + (dst - src - 1)
    ("V2V_Rx_0_1", 0x482), ("V2V_Rx_1_2", 0x484), ("V2V_Rx_0_2", 0x485),
    ("V2V_Rx_3_4", 0x488), ("V2V_Rx_2_4", 0x489), ("V2V_Rx_30_32", 0x4C1),
    ("ECU_Status_5", 0x605),
    # SecOC cryptographic PDUs: 0x140 + i, 0x440 + j, 0x500 + 2*dst + (dst - src - 1)
    ("SEC_AccelCmd_1", 0x141), ("SEC_AccelCmd_32", 0x160), ("SEC_BSM_0", 0x440), ("SEC_BSM_32", 0x460),
    ("SEC_Rx_0_1", 0x502), ("SEC_Rx_0_2", 0x505), ("SEC_Rx_30_32", 0x541),
])
def test_known_ids(db, name, frame_id):
    assert db.get_message_by_name(name).frame_id == frame_id


# ---- timing, layout, units ------------------------------------------------


def test_cycle_time_and_send_type(db):
    for m in db.messages:
        assert m.cycle_time == 100, m.name
        event_driven = m.name in ("SIM_Fault", "PLANT_CmdMonitor")  # sent when a fault or fallback acts
        assert m.send_type in (("Spontaneous",) if event_driven else ("Cyclic", "CyclicIfActive")), m.name
    assert db.get_message_by_name("SIM_Sync").send_type == "Cyclic"


def test_intel_minimal_dlc_no_overlap(db):
    for m in db.messages:
        used = set()
        for s in m.signals:
            assert s.byte_order == "little_endian"
            bits = set(range(s.start, s.start + s.length))
            assert not used & bits, m.name
            used |= bits
        assert max(used) < 8 * m.length
        assert m.length == math.ceil((max(used) + 1) / 8), m.name


# (message, signal, start, length, signed, scale, minimum, maximum, unit)
LAYOUT = [
    ("SIM_Sync", "Step", 0, 32, False, 1, 0, 2**32 - 1, None),
    ("CHAN_Done", "Step", 0, 32, False, 1, 0, 2**32 - 1, None),
    ("CHAN_Done", "Delivered", 32, 8, False, 1, 0, 255, None),
    ("CHAN_Done", "Dropped", 40, 8, False, 1, 0, 255, None),
    ("ECU_AccelCmd_4", "CRC", 0, 8, False, 1, 0, 255, None),
    ("ECU_AccelCmd_4", "Counter", 8, 4, False, 1, 0, 15, None),
    ("ECU_AccelCmd_4", "AccelCmd", 16, 16, True, 0.001, -32.768, 32.767, "m/s^2"),
    ("PLANT_Radar_4", "Range", 0, 16, False, 0.01, 0, 655.35, "m"),
    ("PLANT_Radar_4", "RangeRate", 16, 16, True, 0.01, -327.68, 327.67, "m/s"),
    ("PLANT_Radar_4", "Valid", 32, 1, False, 1, 0, 1, None),
    ("PLANT_Ego_4", "Position", 0, 32, True, 0.01, -21474836.48, 21474836.47, "m"),
    ("PLANT_Ego_4", "Speed", 32, 16, False, 0.01, 0, 655.35, "m/s"),
    ("PLANT_Ego_4", "Accel", 48, 16, True, 0.001, -32.768, 32.767, "m/s^2"),
    ("V2V_BSM_0", "CRC", 0, 8, False, 1, 0, 255, None),
    ("V2V_BSM_0", "Counter", 8, 4, False, 1, 0, 15, None),
    ("V2V_BSM_0", "Position", 16, 32, True, 0.01, -21474836.48, 21474836.47, "m"),
    ("V2V_BSM_0", "Accel", 48, 16, True, 0.001, -32.768, 32.767, "m/s^2"),
    ("V2V_Rx_1_3", "Position", 16, 32, True, 0.01, -21474836.48, 21474836.47, "m"),
    ("V2V_Rx_1_3", "Accel", 48, 16, True, 0.001, -32.768, 32.767, "m/s^2"),
    ("ECU_Status_4", "Mode", 0, 3, False, 1, 0, 7, None),
    ("ECU_Status_4", "Alpha", 3, 1, False, 1, 0, 1, None),
    ("ECU_Status_4", "Beta", 4, 1, False, 1, 0, 1, None),
    ("ECU_Status_4", "Counter", 8, 4, False, 1, 0, 15, None),
    ("ECU_Status_4", "SpacingError", 16, 16, True, 0.01, -327.68, 327.67, "m"),
    ("ECU_Status_4", "RejectedFrames", 32, 8, False, 1, 0, 255, None),
    ("ECU_Status_4", "Step", 40, 16, False, 1, 0, 65535, None),
]


@pytest.mark.parametrize("mname, sname, start, length, signed, scale, lo, hi, unit", LAYOUT)
def test_signal_layout(db, mname, sname, start, length, signed, scale, lo, hi, unit):
    s = db.get_message_by_name(mname).get_signal_by_name(sname)
    assert (s.start, s.length, s.is_signed) == (start, length, signed)
    assert s.scale == pytest.approx(scale) and s.offset == 0
    assert s.minimum == pytest.approx(lo, abs=1e-9) and s.maximum == pytest.approx(hi, abs=1e-9)
    assert s.unit == unit


def test_message_signal_sets(db):
    def names(m):
        return {s.name for s in db.get_message_by_name(m).signals}

    assert names("ECU_AccelCmd_9") == {"CRC", "Counter", "AccelCmd"}
    assert names("V2V_BSM_9") == names("V2V_Rx_8_9") == {"CRC", "Counter", "Position", "Accel"}
    assert names("ECU_Status_9") == {"Mode", "Alpha", "Beta", "Counter", "SpacingError", "RejectedFrames", "Step",
                                     "RadarHold", "EgoHold", "Transfer", "Distrust"}
    assert names("SIM_Fault") == {"Index", "Kind", "Phase", "Target", "Step"}
    assert names("PLANT_CmdMonitor") == {"Vehicle", "State", "MissingSteps", "RejectedCmds", "Applied", "Step"}


def test_units_on_physical_signals(db):
    for m in db.messages:
        for s in m.signals:
            if s.scale != 1:
                assert s.unit in ("m", "m/s", "m/s^2"), (m.name, s.name)


def test_mode_choices(db):
    mode = db.get_message_by_name("ECU_Status_1").get_signal_by_name("Mode")
    assert {k: str(v) for k, v in mode.choices.items()} == {0: "CACC1", 1: "CACC2", 2: "CACC3", 3: "ACC", 7: "FAULT"}


def test_senders_and_receivers(db):
    def m(name):
        return db.get_message_by_name(name)

    assert m("V2V_BSM_0").senders == ["PLANT"]
    assert m("V2V_BSM_5").senders == ["ECU_5"]
    assert m("V2V_Rx_3_5").senders == ["CHANNEL"]
    assert m("V2V_Rx_3_5").signals[0].receivers == ["ECU_5"]
    assert m("ECU_AccelCmd_2").senders == ["ECU_2"]
    assert m("PLANT_Radar_2").signals[0].receivers == ["ECU_2"]
    assert set(m("SIM_Sync").signals[0].receivers) == {"CHANNEL"} | {f"ECU_{i}" for i in range(1, N + 1)}
    assert m("CHAN_Done").senders == ["CHANNEL"]


# ---- E2E attributes -----------------------------------------------------


def test_e2e_attributes_round_trip(db):
    defs = db.dbc.attribute_definitions
    assert defs["E2EDataID"].type_name == "INT"
    assert (defs["E2EDataID"].minimum, defs["E2EDataID"].maximum) == (0, 255)
    profile_choices = defs["E2EProfile"].choices
    for m in db.messages:
        profile = _msg_attr(m, "E2EProfile")
        data_id = _msg_attr(m, "E2EDataID")
        if m.name.startswith("ECU_AccelCmd_"):
            expected = int(m.name.rsplit("_", 1)[1])
        elif m.name.startswith("V2V_BSM_"):
            expected = 0x80 + int(m.name.rsplit("_", 1)[1])
        elif m.name.startswith("V2V_Rx_"):
            expected = 0x80 + int(m.name.split("_")[2])  # the source BSM's data ID
        else:
            assert profile is None and data_id is None, m.name
            continue
        assert profile_choices[profile] == "P02", m.name
        assert data_id == expected, m.name
    # data IDs of the PDUs actually originated (commands and BSMs) are unique
    originated = [_msg_attr(m, "E2EDataID") for m in db.messages
                  if m.name.startswith(("ECU_AccelCmd_", "V2V_BSM_"))]
    assert len(originated) == len(set(originated)) == N + N + 1


# ---- SecOC (bus/secoc.py) -----------------------------------------------


def test_secoc_pdus_name_their_authentic_pdus(db):
    """Every command, BSM and forward names its cryptographic PDU (SecOCProtected), and that PDU
    names it back (SecOCAuthentic); 8 bytes: link, 16-bit freshness value, 40-bit MAC."""
    by_name = {m.name: m for m in db.messages}
    protected = [m for m in db.messages if m.name.startswith(("ECU_AccelCmd_", "V2V_BSM_", "V2V_Rx_"))]
    assert len(protected) == N + (N + 1) + (2 * N - 1)
    for m in protected:
        sec = by_name[_msg_attr(m, "SecOCProtected")]
        assert sec.name == m.name.replace("ECU_", "SEC_").replace("V2V_", "SEC_")
        assert _msg_attr(sec, "SecOCAuthentic") == m.name
        assert sec.length == 8 and sec.senders == m.senders
        assert [(s.name, s.start, s.length) for s in sec.signals] == [
            ("MessageLink", 0, 8), ("FreshnessValue", 8, 16), ("Authenticator", 24, 40)]
        assert sec.signals[0].receivers == m.signals[0].receivers
    assert sum(1 for m in db.messages if _msg_attr(m, "SecOCAuthentic")) == len(protected)


def test_63_followers_fit_the_secoc_ranges():
    db = dbcgen.build_database(63)
    assert db.get_message_by_name("SEC_AccelCmd_63").frame_id == 0x17F
    assert db.get_message_by_name("SEC_BSM_63").frame_id == 0x47F
    assert db.get_message_by_name("SEC_Rx_61_63").frame_id == 0x57F
