"""The recorder, `ecu-sim dump` and `ecu-sim busload`: formats and filters (pure), then over the real hub.

The integration tests run real processes on real sockets: a HubProcess, the tools as
`python -m ecusim.cli ...` subprocesses, python-can's stock socketcand client as the sender.
Every process is killed by a finalizer if a test fails, and every wait has a timeout.
"""

import argparse
import io
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from bus import recorder as recorder_mod
from bus import sniffer
from bus.codec import Codec
from bus.factory import FrameParser
from bus.recorder import Recorder
from bus.sniffer import CandumpFormatter, Decoder, IdFilter, ToolError, log_line, select_messages

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "dbc" / "platoon.dbc"
TS = 1_700_000_000.123456


@pytest.fixture(scope="module")
def codec():
    return Codec.load(DBC)


def std(ident, data=b"", **kw):
    return can.Message(arbitration_id=ident, data=data, is_extended_id=False, **kw)


def ext(ident, data=b"", **kw):
    return can.Message(arbitration_id=ident, data=data, is_extended_id=True, **kw)


# ---- line formats (can-utils candump.c / lib.c) ----------------------------------------


def test_candump_default_line():
    fmt = CandumpFormatter()
    assert fmt(std(0x101, bytes([0x12, 0x03, 0x7B, 0x00]), timestamp=TS), "vcan0") == \
        "  vcan0  101   [4]  12 03 7B 00"
    assert fmt(std(0x010, b"", timestamp=TS), "vcan0") == "  vcan0  010   [0] "
    assert fmt(std(0x101, is_remote_frame=True, dlc=4, timestamp=TS), "vcan0") == \
        "  vcan0  101   [4]  remote request"
    # the first extended frame switches candump to indenting standard IDs by 5 spaces
    assert fmt(ext(0x12345678, bytes(range(8)), timestamp=TS), "vcan0") == \
        "  vcan0  12345678   [8]  00 01 02 03 04 05 06 07"
    assert fmt(std(0x101, b"\xAA", timestamp=TS), "vcan0") == "  vcan0       101   [1]  AA"


def test_candump_timestamp_modes():
    a = CandumpFormatter("a")
    assert a(std(0x101, b"\x01", timestamp=TS), "vcan0") == " (1700000000.123456)  vcan0  101   [1]  01"
    z, d = CandumpFormatter("z"), CandumpFormatter("d")
    lines_z = [z(std(0x101, timestamp=TS + dt), "c") for dt in (0.0, 0.25, 1.5)]
    lines_d = [d(std(0x101, timestamp=TS + dt), "c") for dt in (0.0, 0.25, 1.5)]
    assert [line[:15] for line in lines_z] == [" (000.000000)  ", " (000.250000)  ", " (001.500000)  "]
    assert [line[:15] for line in lines_d] == [" (000.000000)  ", " (000.250000)  ", " (001.250000)  "]
    assert re.fullmatch(r" \(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.123456\)  c  101   \[0\] ",
                        CandumpFormatter("A")(std(0x101, timestamp=TS), "c"))


def test_log_format_lines_read_back_by_logreader():
    msgs = [std(0x101, bytes([0x12, 0x03, 0x7B, 0x00]), timestamp=TS), ext(0x1ABCDEF0, b"\xFF", timestamp=TS + 1),
            std(0x7FF, b"", timestamp=TS + 2), std(0x123, is_remote_frame=True, dlc=2, timestamp=TS + 3)]
    lines = [log_line(m, "vcan0") for m in msgs]
    assert lines[:3] == ["(1700000000.123456) vcan0 101#12037B00", "(1700000001.123456) vcan0 1ABCDEF0#FF",
                         "(1700000002.123456) vcan0 7FF#"]
    assert lines[3] == "(1700000003.123456) vcan0 123#R2"
    back = list(can.io.CanutilsLogReader(io.StringIO("\n".join(lines) + "\n")))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data), m.is_remote_frame, m.channel) for m in back] == [
        (0x101, False, bytes([0x12, 0x03, 0x7B, 0x00]), False, "vcan0"), (0x1ABCDEF0, True, b"\xFF", False, "vcan0"),
        (0x7FF, False, b"", False, "vcan0"), (0x123, False, b"", True, "vcan0")]
    assert [m.timestamp for m in back] == pytest.approx([TS, TS + 1, TS + 2, TS + 3])


# ---- filters ---------------------------------------------------------------------------

TRAFFIC = [  # (ID, extended) of a varied bus; names from the DBC where they exist
    (0x010, False),  # SIM_Sync
    (0x101, False), (0x102, False), (0x10C, False),  # ECU_AccelCmd_1, _2, _12
    (0x201, False), (0x202, False),  # PLANT_Radar_1, _2
    (0x282, False), (0x28C, False),  # PLANT_Ego_2, _12
    (0x400, False), (0x401, False), (0x402, False), (0x403, False), (0x40C, False),  # V2V_BSM_0..3, _12
    (0x482, False), (0x484, False), (0x485, False), (0x486, False), (0x487, False), (0x489, False),
    # V2V_Rx_0_1, V2V_Rx_1_2, V2V_Rx_0_2, V2V_Rx_2_3, V2V_Rx_1_3, V2V_Rx_2_4
    (0x49A, False),  # V2V_Rx_11_12
    (0x601, False), (0x602, False), (0x60C, False),  # ECU_Status_1, _2, _12
    (0x7FF, False),  # not in the DBC
    (0x12345678, True), (0x00000101, True),  # extended, not in the DBC
]

EXPECTED = {  # hand-listed
    # candump: "123:7FF matches CAN ID 123 - including EFF and RTR frames", "123:C00007FF - only SFF and non-RTR"
    ("--filter", "101:7FF"): [(0x101, False), (0x00000101, True)],
    ("--filter", "101:C00007FF"): [(0x101, False)],
    ("--filter", "400:7F0,12345678:1FFFFFFF"): [(0x400, False), (0x401, False), (0x402, False), (0x403, False),
                                                (0x40C, False), (0x12345678, True)],
    # inverse: everything whose ID & 0x700 != 0x600; 0x12345678 & 0x700 == 0x600, so it goes too
    ("--filter", "600~700"): [t for t in TRAFFIC if t not in {(0x601, False), (0x602, False), (0x60C, False),
                                                              (0x12345678, True)}],
    # extended-only with the EFF flag in the mask (candump: 8-digit ID sets it, mask 0x80000000 tests it)
    ("--filter", "00000101:9FFFFFFF"): [(0x00000101, True)],
    # join: ID in 0x400-0x4FF AND not 0x480-0x4FF
    ("--filter", "400:700,480~780,j"): [(0x400, False), (0x401, False), (0x402, False), (0x403, False),
                                        (0x40C, False)],
    ("--message", "V2V_BSM_*", "--message", "SIM_Sync"): [(0x010, False), (0x400, False), (0x401, False),
                                                          (0x402, False), (0x403, False), (0x40C, False)],
    ("--vehicle", "2"): [(0x102, False), (0x202, False), (0x282, False), (0x402, False), (0x484, False),
                         (0x485, False), (0x486, False), (0x489, False), (0x602, False)],
    # name selection AND ID filter: vehicle 12's frames with ID 0x400-0x4FF
    ("--vehicle", "12", "--filter", "400:700"): [(0x40C, False), (0x49A, False)],
    ("--vehicle", "0"): [(0x400, False), (0x482, False), (0x485, False)],
}


def _args_to_filters(args, db):
    args = list(args)
    specs, messages, vehicles = [], [], []
    while args:
        opt, val = args.pop(0), args.pop(0)
        {"--filter": specs, "--message": messages, "--vehicle": vehicles}[opt].append(
            int(val) if opt == "--vehicle" else val)
    selected = select_messages(db, messages, vehicles) if messages or vehicles else None
    return IdFilter.parse(specs), selected


@pytest.mark.parametrize("args", list(EXPECTED), ids=lambda a: " ".join(a))
def test_filters_select_exactly_the_hand_listed_frames(args, codec):
    id_filter, selected = _args_to_filters(args, codec.db)
    s = sniffer.Sniffer(None, io.StringIO(), id_filter=id_filter, selected=selected)
    got = [t for t in TRAFFIC if s.accept(std(t[0]) if not t[1] else ext(t[0]))]
    assert got == EXPECTED[args]


def test_vehicle_selection_by_name(codec):
    names = {m.frame_id: m.name for m in codec.db.messages}
    v2 = sorted(names[i] for i, e in select_messages(codec.db, vehicles=[2]))
    assert v2 == ["ECU_AccelCmd_2", "ECU_Status_2", "PLANT_Ego_2", "PLANT_Radar_2",
                  "SEC_AccelCmd_2", "SEC_BSM_2", "SEC_Rx_0_2", "SEC_Rx_1_2", "SEC_Rx_2_3", "SEC_Rx_2_4",  # (SecOC)
                  "V2V_BSM_2", "V2V_Rx_0_2", "V2V_Rx_1_2", "V2V_Rx_2_3", "V2V_Rx_2_4"]


def test_bad_filters_and_names(codec):
    with pytest.raises(ToolError, match="expected ID:MASK"):
        IdFilter.parse(["101"])
    with pytest.raises(ToolError, match="no message"):
        select_messages(codec.db, ["NOPE_*"])
    with pytest.raises(ToolError, match="no messages for vehicle 40"):
        select_messages(codec.db, vehicles=[40])


# ---- --decode ----------------------------------------------------------------------------


def test_decoder_values_units_choices_and_e2e(codec):
    dec = Decoder(codec)
    msg = codec.encode("ECU_AccelCmd_1", {"AccelCmd": -1.25}, counter=3)
    assert dec.describe(msg) == ":: ECU_AccelCmd_1(Counter: 3, AccelCmd: -1.250 m/s^2) E2E ok"
    bad = can.Message(arbitration_id=msg.arbitration_id, data=bytes([msg.data[0] ^ 1]) + bytes(msg.data[1:]),
                      is_extended_id=False)
    assert dec.describe(bad).endswith(" E2E FAIL")
    st = codec.encode("ECU_Status_2", {"Mode": "CACC3", "Alpha": 1, "Beta": 0, "SpacingError": -0.37,
                                       "RejectedFrames": 2, "Step": 41, "RadarHold": 1, "EgoHold": 0,
                                       "Transfer": 0, "Distrust": 0}, counter=9)
    assert dec.describe(st) == (":: ECU_Status_2(Mode: CACC3, Alpha: 1, Beta: 0, Counter: 9, SpacingError: -0.37 m, "
                                "RejectedFrames: 2, Step: 41, RadarHold: 1, EgoHold: 0, Transfer: 0, Distrust: 0)")
    assert dec.describe(std(0x7FF, b"\x00")) == ":: unknown frame ID"
    assert "expected 4 data bytes, got 2" in dec.describe(std(0x101, b"\x00\x00"))


def test_decode_and_log_format_are_exclusive(capsys):
    p = argparse.ArgumentParser()
    sniffer.add_arguments(p)
    assert sniffer.run(p.parse_args(["-L", "--decode"])) == 2
    assert capsys.readouterr().err.strip() == ("ecu-sim dump: error: --decode cannot be combined with -L "
                                               "(the log format must stay machine-readable)")
    assert sniffer.run(p.parse_args(["--filter", "10x"])) == 2
    assert sniffer.run(p.parse_args(["--message", "Nope"])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ecu-sim dump: error: --filter '10x': expected ID:MASK or ID~MASK in hex, e.g. 101:7FF",
                   "ecu-sim dump: error: --message Nope: no message of that name in the DBC"]


# ---- in-process over python-can's virtual bus ---------------------------------------------


def test_recorder_and_sniffer_on_the_virtual_bus(tmp_path):
    rx1 = can.Bus(interface="virtual", channel="rec-test")
    rx2 = can.Bus(interface="virtual", channel="rec-test")
    tx = can.Bus(interface="virtual", channel="rec-test")
    sent = [std(0x100 + i % 7, bytes([i % 256] * (i % 9))) if i % 5 else ext(0x18DA00F1 + i, bytes([i % 256]))
            for i in range(300)]
    out = io.StringIO()
    try:
        for m in sent:
            tx.send(m)
        with Recorder(rx1, tmp_path / "bus.log", channel="vcan0") as rec:
            assert rec.run(count=len(sent)) == "count"
        sn = sniffer.Sniffer(rx2, out, channel="vcan0", log_format=True)
        assert sn.run(count=len(sent), duration=5) == "count"
    finally:
        for b in (rx1, rx2, tx):
            b.shutdown()
    want = [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in sent]
    back = list(can.LogReader(str(tmp_path / "bus.log")))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in back] == want
    assert {m.channel for m in back} == {"vcan0"}
    back2 = list(can.io.CanutilsLogReader(io.StringIO(out.getvalue())))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in back2] == want


# ---- over the real hub --------------------------------------------------------------------------


# ---- error frames ------------------------------------------------------------------------
# candump (can-utils lib.c snprintf_long_canframe) prints an error frame's ID as
#   put_eff_id(buf, can_id & (CAN_ERR_MASK | CAN_ERR_FLAG))       -> "20000088"
# then "  [len] " and " %02X" per byte like any frame, and after the data
#   sprintf(buf + offset, "%*s", dlen * (8 - len) + 13, "ERRORFRAME")   (dlen = 3)
# i.e. ERRORFRAME right-aligned in 3 * (8 - len) + 13 columns.


def err(err_id, data, **kw):
    return can.Message(arbitration_id=err_id, data=data, is_extended_id=True, is_error_frame=True, **kw)


def test_candump_error_frame_lines():
    fmt = CandumpFormatter()
    # a kernel error frame (8 bytes, CAN_ERR_DLC): candump's own output for a bus error on transmission
    # (data[2] CAN_ERR_PROT_TX) in the ACK slot (data[3] CAN_ERR_PROT_LOC_ACK 0x19)
    assert fmt(err(0x88, bytes([0, 0, 0x80, 0x19, 0, 0x08, 0, 0]), timestamp=TS), "vcan0") == \
        "  vcan0  20000088   [8]  00 00 80 19 00 08 00 00   ERRORFRAME"
    # the class as it is: a controller state change (CAN_ERR_CRTL | CAN_ERR_CNT) is 20000204, no bus-error bit
    assert fmt(err(0x204, bytes([0, 0x20, 0, 0, 0, 0, 0x80, 0]), timestamp=TS), "vcan0") == \
        "  vcan0  20000204   [8]  00 20 00 00 00 00 80 00   ERRORFRAME"
    # from a socketcand server: python-can's one zero byte, ERRORFRAME 3 * 7 + 13 = 34 columns wide
    assert fmt(err(0x40, b"\0", timestamp=TS), "vcan0") == "  vcan0  20000040   [1]  00" + " " * 24 + "ERRORFRAME"
    # an error frame has no CAN_EFF_FLAG in SocketCAN: it does not switch on the indent of standard IDs
    assert fmt(std(0x101, b"\xAA", timestamp=TS), "vcan0") == "  vcan0  101   [1]  AA"
    # -L: candump's "ID#DATA" with CAN_ERR_BUSERROR added, which python-can's log reader needs
    # (can/io/canutils.py: "if can_id & CAN_ERR_FLAG and can_id & CAN_ERR_BUSERROR"), else the
    # line would read back as a data frame
    lines = [log_line(err(0x88, b"\0", timestamp=TS), "vcan0"), log_line(err(0x204, b"\0", timestamp=TS), "vcan0")]
    assert lines == ["(1700000000.123456) vcan0 20000088#00", "(1700000000.123456) vcan0 20000284#00"]
    back = list(can.io.CanutilsLogReader(io.StringIO("\n".join(lines) + "\n")))
    assert [m.is_error_frame for m in back] == [True, True]
    misread = next(iter(can.io.CanutilsLogReader(io.StringIO("(1700000000.123456) vcan0 20000204#00\n"))))
    assert not misread.is_error_frame and misread.arbitration_id == 0x204


def test_an_error_frame_from_the_wire_survives_python_cans_writers(tmp_path):
    # the bytes a socketcand server sends (src/state_raw.c), as the project's client reads them
    msg = FrameParser("vcan0").feed(b"< error 088 1712345678.123456 >")[0]
    with Recorder(None, tmp_path / "bus.log", channel="vcan0") as rec:
        rec.write(msg)
    assert (tmp_path / "bus.log").read_text() == "(1712345678.123456) vcan0 20000080#00\n"  # python-can's writer
    for name, writer in (("bus.asc", can.ASCWriter), ("bus.blf", can.BLFWriter)):
        with writer(str(tmp_path / name)) as w:
            w.on_message_received(msg)
    back = {name: list(can.LogReader(str(tmp_path / name))) for name in ("bus.log", "bus.asc", "bus.blf")}
    assert all(len(b) == 1 and b[0].is_error_frame for b in back.values()), back
    stamps = [b[0].timestamp for b in back.values()]
    assert stamps == pytest.approx([1712345678.123456, 0.0, 1712345678.123456], rel=0, abs=1e-5)
    # (.asc times count from its start)
    blf = back["bus.blf"][0]  # only .blf keeps the class and the data
    assert (blf.arbitration_id, blf.is_extended_id, bytes(blf.data)) == (0x88, True, b"\0")


class Proc:
    """A subprocess with its stdout/stderr collected by threads; killed by the finalizer."""

    def __init__(self, argv, *, env=None, stdin=None, pump_stdout=True):
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.argv = argv
        self.p = subprocess.Popen(argv, cwd=ROOT, env=full_env, stdin=stdin, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [threading.Thread(target=self._pump, args=(s, buf), daemon=True)
                         for s, buf in ((self.p.stdout if pump_stdout else None, self.out),
                                        (self.p.stderr, self.err)) if s is not None]
        for t in self._threads:
            t.start()

    @staticmethod
    def _pump(stream, buf):
        for line in stream:
            buf.append(line.rstrip("\n"))

    def wait_for(self, pred, timeout=10.0, what="output"):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pred():
                return
            if self.p.poll() is not None:
                time.sleep(0.1)
                if pred():
                    return
                raise AssertionError(f"{self.argv[2:5]} exited {self.p.returncode} before {what}: {self.err[-5:]}")
            time.sleep(0.01)
        raise AssertionError(f"{self.argv[2:5]}: no {what} within {timeout} s; stderr: {self.err[-5:]}")

    def wait_banner(self, timeout=10.0):
        self.wait_for(lambda: any("listening on" in line or "recording" in line for line in self.err), timeout,
                      "banner")

    def finish(self, timeout=10.0) -> int:
        rc = self.p.wait(timeout)
        for t in self._threads:
            t.join(5)
        return rc

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(5)


@pytest.fixture
def procs():
    started: list[Proc] = []

    def start(*args, **kw) -> Proc:
        pr = Proc(list(args), **kw)
        started.append(pr)
        return pr

    yield start
    for pr in started:
        pr.kill()


def ecusim(*args):
    return [sys.executable, "-m", "ecusim.cli", *args]


@pytest.fixture(scope="module")
def hub():
    from bus.hub_process import HubProcess

    with HubProcess() as h:
        yield h


def stock_client(hub):
    return can.Bus(interface="socketcand", channel="vcan0", host="127.0.0.1", port=hub.port, tcp_tune=True)


def test_record_dump_and_decode_over_the_hub(hub, procs, tmp_path, codec):
    log = tmp_path / "bus.log"
    port = str(hub.port)
    rec = procs(*ecusim("record", "-o", str(log), "--port", port))
    dump_l = procs(*ecusim("dump", "-L", "--port", port, "-n", "6", "--duration", "20"))
    dump_d = procs(*ecusim("dump", "--decode", "--port", port))
    # ecu-sim dump -L -n 6 | cantools decode dbc/platoon.dbc  (a real OS pipe)
    dump_p = procs(*ecusim("dump", "-L", "--port", port, "-n", "6", "--duration", "20"), pump_stdout=False)
    decode = procs(sys.executable, "-m", "cantools", "decode", str(DBC), stdin=dump_p.p.stdout)
    dump_p.p.stdout.close()  # the pipe now belongs to cantools
    for pr in (rec, dump_l, dump_d, dump_p):
        pr.wait_banner()
    frames = [
        codec.encode("ECU_AccelCmd_1", {"AccelCmd": -1.25}, counter=3),
        codec.encode("V2V_BSM_3", {"Position": 123.45, "Accel": 0.5}, counter=7),
        codec.encode("ECU_Status_2", {"Mode": "CACC2", "Alpha": 1, "Beta": 0, "SpacingError": 0.42,
                                      "RejectedFrames": 0, "Step": 7, "RadarHold": 0, "EgoHold": 0, "Transfer": 0, "Distrust": 0}, counter=1),
        codec.encode("PLANT_Ego_4", {"Position": -5.5, "Speed": 11.63, "Accel": -0.004}),
        std(0x482, bytes(8)),  # V2V_Rx_0_1 with a wrong CRC
        ext(0x12345678, b"\x01\x02"),
    ]
    bulk = [std(0x700 + k % 0x100, k.to_bytes(2, "big") + bytes(k % 7)) if k % 3 else
            ext(0x18FF0000 + k, bytes([k % 256] * (k % 9))) for k in range(600)]
    tx = stock_client(hub)
    try:
        for m in frames + bulk:
            tx.send(m)
        total = len(frames) + len(bulk)
        rec.wait_for(lambda: log.exists() and log.read_text().count("\n") == total, what=f"{total} log lines")
        dump_d.wait_for(lambda: len(dump_d.out) == total, what=f"{total} decoded lines")
    finally:
        tx.shutdown()
    assert dump_l.finish() == 0  # -n 6
    rec.p.send_signal(signal.SIGTERM)
    dump_d.p.send_signal(signal.SIGINT)
    for pr in (rec, dump_d):
        assert pr.finish() == 0, pr.err
    want = [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in frames]
    back = list(can.LogReader(str(log)))  # everything, in order, nothing lost
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in back] == \
        want + [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in bulk]
    assert {m.channel for m in back} == {"vcan0"}
    assert rec.err[-1] == f"ecu-sim record: {total} frames recorded to {log}"
    live = list(can.io.CanutilsLogReader(io.StringIO("\n".join(dump_l.out) + "\n")))
    assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in live] == want
    # the -L lines through the pipe into cantools decode
    assert dump_p.finish() == 0 and decode.finish() == 0, decode.err
    text = "\n".join(decode.out)
    records = [r for r in re.split(r"\n(?=\(\d+\.\d+\) vcan0 )", text) if r.strip()]
    assert len(records) == len(frames)
    assert records[0].startswith("(") and " vcan0 101#" in records[0] and "ECU_AccelCmd_1(" in records[0]
    assert "AccelCmd: -1.25 m/s^2" in records[0] and "Counter: 3" in records[0]
    assert "V2V_BSM_3(" in records[1] and "Position: 123.45 m" in records[1] and "Accel: 0.5 m/s^2" in records[1]
    assert "Mode: CACC2" in records[2] and "SpacingError: 0.42 m" in records[2]
    assert "Speed: 11.63 m/s" in records[3]
    assert "Unknown frame id" in records[5]
    d = dump_d.out
    assert d[0] == "  vcan0  101   [4]  " + " ".join(f"{b:02X}" for b in frames[0].data) + \
        "  :: ECU_AccelCmd_1(Counter: 3, AccelCmd: -1.250 m/s^2) E2E ok"
    assert d[1].endswith(":: V2V_BSM_3(Counter: 7, Position: 123.45 m, Accel: 0.500 m/s^2) E2E ok")
    assert d[2].endswith(":: ECU_Status_2(Mode: CACC2, Alpha: 1, Beta: 0, Counter: 1, SpacingError: 0.42 m, "
                         "RejectedFrames: 0, Step: 7, RadarHold: 0, EgoHold: 0, Transfer: 0, Distrust: 0)")
    assert d[3].endswith(":: PLANT_Ego_4(Position: -5.50 m, Speed: 11.63 m/s, Accel: -0.004 m/s^2)")
    assert d[4].endswith(":: V2V_Rx_0_1(Counter: 0, Position: 0.00 m, Accel: 0.000 m/s^2) E2E FAIL")
    assert d[5] == "  vcan0  12345678   [2]  01 02  :: unknown frame ID"


def test_dump_filters_over_the_hub(hub, procs):
    cases = {  # a subset of EXPECTED, run as real processes on live traffic
        ("--filter", "400:7F0,12345678:1FFFFFFF"): EXPECTED[("--filter", "400:7F0,12345678:1FFFFFFF")],
        ("--message", "V2V_BSM_*", "--message", "SIM_Sync"): EXPECTED[("--message", "V2V_BSM_*",
                                                                       "--message", "SIM_Sync")],
        ("--vehicle", "2"): EXPECTED[("--vehicle", "2")],
    }
    running = {args: procs(*ecusim("dump", "-L", "--port", str(hub.port), "-n", str(len(want)),
                                   "--duration", "15", *args)) for args, want in cases.items()}
    for pr in running.values():
        pr.wait_banner()
    tx = stock_client(hub)
    try:
        for ident, is_ext in TRAFFIC:
            tx.send(can.Message(arbitration_id=ident, is_extended_id=is_ext, data=bytes([ident & 0xFF])))
    finally:
        tx.shutdown()
    for args, pr in running.items():
        assert pr.finish(timeout=20) == 0, pr.err
        got = [(m.arbitration_id, m.is_extended_id)
               for m in can.io.CanutilsLogReader(io.StringIO("\n".join(pr.out) + "\n"))]
        assert got == cases[args], args


def test_busload_known_pattern_over_the_hub(hub, procs):
    # 500 x V2V_BSM_0 (0x400, DLC 8) = 500 x 130 bits; at a nominal 50 kbit/s a 0.5 s window holds
    # 25,000 bits, so any window with more than 153 of them passes 80 % (one of them has >= 250).
    bl = procs(*ecusim("busload", "--port", str(hub.port), "--bitrate", "50000", "--interval", "0.5",
                       "--duration", "1.2"))
    bl.wait_banner()
    tx = stock_client(hub)
    try:
        for _ in range(500):
            tx.send(std(0x400, bytes(8)))
    finally:
        tx.shutdown()
    assert bl.finish(timeout=15) == 0, bl.err
    text = "\n".join(bl.out)
    blocks = [b for b in text.split("\n\n") if b.strip()]
    windows, total = blocks[:-1], blocks[-1]
    assert total.startswith("busload run total vcan0@50000")
    assert re.search(r"total  frames 500 \(\d+\.\d/s\)  bits 65000  payload 32000", total)
    frames = 0
    for block in windows:
        head = block.splitlines()[0]
        dur = float(re.search(r"@50000 (\d+\.\d\d) s \(worst case bitstuffing\)$", head).group(1))
        m = re.search(r"total  frames (\d+) .* bits (\d+) .* load (\d+\.\d)%", block)
        n, bits, load = int(m[1]), int(m[2]), float(m[3])
        frames += n
        assert bits == 130 * n
        if dur == 0.50:  # full windows are exactly one interval: load = bits / (50 kbit/s x 0.5 s)
            assert load == pytest.approx(round(100 * bits / 25_000, 1), abs=0.051)
        if n:
            assert re.search(r"^\s+400  V2V_BSM_0\s+%d " % n, block, re.M)
    assert frames == 500
    warnings = [line for line in bl.err if line.startswith("WARNING bus.busload: vcan0: bus load")]
    assert warnings and all("exceeds 80% of 50000 bit/s" in w for w in warnings)


def test_tools_show_an_error_frame_from_a_real_hub(thread_hub, procs, tmp_path):
    log = tmp_path / "bus.log"
    port = str(thread_hub.port)
    dump = procs(*ecusim("dump", "--port", port, "-n", "2", "--duration", "20"))
    dump_l = procs(*ecusim("dump", "-L", "--port", port, "-n", "2", "--duration", "20"))
    rec = procs(*ecusim("record", "-o", str(log), "--port", port))
    bl = procs(*ecusim("busload", "--port", port, "--interval", "0.5", "--duration", "2", "--no-dbc"))
    for pr in (dump, dump_l, rec, bl):
        pr.wait_banner()
    thread_hub.wait_clients(4)
    # a bus error (CAN_ERR_PROT | CAN_ERR_BUSERROR | CAN_ERR_CNT), then a frame
    thread_hub.error_frame("vcan0", 0x288, bytes([0, 0, 0x01, 0x0A, 0, 0, 8, 0]), 1712345678.123456)
    tx = stock_client(thread_hub)
    try:
        tx.send(std(0x101, b"\x01\x02"))
        rec.wait_for(lambda: log.exists() and log.read_text().count("\n") == 2, what="2 log lines")
    finally:
        tx.shutdown()
    assert dump.finish() == 0 and dump_l.finish() == 0, dump.err + dump_l.err
    # candump's default line for the 1-byte error frame python-can builds from socketcand's line
    assert dump.out == ["  vcan0  20000288   [1]  00" + " " * 24 + "ERRORFRAME", "  vcan0  101   [2]  01 02"]
    assert dump_l.out[0] == "(1712345678.123456) vcan0 20000288#00"
    rec.p.send_signal(signal.SIGINT)
    assert rec.finish() == 0, rec.err
    back = list(can.LogReader(str(log)))
    assert [m.is_error_frame for m in back] == [True, False] and back[1].arbitration_id == 0x101
    assert bl.finish(timeout=15) == 0, bl.err
    total = "\n".join(bl.out).split("\n\n")[-1]
    assert total.startswith("busload run total vcan0@")
    assert re.search(r"total  frames 1 \(\d+\.\d/s\)  bits \d+  payload 16  load .*\|  error frames 1$", total), total


def test_recorder_killed_mid_stream_leaves_a_parseable_log(hub, procs, tmp_path):
    log = tmp_path / "bus.log"
    rec = procs(*ecusim("record", "-o", str(log), "--port", str(hub.port)))
    rec.wait_banner()
    stop = threading.Event()
    sent: list[can.Message] = []

    def stream():
        tx = stock_client(hub)
        try:
            i = 0
            while not stop.is_set() and i < 200_000:
                m = std(0x100 + i % 0x300, i.to_bytes(4, "little") + bytes(i % 5))
                tx.send(m)
                sent.append(m)
                i += 1
                if i % 10 == 0:  # ~5,000 frames/s: a busy bus, without flooding the shared hub
                    time.sleep(0.001)
        finally:
            tx.shutdown()

    t = threading.Thread(target=stream, daemon=True)
    t.start()
    try:
        rec.wait_for(lambda: log.exists() and log.stat().st_size > 20_000, what="20 kB of log")
        rec.p.send_signal(signal.SIGKILL)
        rec.finish()
    finally:
        stop.set()
        t.join(10)
    lines = log.read_text().split("\n")
    complete, last = lines[:-1], lines[-1]  # a line without its newline is the one being written
    assert len(complete) > 200
    parsed = list(can.io.CanutilsLogReader(io.StringIO("\n".join(complete) + "\n")))
    assert len(parsed) == len(complete)
    counters = [int.from_bytes(bytes(m.data[:4]), "little") for m in parsed]
    assert counters == sorted(set(counters))  # in order, no duplicates (the hub may drop for slow clients)
    assert all((m.arbitration_id, bytes(m.data)) == (sent[k].arbitration_id, bytes(sent[k].data))
               for m, k in zip(parsed, counters))
    assert len(last) < 60  # at most one partial line


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_tools_say_so_in_one_line_when_the_bus_is_not_there(procs):
    port = str(_free_port())
    pr = procs(*ecusim("dump", "--port", port, "--open-timeout", "0.3"))
    assert pr.finish() == 1
    assert len(pr.err) == 1 and pr.err[0].startswith("ecu-sim dump: error: cannot reach the bus: socketcand hub at "
                                                     f"127.0.0.1:{port}")


def test_tools_exit_when_the_hub_goes_away(procs, tmp_path):
    from bus.hub_process import HubProcess

    log = tmp_path / "bus.log"
    with HubProcess() as own:
        dump = procs(*ecusim("dump", "--port", str(own.port)))
        rec = procs(*ecusim("record", "-o", str(log), "--port", str(own.port)))
        bl = procs(*ecusim("busload", "--port", str(own.port)))
        for pr in (dump, rec, bl):
            pr.wait_banner()
        tx = stock_client(own)
        tx.send(std(0x101, b"\x01\x02\x03\x04"))
        rec.wait_for(lambda: log.exists() and log.read_text().count("\n") == 1, what="1 log line")
        tx.shutdown()
        own.kill()
    for pr, tool in ((dump, "dump"), (rec, "record"), (bl, "busload")):
        assert pr.finish(timeout=10) == 1
        assert pr.err[-1].startswith(f"ecu-sim {tool}: error: ") and "hub" in pr.err[-1], pr.err
    assert "1 frames recorded" in rec.err[-1]
    assert [m.arbitration_id for m in can.LogReader(str(log))] == [0x101]


def test_recorder_module_interface():
    assert recorder_mod.__doc__.splitlines()[0].startswith("Record every frame")
    p = argparse.ArgumentParser()
    recorder_mod.add_arguments(p)
    args = p.parse_args(["--duration", "1", "-o", "x.log", "-i", "virtual", "-c", "t9", "--bus-option", "a=1"])
    from bus.cli_common import bus_config

    cfg, _ = bus_config(args)
    assert (cfg.interface, cfg.channel, cfg.options) == ("virtual", "t9", {"a": 1})
