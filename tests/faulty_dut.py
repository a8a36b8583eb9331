"""A misbehaving device under test for the external-node tests: the project's own ECU core
(ecu.node.EcuCore) behind a raw socketcand client of its own, whose answers can be spoiled.

    python tests/faulty_dut.py SCENARIO --port P --vehicle 3 [--mode MODE] [--at K ...]

Modes (from step ``--from`` on; ``--at`` lists single steps instead):
  ok        the built-in ECU's answers
  crc       ECU_AccelCmd with a wrong CRC (its status and BSM unchanged)
  counter   ECU_AccelCmd with the counter of the step before
  reorder   ECU_Status, ECU_AccelCmd, V2V_BSM (the contract's order reversed)
  status-first  V2V_BSM, ECU_Status, ECU_AccelCmd
  silent    no answer at all
  noraw     open the channel, never enter rawmode (and so never answer)
  reboot    after step ``--from``: close, wait ``--down`` s, connect again and answer on
  delay     answer ``--down`` s late
  flood     every answer ``--copies`` times
"""

from __future__ import annotations

import argparse
import socket
import sys
import time
from pathlib import Path

import can

from bus.codec import Codec
from ecu.node import EcuCore
from ecusim import params
from ecusim.scenario import load_scenario


def connect(host: str, port: int, channel: str, raw: bool = True) -> socket.socket:
    s = socket.create_connection((host, port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    buf = b""
    want = [b"< hi >"]
    s.sendall(f"< open {channel} >".encode())
    want.append(b"< ok >")
    if raw:
        s.sendall(b"< rawmode >")
        want.append(b"< ok >")
    while buf.count(b">") < len(want):
        chunk = s.recv(4096)
        if not chunk:
            raise SystemExit("hub closed")
        buf += chunk
    return s


def frames(s: socket.socket):
    buf = b""
    while True:
        chunk = s.recv(65536)
        if not chunk:
            return
        buf += chunk
        while (end := buf.find(b">")) >= 0:
            line, buf = buf[: end + 1].decode(), buf[end + 1:]
            parts = line.strip("<> ").split()
            if len(parts) >= 3 and parts[0] == "frame":
                data = bytes.fromhex(parts[3]) if len(parts) > 3 else b""
                yield can.Message(arbitration_id=int(parts[1], 16), data=data, is_extended_id=False,
                                  timestamp=float(parts[2]))


def line(frame: can.Message) -> bytes:
    data = " ".join(f"{b:02X}" for b in frame.data)
    return f"< send {frame.arbitration_id:03X} {len(frame.data)} {data} >".encode()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", type=Path)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--vehicle", type=int, default=3)
    ap.add_argument("--mode", default="ok")
    ap.add_argument("--from", dest="start", type=int, default=0)
    ap.add_argument("--at", type=int, nargs="*")
    ap.add_argument("--down", type=float, default=0.5)
    ap.add_argument("--copies", type=int, default=50)
    a = ap.parse_args()
    sc = load_scenario(a.scenario)
    codec = Codec.load(sc.dbc)
    core = EcuCore(codec, params.controller_params(sc), a.vehicle, params.timing(sc), params.ecu_failsafe(sc),
                   steps=params.steps(sc))
    sync_id = codec.message("SIM_Sync").frame_id
    cmd_id = codec.message(f"ECU_AccelCmd_{a.vehicle}").frame_id
    if a.mode == "noraw":
        s = connect(a.host, a.port, a.channel, raw=False)
        while s.recv(4096):
            pass
        return 0
    s = connect(a.host, a.port, a.channel)
    rebooted = False
    while True:
        for frame in frames(s):
            out = core.handle(frame)
            if core.ended:
                s.close()
                return 0
            if frame.arbitration_id != sync_id or not out:
                continue
            k = int(codec.decode(frame).signals["Step"])
            spoil = (k in a.at) if a.at else k >= a.start
            if spoil and a.mode == "crc":
                out = [can.Message(arbitration_id=f.arbitration_id, is_extended_id=False,
                                   data=bytes([f.data[0] ^ 0xFF, *f.data[1:]])) if f.arbitration_id == cmd_id else f
                       for f in out]
            elif spoil and a.mode == "counter":
                out = [codec.encode(f"ECU_AccelCmd_{a.vehicle}", codec.decode(f).signals, counter=k - 1)
                       if f.arbitration_id == cmd_id else f for f in out]
            elif spoil and a.mode == "reorder":
                out = out[::-1]
            elif spoil and a.mode == "status-first":  # BSM, status, command
                out = [out[0], out[2], out[1]]
            elif spoil and a.mode == "silent":
                out = []
            elif spoil and a.mode == "delay":
                time.sleep(a.down)
            elif spoil and a.mode == "flood":
                out = out * a.copies
            if out:
                s.sendall(b"".join(line(f) for f in out))
            if spoil and a.mode == "reboot" and not rebooted:
                rebooted = True
                s.close()
                time.sleep(a.down)
                s = connect(a.host, a.port, a.channel)
                core.bus_off()
                break
        else:
            return 0


if __name__ == "__main__":
    sys.exit(main())
