"""bus.codec: encode/decode by DBC names, saturation, E2E profile 2, quantizer."""

from __future__ import annotations

import random
from pathlib import Path

import can
import crccheck
import pytest

from bus import dbcgen
from bus.codec import Codec, CodecError, E2EError

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "platoon.dbc"


@pytest.fixture(scope="module")
def codec():
    return Codec.load(DBC)


def crc8_h2f(data: bytes) -> int:
    """AUTOSAR CRC8H2F written out: poly 0x2F, init 0xFF, no reflection, xor-out 0xFF."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_reference_crc_matches_autosar_check_values():
    # check value and test vectors from the AUTOSAR CRC library specification (CRC8H2F)
    assert crc8_h2f(b"123456789") == 0xDF
    assert crc8_h2f(bytes([0x00, 0x00, 0x00, 0x00])) == 0x12
    assert crc8_h2f(bytes([0xF2, 0x01, 0x83])) == 0xC2
    assert crc8_h2f(bytes([0xFF, 0xFF, 0xFF, 0xFF])) == 0x6C
    assert crc8_h2f(b"123456789") == crccheck.crc.Crc8Autosar().calc(b"123456789")


def _zero_values(codec, name):
    return {s.name: 0 for s in codec.message(name).signals if s.name not in ("CRC", "Counter")}


def _roundtrip(codec, name, sig, v):
    values = _zero_values(codec, name)
    values[sig] = v
    has_counter = any(s.name == "Counter" for s in codec.message(name).signals)
    return codec.decode(codec.encode(name, values, counter=0 if has_counter else None)).signals[sig]


# ---- frame layout and known payloads -------------------------------------


def test_accel_cmd_known_payload(codec):
    msg = codec.encode("ECU_AccelCmd_1", {"AccelCmd": 1.5}, counter=5)
    assert isinstance(msg, can.Message)
    assert (msg.arbitration_id, msg.is_extended_id, msg.dlc) == (0x101, False, 4)
    data = bytes(msg.data)
    # byte 1 = counter 5 in the low nibble; bytes 2-3 = 1500 = 0x05DC little-endian
    assert data[1:] == bytes([0x05, 0xDC, 0x05])
    # profile 2: CRC-8H2F over bytes 1.. followed by the data ID (1 for ECU_AccelCmd_1)
    assert data[0] == crc8_h2f(bytes([0x05, 0xDC, 0x05, 0x01]))
    assert data[0] == crccheck.crc.Crc8Autosar().calc(bytes([0x05, 0xDC, 0x05, 0x01]))
    d = codec.decode(msg)
    assert d.name == "ECU_AccelCmd_1" and d.counter == 5 and d.e2e_ok is True
    assert d.signals["AccelCmd"] == pytest.approx(1.5)


def test_bsm_known_payload(codec):
    data = codec.encode_payload("V2V_BSM_3", {"Position": 1234.56, "Accel": -0.5}, counter=0x13)
    # counter 0x13 % 16 = 3; Position 123456 = 0x0001E240; Accel -500 = 0xFE0C (two's complement)
    assert data[1:] == bytes([0x03, 0x40, 0xE2, 0x01, 0x00, 0x0C, 0xFE])
    assert data[0] == crc8_h2f(data[1:] + bytes([0x83]))


def test_status_not_protected(codec):
    msg = codec.encode("ECU_Status_2", {"Mode": "ACC", "Alpha": 0, "Beta": 1, "SpacingError": -1.234,
                                         "RejectedFrames": 3, "Step": 7, "RadarHold": 0, "EgoHold": 1, "Transfer": 0, "Distrust": 0}, counter=17)
    d = codec.decode(msg)
    assert d.e2e_ok is None and d.counter == 1
    assert d.signals["Mode"] == 3 and d.signals["SpacingError"] == pytest.approx(-1.23)
    assert codec.decode(msg, decode_choices=True).signals["Mode"] == "ACC"
    assert codec.e2e_data_id("ECU_Status_2") is None


def test_counter_wraps(codec):
    for k in (0, 15, 16, 17, 2400):
        d = codec.decode(codec.encode("ECU_AccelCmd_2", {"AccelCmd": 0.0}, counter=k))
        assert d.counter == k % 16 and d.e2e_ok


# ---- round trip -----------------------------------------------------------


def test_every_message_round_trips(codec):
    rng = random.Random(20190101)
    for m in codec.db.messages:
        protected = codec.e2e_data_id(m.name) is not None
        for _ in range(20):
            values = {s.name: rng.uniform(s.minimum, s.maximum)
                      for s in m.signals if s.name not in ("CRC", "Counter")}
            counter = rng.randrange(0, 1000)
            d = codec.decode(codec.encode(m.name, values, counter=counter))
            assert d.name == m.name
            assert d.e2e_ok is (True if protected else None)
            if any(s.name == "Counter" for s in m.signals):
                assert d.counter == counter % 16
            for sig, v in values.items():
                step = m.get_signal_by_name(sig).scale
                assert abs(d.signals[sig] - v) <= step / 2 * (1 + 1e-9) + 1e-12 * abs(v), (m.name, sig, v)


def test_in_memory_database_equals_file(codec):
    mem = Codec(dbcgen.build_database(32))
    for name in ("ECU_AccelCmd_7", "V2V_BSM_0", "V2V_Rx_5_7", "ECU_Status_7"):
        assert mem.e2e_data_id(name) == codec.e2e_data_id(name)
    values = {"Position": -12.34, "Accel": 0.25}
    assert mem.encode_payload("V2V_BSM_6", values, 9) == codec.encode_payload("V2V_BSM_6", values, 9)
    assert codec.followers == 32


# ---- E2E protection -------------------------------------------------------


def test_protected_messages_have_counter_and_crc(codec):
    for m in codec.db.messages:
        if m.name.startswith(("ECU_AccelCmd_", "V2V_")):
            assert {"CRC", "Counter"} <= {s.name for s in m.signals}
            assert codec.e2e_data_id(m.name) is not None
        else:
            assert codec.e2e_data_id(m.name) is None


@pytest.mark.parametrize("name, values", [
    ("ECU_AccelCmd_1", {"AccelCmd": -2.345}),
    ("V2V_BSM_3", {"Position": 512.07, "Accel": 1.234}),
])
def test_any_single_bit_flip_is_detected(codec, name, values):
    good = codec.encode(name, values, counter=9)
    assert codec.decode(good).e2e_ok is True
    for byte in range(good.dlc):
        for bit in range(8):
            data = bytearray(good.data)
            data[byte] ^= 1 << bit
            bad = can.Message(arbitration_id=good.arbitration_id, data=data, is_extended_id=False)
            # a flip in the counter nibble changes the counter, and the CRC covers byte 1 too
            assert codec.decode(bad).e2e_ok is False, (byte, bit)


def test_forwarded_bsm_passes_and_misrouted_fails(codec):
    bsm = codec.encode("V2V_BSM_2", {"Position": 100.0, "Accel": -1.0}, counter=4)
    fwd = can.Message(arbitration_id=codec.message("V2V_Rx_2_4").frame_id, data=bsm.data, is_extended_id=False)
    d = codec.decode(fwd)
    assert d.name == "V2V_Rx_2_4" and d.e2e_ok is True and d.counter == 4
    assert d.signals == codec.decode(bsm).signals
    # the same payload presented as coming from vehicle 3 fails: the data ID differs
    wrong = can.Message(arbitration_id=codec.message("V2V_Rx_3_4").frame_id, data=bsm.data, is_extended_id=False)
    assert codec.decode(wrong).e2e_ok is False


def test_counter_required_for_protected(codec):
    with pytest.raises(E2EError):
        codec.encode("ECU_AccelCmd_1", {"AccelCmd": 0.0})


# ---- saturation and errors ------------------------------------------------


def test_saturation(codec):
    assert _roundtrip(codec, "ECU_AccelCmd_1", "AccelCmd", 100) == pytest.approx(32.767)
    assert _roundtrip(codec, "ECU_AccelCmd_1", "AccelCmd", -100) == pytest.approx(-32.768)
    assert _roundtrip(codec, "ECU_AccelCmd_1", "AccelCmd", float("inf")) == pytest.approx(32.767)
    assert _roundtrip(codec, "PLANT_Radar_1", "Range", -5.0) == 0
    assert _roundtrip(codec, "PLANT_Radar_1", "Range", 1e6) == pytest.approx(655.35)
    assert _roundtrip(codec, "ECU_Status_1", "RejectedFrames", 300) == 255


def test_errors(codec):
    with pytest.raises(KeyError):
        codec.decode(can.Message(arbitration_id=0x7FF, data=b"\0" * 8, is_extended_id=False))
    with pytest.raises(KeyError):
        codec.message("NoSuchMessage")
    short = can.Message(arbitration_id=0x101, data=b"\0\0\0", is_extended_id=False)
    with pytest.raises(CodecError):
        codec.decode(short)
    with pytest.raises(CodecError):
        codec.encode("PLANT_Ego_1", {"Position": 0, "Speed": 0})  # Accel missing
    with pytest.raises(CodecError):
        codec.encode("PLANT_Ego_1", {"Position": 0, "Speed": 0, "Accel": 0, "Jerk": 0})
    with pytest.raises(CodecError):
        codec.encode("PLANT_Ego_1", {"Position": float("nan"), "Speed": 0, "Accel": 0})


def test_load_errors_name_the_file(tmp_path):
    missing = tmp_path / "missing.dbc"
    with pytest.raises(CodecError) as e:
        Codec.load(missing)
    assert str(missing) in str(e.value) and "\n" not in str(e.value)
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc\n")
    with pytest.raises(CodecError) as e:
        Codec.load(bad)
    assert str(bad) in str(e.value) and "\n" not in str(e.value)


# ---- quantizer ------------------------------------------------------------

QUANTISED = [
    ("ECU_AccelCmd_1", "AccelCmd"), ("PLANT_Radar_1", "Range"), ("PLANT_Radar_1", "RangeRate"),
    ("PLANT_Ego_1", "Position"), ("PLANT_Ego_1", "Speed"), ("PLANT_Ego_1", "Accel"),
    ("V2V_BSM_0", "Position"), ("V2V_BSM_0", "Accel"), ("ECU_Status_1", "SpacingError"),
    ("ECU_Status_1", "RejectedFrames"),
]


@pytest.mark.parametrize("name, sig", QUANTISED)
def test_quantizer_equals_bus_round_trip(codec, name, sig):
    s = codec.message(name).get_signal_by_name(sig)
    q = codec.quantizer(name, sig)
    rng = random.Random(7)
    span = s.maximum - s.minimum
    values = [0.0, -0.0, s.minimum, s.maximum, s.minimum - 1, s.maximum + 1, -1e12, 1e12]
    values += [rng.uniform(s.minimum - 0.1 * span, s.maximum + 0.1 * span) for _ in range(100)]
    values += [rng.gauss(0, 30) for _ in range(100)]  # typical magnitudes, many negative
    values += [(k + 0.5) * s.scale for k in range(-40, 40)]  # half-step ties
    values += [(rng.randrange(-3000, 3000) + 0.5) * s.scale for _ in range(50)]
    for v in values:
        assert q(v) == _roundtrip(codec, name, sig, v), (name, sig, v)


def test_fast_profile2_crc_equals_cantools_autosar():
    from cantools.autosar import compute_profile2_crc

    from bus.codec import profile2_crc

    rng = random.Random(3)
    for data_id in range(256):
        for length in (2, 4, 8):
            payload = bytes(rng.randrange(256) for _ in range(length))
            assert profile2_crc(payload, data_id) == compute_profile2_crc(payload, data_id)
