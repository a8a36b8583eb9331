"""SecOC-style authentication (bus/secoc.py): the profile against RFC 4493 and a second CMAC
written here from the RFC's algorithm, the receiver's checks (tampering, replay, window, pairing,
the 16-bit wrap), the keys (RFC 5869 by hand, redaction, one-line errors) and the sniffer's verdict."""

from __future__ import annotations

import hashlib
import hmac
import io
from pathlib import Path

import can
import pytest
import yaml
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

from bus import secoc
from bus.codec import Codec
from bus.protocol import counter_of
from bus.sniffer import Decoder, Sniffer, ToolError, load_keys
from ecusim.scenario import ScenarioError, dump_scenario, parse_scenario, security_keys

ROOT = Path(__file__).resolve().parents[1]
RFC_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
RFC_M = bytes.fromhex("6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e51"
                      "30c81c46a35ce411e5fbc1191a0a52eff69f2445df4f9b17ad2b417be66c3710")
KEY = bytes.fromhex("000102030405060708090a0b0c0d0e0f")


# ---- a second AES-CMAC, from RFC 4493 section 2 (AES-ECB of the cryptography package only) ----

def _dbl(block: bytes) -> bytes:
    """Left shift by one bit, XOR Rb = 0x87 if the top bit was set (RFC 4493 2.3)."""
    n = int.from_bytes(block, "big") << 1
    if n >> 128:
        n = (n & ((1 << 128) - 1)) ^ 0x87
    return n.to_bytes(16, "big")


def cmac_by_hand(key: bytes, msg: bytes) -> bytes:
    aes = Cipher(algorithms.AES(key), modes.ECB()).encryptor()
    k1 = _dbl(aes.update(bytes(16)))
    k2 = _dbl(k1)
    blocks = [msg[i:i + 16] for i in range(0, len(msg), 16)] or [b""]
    last = blocks[-1]
    if len(last) == 16:
        last = bytes(a ^ b for a, b in zip(last, k1, strict=True))
    else:
        padded = last + b"\x80" + bytes(15 - len(last))
        last = bytes(a ^ b for a, b in zip(padded, k2, strict=True))
    x = bytes(16)
    for b in [*blocks[:-1], last]:
        x = aes.update(bytes(p ^ q for p, q in zip(x, b, strict=True)))
    return x


@pytest.mark.parametrize("length, tag", [  # RFC 4493 section 4, examples 1-4
    (0, "bb1d6929e95937287fa37d129b756746"),
    (16, "070a16b46b4d4144f79bdd9dd04a287c"),
    (40, "dfa66747de9ae63030ca32611497c827"),
    (64, "51f0bebf7e3b9d92fc49741779363cfe"),
])
def test_aes_cmac_rfc4493_vectors(length, tag):
    assert secoc.cmac(RFC_KEY, RFC_M[:length]).hex() == tag
    assert cmac_by_hand(RFC_KEY, RFC_M[:length]).hex() == tag


# ---- the profile ----------------------------------------------------------------------------

CMD = bytes.fromhex("5b03a0fc")  # an authentic PDU (ECU_AccelCmd_3-like: CRC, counter, AccelCmd)
BSM = bytes.fromhex("c7051027000000fe")  # 8 bytes (V2V_BSM-like)


def test_cryptographic_pdu_layout():
    """byte 0 the link (authentic byte 0), 1-2 FV low bits little-endian, 3-7 the leading 40 MAC
    bits of CMAC(DataID BE16 || payload || FV BE64), the MAC by the hand-written CMAC."""
    auth = secoc.Authenticator(KEY, 0x83)
    fv = 0x0102A5B6  # a step beyond 16 bits
    sec = auth.secure(BSM, fv)
    assert len(sec) == 8 and sec[0] == BSM[0] and sec[1:3] == bytes([0xB6, 0xA5])
    data = bytes([0x00, 0x83]) + BSM + bytes([0, 0, 0, 0, 0x01, 0x02, 0xA5, 0xB6])
    assert sec[3:] == cmac_by_hand(KEY, data)[:5]
    # another DataID (another message of the same sender), another MAC
    assert secoc.Authenticator(KEY, 0x03).secure(BSM, fv)[3:] != sec[3:]


def test_a_frame_signed_by_the_sender_verifies():
    auth = secoc.Authenticator(KEY, 3)
    ver = secoc.Verifier(secoc.Authenticator(KEY, 3))
    ver.authentic(CMD, "cmd", 41)
    assert ver.cryptographic(auth.secure(CMD, 41), 41) == "cmd"
    assert ver.last == 41 and ver.end_step(42) == 0


def test_a_flipped_bit_in_payload_fv_or_mac_fails():
    auth = secoc.Authenticator(KEY, 0x82)
    expected = 70_000
    fv = expected - 10
    sec = auth.secure(BSM, fv)
    # a window covering every 16-bit value, so that a changed FV is refused by the MAC, not the window
    ver = secoc.Verifier(secoc.Authenticator(KEY, 0x82), window=secoc.FV_MODULO - 1)
    assert ver.check(BSM, sec, expected)
    for bit in range(8 * len(BSM)):
        bad = bytearray(BSM)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not ver.check(bytes(bad), sec, expected), bit
    for bit in range(8 * len(sec)):  # link byte, FV and MAC
        bad = bytearray(sec)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not ver.check(BSM, bytes(bad), expected), bit
    # and with the receiver's own state: the tampered pair is not accepted, the real one is
    ver.authentic(BSM, "real", expected)
    assert ver.cryptographic(bytes([*sec[:7], sec[7] ^ 1]), expected) is None
    assert ver.cryptographic(sec, expected) == "real"


def test_a_replay_fails_same_step_and_16_steps_earlier():
    auth = secoc.Authenticator(KEY, 3)
    ver = secoc.Verifier(secoc.Authenticator(KEY, 3))  # lockstep: W = 0
    recorded = {k: auth.secure(CMD, k) for k in (84, 100)}
    ver.authentic(CMD, "k100", 100)
    assert ver.cryptographic(recorded[100], 100) == "k100"
    ver.authentic(CMD, "again", 100)  # the same pair once more in the same step
    assert ver.cryptographic(recorded[100], 100) is None
    assert ver.end_step(101) == 1
    # 16 steps later the E2E counter of the recorded frame matches again; its freshness does not
    assert counter_of(84) == counter_of(100)
    ver.authentic(CMD, "old", 100)
    assert ver.cryptographic(recorded[84], 100) is None
    rt = secoc.Verifier(secoc.Authenticator(KEY, 3), window=2)  # real time: nor in a window of 2
    rt.authentic(CMD, "old", 100)
    assert rt.cryptographic(recorded[84], 100) is None and rt.end_step(101) == 1


def test_the_window_in_real_time():
    """W = 2: steps k-2 .. k are accepted, each only if newer than the last accepted; k-3 is not."""
    auth = secoc.Authenticator(KEY, 7)
    k = 500

    def take(fv: int, expected: int = k, w: int = 2, last: int | None = None) -> bool:
        ver = secoc.Verifier(secoc.Authenticator(KEY, 7), window=w, last=last)
        ver.authentic(CMD, fv, expected)
        return ver.cryptographic(auth.secure(CMD, fv), expected) == fv

    assert [take(fv) for fv in (k, k - 1, k - 2, k - 3)] == [True, True, True, False]
    assert not take(k - 1, last=k - 1) and take(k - 1, last=k - 2) and not take(k - 2, last=k - 1)
    assert not take(k + 1)  # from the future: reconstructed 65536 below, outside the window
    assert [take(fv, w=0) for fv in (k, k - 1)] == [True, False]  # lockstep: exactly k
    # a sequence of late frames in one verifier: k-2, then k, then k-1 (not newer) is refused
    ver = secoc.Verifier(secoc.Authenticator(KEY, 7), window=2)
    got = []
    for fv in (k - 2, k, k - 1):
        ver.authentic(CMD, fv, k)
        got.append(ver.cryptographic(auth.secure(CMD, fv), k))
    assert got == [k - 2, k, None] and ver.end_step(k + 1) == 1


def test_pairing_with_a_forged_authentic_pdu_that_came_first():
    auth = secoc.Authenticator(KEY, 3)
    forged = bytes([CMD[0] ^ 0x40, *CMD[1:3], 0x7F])  # another link byte
    same_link = bytes([CMD[0], CMD[1], 0x0B, 0xB8])  # the same link byte, other values (3.0 m/s^2)
    for order in ([forged, CMD], [same_link, CMD], [CMD, same_link], [forged, same_link, CMD]):
        ver = secoc.Verifier(secoc.Authenticator(KEY, 3))
        for payload in order:
            ver.authentic(payload, "real" if payload == CMD else "forged", 9)
        assert ver.cryptographic(auth.secure(CMD, 9), 9) == "real", order
        assert ver.end_step(10) == len(order) - 1  # the forgeries stay unauthenticated: rejected
    # a forged cryptographic PDU (no key: any MAC) authenticates nothing
    ver = secoc.Verifier(secoc.Authenticator(KEY, 3))
    ver.authentic(same_link, "forged", 9)
    assert ver.cryptographic(bytes([CMD[0], 9, 0, 1, 2, 3, 4, 5]), 9) is None
    # a wrong key: the MAC of another sender does not verify
    ver.authentic(CMD, "real", 9)
    assert ver.cryptographic(secoc.Authenticator(bytes(16), 3).secure(CMD, 9), 9) is None


def test_at_most_depth_authentic_pdus_wait():
    ver = secoc.Verifier(secoc.Authenticator(KEY, 3))
    for n in range(6):
        ver.authentic(bytes([n, 0, 0, 0]), n, 1)
    assert [item for _, _, item in ver.pending] == [2, 3, 4, 5]
    assert ver.end_step(2) == secoc.DEPTH == 4


def test_end_step_keeps_the_pdus_of_later_steps():
    ver = secoc.Verifier(secoc.Authenticator(KEY, 3))
    for step in (4, 5, 5):
        ver.authentic(CMD, step, step)
    assert ver.end_step(5) == 1 and len(ver.pending) == 2 and ver.end_step(6) == 2


def test_freshness_reconstruction_across_the_16_bit_wrap():
    # by hand: the value <= ref with these low 16 bits
    assert secoc.reconstruct(0xFFFF, 65535) == 65535
    assert secoc.reconstruct(0x0000, 65536) == 65536
    assert secoc.reconstruct(0xFFFF, 65536) == 65535
    assert secoc.reconstruct(0x0001, 65536) == 1  # 65537 is above ref: the one below
    assert secoc.reconstruct(0x0005, 3) == 5 - 65536  # none at or below: negative
    auth = secoc.Authenticator(KEY, 0x80)
    ver = secoc.Verifier(secoc.Authenticator(KEY, 0x80))
    got = []
    for k in (65534, 65535, 65536, 65537):
        sec = auth.secure(BSM, k)
        assert sec[1:3] == (k & 0xFFFF).to_bytes(2, "little")
        ver.authentic(BSM, k, k)
        got.append(ver.cryptographic(sec, k))
    assert got == [65534, 65535, 65536, 65537] and ver.last == 65537
    # the MAC covers the full value: the frame of step 65536 does not verify as step 0 or 131072
    sec = auth.secure(BSM, 65536)
    assert secoc.Verifier(secoc.Authenticator(KEY, 0x80)).check(BSM, sec, 65536)
    assert auth.mac(BSM, 0) != sec[3:] and auth.mac(BSM, 131072) != sec[3:]


# ---- keys -----------------------------------------------------------------------------------


def test_derived_keys_are_hkdf_sha256_by_hand():
    """RFC 5869: PRK = HMAC-SHA256(salt, IKM), OKM = HMAC-SHA256(PRK, info || 0x01)[:16]."""
    keys = secoc.derive_keys(7, ["plant", "ecu1", "ecu2"])
    for name, key in keys.items():
        prk = hmac.new(secoc.HKDF_SALT, (7).to_bytes(8, "big"), hashlib.sha256).digest()
        assert key == hmac.new(prk, name.encode() + b"\x01", hashlib.sha256).digest()[:16]
    assert len(set(keys.values())) == 3
    assert secoc.derive_keys(8, ["plant"])["plant"] != keys["plant"]


HEX = "00112233445566778899aabbccddeeff"


def _parse(security: dict, base: Path):
    """A scenario with this ``security:`` whose relative paths (the key file) are from ``base``."""
    return parse_scenario({"security": security, "dbc": str(ROOT / "dbc" / "platoon.dbc"),
                           "leader": {"profile": str(ROOT / "scenarios" / "data" / "ngsim_i80_leader.csv")}}, base)


def test_scenario_keys_are_taken_checked_and_never_written(tmp_path):
    sc = _parse({"enabled": True, "keys": {"ecu3": HEX}}, tmp_path)
    keys = security_keys(sc)
    assert sorted(keys) == sorted(["plant", *(f"ecu{i}" for i in range(1, 10))])
    assert keys["ecu3"] == bytes.fromhex(HEX)
    assert keys["ecu4"] == secoc.derive_keys(sc.seed, ["ecu4"])["ecu4"]  # no key given: derived
    dumped = dump_scenario(sc)
    assert HEX not in dumped and HEX not in repr(sc) and HEX not in str(sc.model_dump())
    assert yaml.safe_load(dumped)["security"]["keys"] == {"ecu3": "<redacted>"}
    # a key file (YAML or JSON), relative to the scenario's folder
    (tmp_path / "keys.json").write_text(f'{{"plant": "{HEX.upper()}", "ecu1": "{"ab" * 16}"}}')
    sc = _parse({"enabled": True, "key_file": "keys.json"}, tmp_path)
    assert security_keys(sc)["ecu1"] == b"\xab" * 16 and security_keys(sc)["plant"] == bytes.fromhex(HEX)
    assert "ab" * 16 not in dump_scenario(sc)


@pytest.mark.parametrize("security, file_text, words", [
    ({"keys": {"ecu3": HEX[:-2]}}, None, "security.keys: ecu3: a key is 32 hex digits (AES-128); this one has 30"),
    ({"keys": {"ecu3": HEX[:-1] + "g"}}, None, "not all hex digits"),
    ({"keys": {"ecu3": 12345678901234567890123456789012}}, None, "quote it in YAML"),
    ({"keys": {"ecu12": HEX}}, None, "security.keys: unknown sender 'ecu12' (senders: plant, ecu1 .. ecu9)"),
    ({"keys": {"leader": HEX}}, None, "unknown sender 'leader'"),
    ({"keys": {"ecu3": HEX}, "key_file": "k.yaml"}, None, "give at most one of keys and key_file"),
    ({"key_file": "missing.yaml"}, None, "security.key_file: file not found"),
    ({"key_file": "k.yaml"}, f"ecu3: {HEX[:-2]}\n", "ecu3: a key is 32 hex digits"),
    ({"key_file": "k.yaml"}, f"ecu10: {HEX}\n", "unknown sender 'ecu10'"),
    ({"key_file": "k.yaml"}, f"- {HEX}\n", "expected a mapping of sender -> key"),
    ({"key_file": "k.yaml"}, f"ecu3: [{HEX}\n", "not valid YAML or JSON at line"),
    ({"key_file": "k.yaml"}, b"\xff\xfe" + HEX.encode(), "not UTF-8"),
    ({"messages": []}, None, "name at least one"),
])
def test_a_bad_key_is_one_scenario_error_line_without_the_key(tmp_path, security, file_text, words):
    if file_text is not None:
        path = tmp_path / "k.yaml"
        path.write_bytes(file_text if isinstance(file_text, bytes) else file_text.encode())
    with pytest.raises(ScenarioError) as e:
        _parse({"enabled": True, **security}, tmp_path)
    text = str(e.value)
    assert words in text and "\n" not in text
    assert HEX[:-2] not in text and "ccddee" not in text


def test_an_unreadable_key_file_is_one_line(tmp_path):
    # a folder where the key file should be: unreadable for any user, root included
    (tmp_path / "k.yaml").mkdir()
    with pytest.raises(ScenarioError, match="security.key_file") as exc:
        _parse({"enabled": True, "key_file": "k.yaml"}, tmp_path)
    assert "\n" not in str(exc.value) and "Traceback" not in str(exc.value)


# ---- the sniffer: MAC ok / MAC FAIL / MAC ? ------------------------------------------------


class _Recorded:
    """A bus that gives a recorded frame sequence, then nothing."""

    def __init__(self, frames: list[can.Message]) -> None:
        self.frames = list(frames)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self.frames.pop(0) if self.frames else None


def _sequence(codec: Codec, keys: dict[str, bytes]) -> list[can.Message]:
    """Step 70000 (beyond 16 bits) of a platoon: the leader's BSM and its SEC before SIM_Sync, then
    ECU 2's command and BSM with theirs, the channel's forward to ECU 3 with its SEC_Rx; then a
    corrupted command with its real SEC, and a BSM whose SEC carries another key's MAC."""
    k = 70_000
    out = [codec.encode("SIM_Sync", {"Step": k - 1})]  # the step clock's previous tick

    def pair(name: str, sec_name: str, values: dict, sender: str, corrupt: bool = False) -> None:
        frame = codec.encode(name, values, counter=k)
        auth = secoc.Authenticator(keys[sender], codec.e2e_data_id(name))
        sec = secoc.sec_frame(codec.message(sec_name).frame_id, auth, bytes(frame.data), k)
        if corrupt:
            frame = can.Message(arbitration_id=frame.arbitration_id, is_extended_id=False,
                                data=bytes([*frame.data[:2], frame.data[2] ^ 0x10, *frame.data[3:]]))
        out.extend([frame, sec])

    pair("V2V_BSM_0", "SEC_BSM_0", {"Position": 120.5, "Accel": 0.25}, "plant")
    out.append(codec.encode("SIM_Sync", {"Step": k}))
    pair("ECU_AccelCmd_2", "SEC_AccelCmd_2", {"AccelCmd": -0.5}, "ecu2")
    pair("V2V_BSM_2", "SEC_BSM_2", {"Position": 90.0, "Accel": -0.5}, "ecu2")
    bsm2, sec2 = out[-2:]
    out.append(can.Message(arbitration_id=codec.message("V2V_Rx_2_3").frame_id, data=bsm2.data, is_extended_id=False))
    out.append(can.Message(arbitration_id=codec.message("SEC_Rx_2_3").frame_id, data=sec2.data, is_extended_id=False))
    pair("ECU_AccelCmd_4", "SEC_AccelCmd_4", {"AccelCmd": 1.0}, "ecu4", corrupt=True)
    pair("V2V_BSM_5", "SEC_BSM_5", {"Position": 60.0, "Accel": 0.0}, "ecu6")  # ecu6's key, ecu5's frame
    return out


def _dump(codec: Codec, frames: list[can.Message], keys: dict[str, bytes] | None) -> list[str]:
    out = io.StringIO()
    shown = {(m.frame_id, False) for m in codec.db.messages if m.name.startswith("SEC_")}
    sn = Sniffer(_Recorded(frames), out, decoder=Decoder(codec, keys), selected=shown)
    sn.run(count=6, poll=0.0)
    return out.getvalue().splitlines()


def test_dump_decode_with_keys_says_mac_ok_or_fail(tmp_path):
    codec = Codec.load(ROOT / "dbc" / "platoon.dbc")
    keys = secoc.derive_keys(1, secoc.senders(9))
    frames = _sequence(codec, keys)
    lines = _dump(codec, frames, keys)  # only the SEC frames shown: the others are still seen
    verdicts = [(line.split(":: ")[1].split("(")[0], line.rsplit(" ", 2)[-2:]) for line in lines]
    assert verdicts == [("SEC_BSM_0", ["MAC", "ok"]), ("SEC_AccelCmd_2", ["MAC", "ok"]),
                        ("SEC_BSM_2", ["MAC", "ok"]), ("SEC_Rx_2_3", ["MAC", "ok"]),
                        ("SEC_AccelCmd_4", ["MAC", "FAIL"]), ("SEC_BSM_5", ["MAC", "FAIL"])]
    assert "FreshnessValue: 4464" in lines[0]  # 70000 mod 65536
    # before any SIM_Sync the high bits of the freshness value are unknown: step 70000 is MAC ?
    mac = int.from_bytes(frames[2].data[3:], "little")
    assert _dump(codec, frames[1:], keys)[0].endswith(
        f"SEC_BSM_0(MessageLink: {frames[1].data[0]}, FreshnessValue: 4464, Authenticator: {mac}) MAC ?")
    # without keys, or without the sender's key: MAC ?
    assert all(line.endswith("MAC ?") for line in _dump(codec, frames, None))
    partial = _dump(codec, frames, {"ecu2": keys["ecu2"]})
    assert [line.rsplit(" ", 1)[-1] for line in partial] == ["?", "ok", "ok", "ok", "?", "?"]
    # the key file of --keys: the same format as security.key_file
    path = tmp_path / "keys.yaml"
    path.write_text("".join(f"{name}: '{key.hex()}'\n" for name, key in keys.items()))
    assert load_keys(path) == keys
    path.write_text("ecu2: 00112233\n")
    with pytest.raises(ToolError) as e:
        load_keys(path)
    assert "--keys" in str(e.value) and "00112233" not in str(e.value)
