"""The example ECU in C (examples/c_ecu/acc_ecu.c), built here with the system's C compiler.

1. Against a scripted socketcand server in this test: the handshake and the frames come split
   across reads, coalesced with ``< ok >`` and with each other, among foreign lines, and the ECU
   is stopped and continued mid-stream; every answer is compared byte for byte with what
   cantools encodes from the DBC for the ACC law computed here.
2. As vehicle 3 of a lockstep ``ecu-sim up --external ecu3`` run: no command missing or late, no
   E2E rejection, ACC in every step, and every applied command is the ACC law of the recorded
   state, within the DBC's quantisation.

The expected values come from the paper's formula (Gong et al. 2019, eq. 16 with alpha = beta =
0, w = 1.45 from Table 1, e of eq. 5) written out here and from cantools on dbc/platoon.dbc, not
from the project's Controller or Codec.
"""

import json
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import cantools
import pytest
import yaml
from cantools.autosar import check_profile2_crc, compute_profile2_crc

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "examples" / "c_ecu" / "acc_ecu.c"
DBC = ROOT / "dbc" / "platoon.dbc"
CONNECT_RE = re.compile(r"connect to socketcand (\S+):(\d+) channel (\S+)")

W, H_D, L, LENGTH = 1.45, 1.0, 5.0, 5.0  # Table 1 (ACC), the scenario's h_d, L and vehicle length
VEHICLE = 3
END_OF_RUN = 0xFFFFFFFF
MODE_ACC, MODE_FAULT = 3, 7


def acc_law(gap: float, range_rate: float, speed: float) -> tuple[float, float]:
    """(u, e): eq. 5 e = x_{i-1} - x_i - L - h_d v with x_{i-1} - x_i = gap + length (the radar
    gives the bumper gap), and eq. 16 without feedforward, de/dt = dv - h_d u solved for u."""
    e = gap + LENGTH - L - H_D * speed
    return (W * W * e + W * range_rate) / (1.0 + W * H_D), e


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC), strict=True)


@pytest.fixture(scope="module")
def acc_ecu(tmp_path_factory):
    """The ECU binary, compiled warning-free (-Wall -Wextra -Werror) into a temporary folder."""
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc) on this machine")
    exe = tmp_path_factory.mktemp("c_ecu") / "acc_ecu"
    p = subprocess.run([cc, "-O2", "-Wall", "-Wextra", "-Werror", "-o", str(exe), str(SOURCE), "-lm"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return exe


def data_id(message) -> int:
    return message.dbc.attributes["E2EDataID"].value


def stop(proc: subprocess.Popen) -> None:
    """End a process this test started (TERM, then KILL) and reap it."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


# ---- 1. the protocol and the encoding, against a scripted server ------------------------------------


class Script:
    """One accepted connection of a socketcand server this test plays by hand."""

    def __init__(self, conn: socket.socket):
        self.conn = conn
        self.conn.settimeout(5)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # each write its own segment (no Nagle)
        self.buf = b""

    def token(self) -> bytes:
        """The next ``< ... >`` the ECU sent."""
        while b">" not in self.buf:
            chunk = self.conn.recv(4096)
            assert chunk, "the ECU closed the connection"
            self.buf += chunk
        tok, self.buf = self.buf.split(b">", 1)
        return tok.strip() + b" >"

    def sends(self, n: int) -> list[tuple[int, bytes]]:
        """The next n ``< send ID LEN B0 .. >`` lines as (ID, data)."""
        out = []
        for _ in range(n):
            parts = self.token().split()
            assert parts[:2] == [b"<", b"send"] and parts[-1] == b">", parts
            dlc = int(parts[3])
            data = bytes(int(b, 16) for b in parts[4:-1])
            assert len(data) == dlc, parts
            out.append((int(parts[2], 16), data))
        return out

    def feed(self, data: bytes, cuts: list[int]) -> None:
        """Send ``data`` in pieces cut at these offsets, each its own write (and read, with the pause)."""
        last = 0
        for cut in [*cuts, len(data)]:
            self.conn.sendall(data[last:cut])
            last = cut
            time.sleep(0.002)


def frame_line(message, values: dict, stamp: str = "1700000000.000100") -> bytes:
    data = message.encode(values, strict=True)
    return b"< frame %03X %s %s >" % (message.frame_id, stamp.encode(), data.hex().upper().encode())


def expected_answers(db, k: int, position: float, u: float, mode: int, e: float, radar_hold: int = 0):
    """V2V_BSM_3, ECU_AccelCmd_3, ECU_Status_3 of step k as cantools encodes them (E2E profile 2
    CRC from cantools.autosar with the DBC's E2EDataID)."""
    out = []
    for name, values in ((f"V2V_BSM_{VEHICLE}", {"Position": position, "Accel": u}),
                         (f"ECU_AccelCmd_{VEHICLE}", {"AccelCmd": u})):
        m = db.get_message_by_name(name)
        data = bytearray(m.encode({"CRC": 0, "Counter": k % 16, **values}, strict=True))
        data[0] = compute_profile2_crc(bytes(data), data_id(m))
        out.append((m.frame_id, bytes(data)))
    m = db.get_message_by_name(f"ECU_Status_{VEHICLE}")
    out.append((m.frame_id, m.encode({"Mode": mode, "Alpha": 0, "Beta": 0, "Counter": k % 16, "SpacingError": e,
                                      "RejectedFrames": 0, "Step": k & 0xFFFF, "RadarHold": radar_hold,
                                      "EgoHold": 0, "Transfer": 0, "Distrust": 0}, strict=True)))
    return out


def not_a_tie(x: float, scale: float) -> bool:
    """x / scale is clearly not halfway between two raw values (so rounding has one answer)."""
    frac = abs(x / scale) % 1.0
    return abs(frac - 0.5) > 1e-6


def test_scripted_server_split_and_coalesced_lines_and_exact_frames(acc_ecu, db):
    radar = db.get_message_by_name(f"PLANT_Radar_{VEHICLE}")
    ego = db.get_message_by_name(f"PLANT_Ego_{VEHICLE}")
    sync = db.get_message_by_name("SIM_Sync")
    rx = db.get_message_by_name(f"V2V_Rx_2_{VEHICLE}")
    # (range, range rate, speed, position) per step: at equilibrium, far behind (a command beyond
    # the actuator range, still encoded as the DBC allows), a negative position, too close, closing in
    steps = [(16.63, 0.0, 11.63, -49.89), (40.0, 2.5, 5.0, 0.07), (22.0, 0.85, 9.99, -1234.56),
             (3.0, -4.0, 20.0, 5000.0), (15.2, -1.37, 12.5, 100.25)]
    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(10)
    port = srv.getsockname()[1]
    proc = subprocess.Popen([str(acc_ecu), "--host", "127.0.0.1", "--port", str(port), "--channel", "vcanX",
                             "--vehicle", str(VEHICLE), "--timeout", "10"], stderr=subprocess.PIPE, text=True)
    try:
        conn, _ = srv.accept()
        s = Script(conn)
        s.feed(b"< hi >", [1, 2, 3, 4, 5])  # byte by byte
        assert s.token() == b"< open vcanX >"
        s.conn.sendall(b"< ok >")
        assert s.token() == b"< rawmode >"
        u_prev = 0.0
        for k, (rng, rate, speed, pos) in enumerate(steps):
            u, e = acc_law(rng, rate, speed)
            assert not_a_tie(u, 0.001) and not_a_tie(e, 0.01)
            lines = [
                # an earlier radar frame of the step, replaced by the last one (the last counts)
                frame_line(radar, {"Range": 99.0, "RangeRate": 9.0, "Valid": 1}),
                b"< error 088 1700000000.000200 >",  # a CAN error frame: not a frame, ignored
                frame_line(rx, {"CRC": 0, "Counter": 0, "Position": 1.0, "Accel": 5.0}),  # V2V: ignored
                b"< frame %03X 1700000000.000300 0102 >" % radar.frame_id,  # wrong length: ignored
                frame_line(radar, {"Range": rng, "RangeRate": rate, "Valid": 1}),
                frame_line(ego, {"Position": pos, "Speed": speed, "Accel": u_prev}),
                frame_line(sync, {"Step": k}),
            ]
            # the hub writes its lines back to back; other servers may put whitespace between them
            data = (b"\n " if k in (1, 2) else b"").join(lines)
            if k == 0:  # the first frames in the same write as the < ok >
                data = b"< ok >" + data
                cuts = []
            elif k == 1:
                cuts = list(range(1, len(data)))  # one byte a write
            elif k == 2:  # every line cut inside its data, 6 bytes before its end
                ends = [len(b"\n ".join(lines[:j + 1])) for j in range(len(lines))]
                cuts = [end - 6 for end in ends]
            elif k == 3:  # signals while it waits in the middle of a line: stopped and continued, and
                # SIGUSR1 (its handler has no SA_RESTART: poll returns EINTR), which asks for its figures
                s.feed(data[:40], [])
                proc.send_signal(signal.SIGSTOP)
                time.sleep(0.1)
                proc.send_signal(signal.SIGCONT)
                for _ in range(3):
                    time.sleep(0.05)
                    proc.send_signal(signal.SIGUSR1)
                time.sleep(0.05)
                data, cuts = data[40:], []
            else:  # after a token longer than any buffer (it never ends: dropped, then resynchronised)
                data = b"<" + b"x" * 20000 + b"> " + data
                cuts = [5000, 10000, 15000]
            s.feed(data, cuts)
            got = s.sends(3)
            u_q = round(u / 0.001) * 0.001
            assert got == expected_answers(db, k, pos, u_q, MODE_ACC, e), k
            for fid, payload in got[:2]:  # and cantools' own check of the E2E CRC
                assert check_profile2_crc(payload, data_id(db.get_message_by_frame_id(fid)))
            u_prev = u_q
        # blind: no radar frame (right after a valid step), a radar with Valid = 0, then none again.
        # The last command is held for 5 steps (RadarHold), then FAULT ramps it to -2 m/s^2 at
        # 2.5 m/s^3 but not below standstill (here speed 0: no negative command); then ACC again.
        k, u_last = len(steps), u_prev
        for j in range(13):
            speed = 5.0 if j < 5 else 0.0
            data = frame_line(ego, {"Position": 1.0, "Speed": speed, "Accel": u_last}) + frame_line(sync, {"Step": k})
            if j == 1:
                data = frame_line(radar, {"Range": 0.0, "RangeRate": 0.0, "Valid": 0}) + data
            s.feed(data, [])
            if j < 5:
                want = expected_answers(db, k, 1.0, u_last, MODE_ACC, 0.0, radar_hold=1)
            else:
                step = 2.5 * 0.1
                u = -2.0 if abs(-2.0 - u_last) <= step else u_last - step if u_last > -2.0 else u_last + step
                if speed + 0.1 * u < 0:
                    u = -speed / 0.1
                u_last = round(u / 0.001) * 0.001
                want = expected_answers(db, k, 1.0, u_last, MODE_FAULT, 0.0)
            assert s.sends(3) == want, (k, j)
            k += 1
        assert u_last == 0.0  # it did reach the standstill clamp
        u, e = acc_law(20.0, 0.0, 15.0)
        s.feed(frame_line(radar, {"Range": 20.0, "RangeRate": 0.0, "Valid": 1})
               + frame_line(ego, {"Position": 2.0, "Speed": 15.0, "Accel": 0.0}) + frame_line(sync, {"Step": k}), [])
        assert s.sends(3) == expected_answers(db, k, 2.0, round(u / 0.001) * 0.001, MODE_ACC, e)
        s.feed(frame_line(sync, {"Step": END_OF_RUN}), [])
        assert proc.wait(10) == 0
        err = proc.stderr.read() if proc.stderr else ""
        assert "acc_ecu: 3 steps; answer time mean" in err, err  # the SIGUSR1 report, after steps 0-2
        assert f"end of run after {k + 1} steps" in err, err
        conn.close()
    finally:
        stop(proc)
        srv.close()


# ---- 2. vehicle 3 of a lockstep run ---------------------------------------------------------------


def _scenario(tmp_path: Path, duration: float) -> Path:
    data = yaml.safe_load((ROOT / "scenarios" / "ngsim.yaml").read_text())
    data["leader"]["profile"] = str(ROOT / "scenarios" / "data" / "ngsim_i80_leader.csv")
    data["dbc"] = str(DBC)
    data["duration"] = duration
    assert data["controller"]["w"]["ACC"] == W and data["controller"]["h_d"] == H_D
    assert data["controller"]["L"] == L and data["platoon"]["vehicle_length"] == LENGTH
    path = tmp_path / "ngsim-short.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _lines(stream, sink: list[str]) -> None:
    for line in stream:
        sink.append(line)


def test_c_ecu_as_vehicle_3_of_a_lockstep_run(acc_ecu, db, tmp_path, no_orphans):
    duration, dt = 60.0, 0.1
    steps = round(duration / dt)
    sc = _scenario(tmp_path, duration)
    out = tmp_path / "run"
    up = subprocess.Popen([sys.executable, "-m", "ecusim.cli", "up", str(sc), "--external", f"ecu{VEHICLE}",
                           "--port", "0", "--out", str(out), "-q", "--no-figures", "--timeout", "90"],
                          cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stdout: list[str] = []
    stderr: list[str] = []
    readers = [threading.Thread(target=_lines, args=(up.stdout, stdout), daemon=True),
               threading.Thread(target=_lines, args=(up.stderr, stderr), daemon=True)]
    for t in readers:
        t.start()
    ecu = None
    try:
        deadline = time.monotonic() + 30
        match = None
        while match is None and time.monotonic() < deadline and up.poll() is None:
            match = next((m for m in map(CONNECT_RE.search, list(stdout)) if m), None)
            time.sleep(0.02)
        assert match, f"no connect line from ecu-sim up: {''.join(stdout)}{''.join(stderr)}"
        host, port, channel = match.groups()
        ecu = subprocess.Popen([str(acc_ecu), "--host", host, "--port", port, "--channel", channel,
                                "--vehicle", str(VEHICLE)], stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 90
        while up.poll() is None and time.monotonic() < deadline:
            assert ecu.poll() in (None, 0), f"the C ECU failed: {ecu.stderr.read() if ecu.stderr else ''}"
            time.sleep(0.05)
        assert up.poll() == 0, "".join(stdout) + "".join(stderr)
        assert ecu.wait(10) == 0
        ecu_log = ecu.stderr.read() if ecu.stderr else ""
    finally:
        for p in (ecu, up):
            if p is not None:
                stop(p)
        for t in readers:
            t.join(5)
    print(ecu_log)
    assert f"end of run after {steps} steps" in ecu_log
    ext = json.loads((out / "summary.json").read_text()).get("external")
    assert ext is not None and ext["nodes"] == [f"ecu{VEHICLE}"]
    assert ext["late_steps"] == 0 and ext["late"] == {f"ecu{VEHICLE}": 0}  # every step answered in time
    check_run(db, out, steps, dt)


def check_run(db, out: Path, steps: int, dt: float) -> None:
    """The run folder of a complete lockstep run with the C ECU as vehicle 3."""
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["steps"] == steps
    # no command missing, late, stale, conflicting or failing its E2E check; no frame refused
    assert summary["rejected_commands"] == 0 and summary["stale_commands"] == 0
    assert summary["command_conflicts"] == 0 and summary["refused_frames"] == {}
    fs = summary.get("failsafe")  # only in the summary when something went wrong
    if fs is not None:
        assert fs["crc_rejected_commands"] == 0
        v3 = next(v for v in fs["vehicles"] if v["vehicle"] == VEHICLE)
        assert v3["command_missing"] == 0 and v3["fallback_decel"] == 0 and v3["fault_steps"] == 0
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    bad = {"command_missing", "fallback_decel", "crc_reject", "answer_late", "deadline_miss", "frame_refused",
           "command_conflict", "v2v_rejected", "accel_limited"}
    # v2v_rejected: vehicles 4 and 5 check the CRC and counter of V2V_BSM_3 as the channel forwards it
    assert [e for e in events if e.get("event") in bad] == []
    assert summary["collisions"] == 0
    assert all(not v["collision"] and v["min_gap_m"] > 0 for v in summary["vehicles"])

    # trajectory.csv: ACC in every step, and u(k) is the ACC law of the state of step k
    rows = {}
    for line in (out / "trajectory.csv").read_text().splitlines()[1:]:
        t, vehicle, x, v, a, u, mode, alpha, beta = line.split(",")[:9]
        rows[(round(float(t) / dt), int(vehicle))] = (float(x), float(v), a, u, mode, alpha, beta)
    worst = 0.0
    for k in range(steps):
        x2, v2 = rows[(k, VEHICLE - 1)][:2]
        x3, v3, a, u, mode, alpha, beta = rows[(k, VEHICLE)]
        assert (mode, alpha, beta) == ("ACC", "0", "0"), k
        assert u != "" and a == u, k  # a command each step, applied as received (within the actuator limits)
        # what the plant's sensors put on the bus, in the DBC's resolution (0.01 m, 0.01 m/s)
        gap = round((x2 - x3 - LENGTH) / 0.01) * 0.01
        rate = round((v2 - v3) / 0.01) * 0.01
        speed = round(v3 / 0.01) * 0.01
        want, _ = acc_law(gap, rate, speed)
        worst = max(worst, abs(float(u) - want))
    assert worst <= 0.0005 + 1e-9  # half of AccelCmd's resolution: the command is the law, rounded

    # bus.log: one BSM, command and status of vehicle 3 per step, in that order after SIM_Sync(k),
    # E2E-valid by cantools' own CRC, with the counter, step and position the DBC asks for
    ids = {db.get_message_by_name(n).frame_id: n for n in
           ("SIM_Sync", f"PLANT_Ego_{VEHICLE}", f"V2V_BSM_{VEHICLE}", f"ECU_AccelCmd_{VEHICLE}",
            f"ECU_Status_{VEHICLE}")}
    k, seen, position = -1, [], None
    per_step = []
    for msg in can.LogReader(str(out / "bus.log")):
        name = ids.get(msg.arbitration_id)
        if name is None:
            continue
        m = db.get_message_by_frame_id(msg.arbitration_id)
        sig = m.decode(bytes(msg.data), decode_choices=False)
        if name == "SIM_Sync":
            if k >= 0:
                per_step.append(seen)
            k, seen = sig["Step"], []
            continue
        if name.startswith("PLANT_Ego"):
            position = sig["Position"]
            continue
        seen.append(name.split("_")[1])
        assert sig.get("Counter", k % 16) == k % 16, (k, name)
        if name.startswith(("V2V_BSM", "ECU_AccelCmd")):
            assert check_profile2_crc(bytes(msg.data), data_id(m)), (k, name)
        if name.startswith("V2V_BSM"):
            assert sig["Position"] == position, k
            bsm_accel = sig["Accel"]
        elif name.startswith("ECU_AccelCmd"):
            assert sig["AccelCmd"] == bsm_accel, k
        else:
            assert sig["Step"] == k & 0xFFFF and sig["Mode"] == MODE_ACC, k
    assert k == END_OF_RUN
    assert per_step == [["BSM", "AccelCmd", "Status"]] * steps
