"""Generate the platoon DBC (``dbc/platoon.dbc``) with cantools' database API.

The per-vehicle messages are built as cantools ``Message``/``Signal``/``Node``
objects and written with ``cantools.database.dump_file``; no DBC text is
written by hand.  Vehicle 0 is the leader (replayed by the plant), followers
are 1..N.  All frames are standard 11-bit, little-endian (Intel), cycle 100 ms.

The IDs, code tables and E2E data IDs come from the step protocol (:mod:`bus.protocol`).

End-to-end protection (AUTOSAR E2E profile 2 as ``cantools.autosar`` computes
it): CRC in byte 0, 4-bit alive counter in the low nibble of byte 1.  Each
protected message carries the custom attributes ``E2EProfile`` = "P02" and
``E2EDataID`` (8-bit data ID): ECU_AccelCmd_i -> i, V2V_BSM_j -> 0x80 + j,
V2V_Rx_src_dst -> the data ID of V2V_BSM_src (the channel forwards the BSM
payload unchanged, so the CRC is end-to-end from sender ECU to receiver ECU).

SecOC (:mod:`bus.secoc`, used when a scenario's ``security`` is enabled): each protected message
has a cryptographic PDU, ``SEC_AccelCmd_i``, ``SEC_BSM_j``, ``SEC_Rx_src_dst`` (message link,
freshness value, truncated MAC), named by the protected message's attribute ``SecOCProtected``;
the cryptographic PDU's attribute ``SecOCAuthentic`` names the authentic PDU it authenticates.
"""

from __future__ import annotations

import argparse
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import cantools
from cantools.database.can import Database, Message, Node, Signal
from cantools.database.can.bus import Bus
from cantools.database.can.formats.dbc import DbcSpecifics
from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
from cantools.database.can.formats.dbc.dbc_attribute_definition import DbcAttributeDefinition
from cantools.database.conversion import BaseConversion
from cantools.typechecking import Choices

from bus.protocol import (
    BENCH_IDS,
    BITRATE,
    COUNTER_BITS,
    CYCLE_TIME_MS,
    E2E_ID_V2V_BASE,
    E2E_PROFILE,
    FAULT_KIND_CHOICES,
    ID_ACCEL_CMD,
    ID_CHAN_DONE,
    ID_CMD_MONITOR,
    ID_EGO,
    ID_RADAR,
    ID_SEC_ACCEL_CMD,
    ID_SEC_BSM,
    ID_SIM_FAULT,
    ID_SIM_SYNC,
    ID_STATUS,
    ID_V2V_BSM,
    MAX_FOLLOWERS,
    MODE_CHOICES,
    MONITOR_CHOICES,
    PHASE_CHOICES,
    SECOC_FV_BITS,
    SECOC_MAC_BYTES,
    SECOC_PDU_LENGTH,
    STEP_BITS,
    STEP_LOW_BITS,
    sec_rx_id,
    v2v_rx_id,
)

DEFAULT_FOLLOWERS = 32
DEFAULT_OUTPUT = "dbc/platoon.dbc"
BAUDRATE = BITRATE

# Vector's standard GenMsgSendType enumeration.
SEND_TYPES = [
    "Cyclic", "Spontaneous", "CyclicIfActive", "SpontaneousWithDelay",
    "CyclicAndSpontaneous", "CyclicAndSpontaneousWithDelay",
    "SpontaneousWithRepetition", "CyclicIfActiveAndSpontaneousWD",
    "CyclicIfActiveFast", "CyclicWithRepeatOnDemand", "none",
]

# Attribute definitions, in the order they appear in the file.
DEF_DBNAME = DbcAttributeDefinition("DBName", default_value="", type_name="STRING")
DEF_BUSTYPE = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
DEF_CYCLE = DbcAttributeDefinition(
    "GenMsgCycleTime", default_value=0, kind="BO_", type_name="INT", minimum=0, maximum=65535)
DEF_SEND_TYPE = DbcAttributeDefinition(
    "GenMsgSendType", default_value="Cyclic", kind="BO_", type_name="ENUM", choices=SEND_TYPES)
DEF_E2E_PROFILE = DbcAttributeDefinition(
    "E2EProfile", default_value="None", kind="BO_", type_name="ENUM", choices=["None", E2E_PROFILE])
DEF_E2E_DATA_ID = DbcAttributeDefinition(
    "E2EDataID", default_value=0, kind="BO_", type_name="INT", minimum=0, maximum=255)
#: 1 = a test-bench frame (bus.protocol.BENCH_IDS): carried out of band of the CAN medium
DEF_BENCH = DbcAttributeDefinition(
    "BenchFrame", default_value=0, kind="BO_", type_name="INT", minimum=0, maximum=1)
#: SecOC's secured I-PDU collection: on a cryptographic PDU the authentic PDU it authenticates,
#: on a protected message the cryptographic PDU that carries its authenticator
DEF_SECOC_AUTHENTIC = DbcAttributeDefinition("SecOCAuthentic", default_value="", kind="BO_", type_name="STRING")
DEF_SECOC_PROTECTED = DbcAttributeDefinition("SecOCProtected", default_value="", kind="BO_", type_name="STRING")


def ecu(i: int) -> str:
    return f"ECU_{i}"


def _sig(name: str, start: int, length: int, *, signed: bool = False, scale: float = 1,
         unit: str | None = None, receivers: Sequence[str], comment: str | None = None,
         choices: dict[int, str] | None = None) -> Signal:
    """An Intel signal whose [minimum, maximum] is the full raw range, scaled."""
    lo_raw, hi_raw = (-(1 << (length - 1)), (1 << (length - 1)) - 1) if signed else (0, (1 << length) - 1)
    lo: float
    hi: float
    if scale == 1:
        scale, lo, hi = 1, lo_raw, hi_raw
    else:
        # round() so that e.g. -32768 * 0.001 is written as -32.768, not -32.768000000000001
        lo, hi = round(lo_raw * scale, 9), round(hi_raw * scale, 9)
    table: Choices | None = None if choices is None else OrderedDict(choices)  # the type cantools declares
    return Signal(
        name=name, start=start, length=length, byte_order="little_endian", is_signed=signed,
        conversion=BaseConversion.factory(scale=scale, offset=0, choices=table),
        minimum=lo, maximum=hi, unit=unit, receivers=list(receivers), comment=comment,
    )


def _e2e_header(receivers: Sequence[str]) -> list[Signal]:
    return [
        _sig("CRC", 0, 8, receivers=receivers,
             comment="AUTOSAR E2E profile 2 CRC-8 (0x2F) over bytes 1.. and the E2EDataID"),
        _sig("Counter", 8, COUNTER_BITS, receivers=receivers, comment="E2E alive counter, step modulo 16"),
    ]


def _v2v_signals(receivers: Sequence[str]) -> list[Signal]:
    return _e2e_header(receivers) + [
        _sig("Position", 16, 32, signed=True, scale=0.01, unit="m", receivers=receivers,
             comment="Sender's longitudinal position"),
        _sig("Accel", 48, 16, signed=True, scale=0.001, unit="m/s^2", receivers=receivers,
             comment="Sender's acceleration command u(k)"),
    ]


def _sec_signals(receivers: Sequence[str]) -> list[Signal]:
    """The cryptographic PDU (bus.secoc): link, truncated freshness value, truncated MAC."""
    return [
        _sig("MessageLink", 0, 8, receivers=receivers, comment="Byte 0 (E2E CRC) of the authentic PDU"),
        _sig("FreshnessValue", 8, SECOC_FV_BITS, receivers=receivers,
             comment="Low 16 bits of the freshness value (the step k)"),
        _sig("Authenticator", 24, 8 * SECOC_MAC_BYTES, receivers=receivers,
             comment="AES-128-CMAC over DataID, authentic PDU and full freshness value, its 40 leading bits "
                     "(bytes 3-7 in MAC order)"),
    ]


def _sec_message(frame_id: int, name: str, sender: str, receivers: Sequence[str], authentic: str,
                 send_type: str = "Cyclic") -> Message:
    return _message(frame_id, name, SECOC_PDU_LENGTH, sender, _sec_signals(receivers),
                    f"SecOC cryptographic PDU of {authentic}, sent right after it", send_type=send_type,
                    secoc_authentic=authentic)


def _message(frame_id: int, name: str, length: int, sender: str, signals: list[Signal],
             comment: str, *, send_type: str = "Cyclic", e2e_data_id: int | None = None,
             secoc_authentic: str | None = None, secoc_protected: str | None = None) -> Message:
    attributes: OrderedDict = OrderedDict()
    attributes["GenMsgCycleTime"] = DbcAttribute(CYCLE_TIME_MS, DEF_CYCLE)
    attributes["GenMsgSendType"] = DbcAttribute(SEND_TYPES.index(send_type), DEF_SEND_TYPE)
    if e2e_data_id is not None:
        attributes["E2EProfile"] = DbcAttribute(DEF_E2E_PROFILE.choices.index(E2E_PROFILE), DEF_E2E_PROFILE)
        attributes["E2EDataID"] = DbcAttribute(e2e_data_id, DEF_E2E_DATA_ID)
    if frame_id in BENCH_IDS:
        attributes["BenchFrame"] = DbcAttribute(1, DEF_BENCH)
    if secoc_authentic is not None:
        attributes["SecOCAuthentic"] = DbcAttribute(secoc_authentic, DEF_SECOC_AUTHENTIC)
    if secoc_protected is not None:
        attributes["SecOCProtected"] = DbcAttribute(secoc_protected, DEF_SECOC_PROTECTED)
    return Message(
        frame_id=frame_id, name=name, length=length, signals=signals, comment=comment,
        senders=[sender], send_type=send_type, cycle_time=CYCLE_TIME_MS,
        dbc_specifics=DbcSpecifics(attributes=attributes), is_extended_frame=False, strict=True,
    )


def build_database(followers: int = DEFAULT_FOLLOWERS) -> Database:
    """The platoon database for ``followers`` followers (1..63) plus the leader."""
    if not 1 <= followers <= MAX_FOLLOWERS:
        raise ValueError(f"followers must be in 1..{MAX_FOLLOWERS}, got {followers}")
    n = followers
    ecus = [ecu(i) for i in range(1, n + 1)]

    messages = [
        _message(ID_SIM_SYNC, "SIM_Sync", 4, "PLANT",
                 [_sig("Step", 0, STEP_BITS, receivers=["CHANNEL", *ecus], comment="Step index k")],
                 "Step clock: the plant's sensor frames for step k are complete"),
        _message(ID_CHAN_DONE, "CHAN_Done", 6, "CHANNEL", [
            _sig("Step", 0, STEP_BITS, receivers=["PLANT"], comment="Step index k"),
            _sig("Delivered", 32, 8, receivers=["PLANT"], comment="V2V_Rx frames sent in step k"),
            _sig("Dropped", 40, 8, receivers=["PLANT"], comment="V2V links dropped in step k"),
        ], "Channel emulator finished step k"),
        _message(ID_SIM_FAULT, "SIM_Fault", 7, "PLANT", [
            _sig("Index", 0, 8, receivers=["CHANNEL", *ecus], comment="Fault number in the run's fault list"),
            _sig("Kind", 8, 8, receivers=["CHANNEL", *ecus], choices=FAULT_KIND_CHOICES),
            _sig("Phase", 16, 8, receivers=["CHANNEL", *ecus], choices=PHASE_CHOICES),
            _sig("Target", 24, 16, receivers=["CHANNEL", *ecus],
                 comment="Vehicle (0 = channel node), 0xF000 + i = a message of vehicle i, 0xFFFE = the plant, "
                         "0xFFFF = all"),
            _sig("Step", 40, STEP_LOW_BITS, receivers=["CHANNEL", *ecus], comment="Low 16 bits of the step index"),
        ], "Test bench: a scripted fault starts or ends with step k (sent before SIM_Sync(k))",
            send_type="Spontaneous"),
    ]
    for i in range(1, n + 1):
        messages.append(_message(
            ID_ACCEL_CMD + i, f"ECU_AccelCmd_{i}", 4, ecu(i), _e2e_header(["PLANT"]) + [
                _sig("AccelCmd", 16, 16, signed=True, scale=0.001, unit="m/s^2", receivers=["PLANT"],
                     comment="Acceleration command u_i(k)"),
            ], f"Acceleration command of follower {i}", e2e_data_id=i, secoc_protected=f"SEC_AccelCmd_{i}"))
    for i in range(1, n + 1):
        messages.append(_sec_message(ID_SEC_ACCEL_CMD + i, f"SEC_AccelCmd_{i}", ecu(i), ["PLANT"],
                                     f"ECU_AccelCmd_{i}"))
    for i in range(1, n + 1):
        messages.append(_message(ID_RADAR + i, f"PLANT_Radar_{i}", 5, "PLANT", [
            _sig("Range", 0, 16, scale=0.01, unit="m", receivers=[ecu(i)],
                 comment=f"Bumper-to-bumper gap to vehicle {i - 1}"),
            _sig("RangeRate", 16, 16, signed=True, scale=0.01, unit="m/s", receivers=[ecu(i)],
                 comment=f"Speed of vehicle {i - 1} minus own speed"),
            _sig("Valid", 32, 1, receivers=[ecu(i)], comment="1 = target tracked"),
        ], f"Radar of follower {i}"))
    for i in range(1, n + 1):
        messages.append(_message(ID_EGO + i, f"PLANT_Ego_{i}", 8, "PLANT", [
            _sig("Position", 0, 32, signed=True, scale=0.01, unit="m", receivers=[ecu(i)]),
            _sig("Speed", 32, 16, scale=0.01, unit="m/s", receivers=[ecu(i)]),
            _sig("Accel", 48, 16, signed=True, scale=0.001, unit="m/s^2", receivers=[ecu(i)]),
        ], f"Ego motion of follower {i}"))
    for j in range(0, n + 1):
        sender = "PLANT" if j == 0 else ecu(j)
        messages.append(_message(
            ID_V2V_BSM + j, f"V2V_BSM_{j}", 8, sender, _v2v_signals(["CHANNEL"]),
            f"Basic safety message of vehicle {j}" + (" (leader, sent by the plant)" if j == 0 else ""),
            e2e_data_id=E2E_ID_V2V_BASE + j, secoc_protected=f"SEC_BSM_{j}"))
    for j in range(0, n + 1):
        messages.append(_sec_message(ID_SEC_BSM + j, f"SEC_BSM_{j}", "PLANT" if j == 0 else ecu(j), ["CHANNEL"],
                                     f"V2V_BSM_{j}"))
    for dst in range(1, n + 1):
        for src in (dst - 1, dst - 2):
            if src < 0:
                continue
            messages.append(_message(
                v2v_rx_id(src, dst), f"V2V_Rx_{src}_{dst}", 8, "CHANNEL", _v2v_signals([ecu(dst)]),
                f"V2V_BSM_{src} delivered to vehicle {dst}; payload forwarded unchanged",
                send_type="CyclicIfActive", e2e_data_id=E2E_ID_V2V_BASE + src, secoc_protected=f"SEC_Rx_{src}_{dst}"))
    for dst in range(1, n + 1):
        for src in (dst - 1, dst - 2):
            if src >= 0:
                messages.append(_sec_message(sec_rx_id(src, dst), f"SEC_Rx_{src}_{dst}", "CHANNEL", [ecu(dst)],
                                             f"V2V_Rx_{src}_{dst}", send_type="CyclicIfActive"))
    for i in range(1, n + 1):
        messages.append(_message(ID_STATUS + i, f"ECU_Status_{i}", 8, ecu(i), [
            _sig("Mode", 0, 3, receivers=["PLANT"], choices=MODE_CHOICES, comment="Active controller"),
            _sig("Alpha", 3, 1, receivers=["PLANT"], comment="Fresh valid V2V frame from i-1"),
            _sig("Beta", 4, 1, receivers=["PLANT"], comment="Fresh valid V2V frame from i-2"),
            _sig("Counter", 8, COUNTER_BITS, receivers=["PLANT"], comment="Alive counter, step modulo 16"),
            _sig("SpacingError", 16, 16, signed=True, scale=0.01, unit="m", receivers=["PLANT"]),
            _sig("RejectedFrames", 32, 8, receivers=["PLANT"],
                 comment="Frames rejected by counter/CRC/freshness in this step (saturating)"),
            _sig("Step", 40, STEP_LOW_BITS, receivers=["PLANT"], comment="Low 16 bits of the step index"),
            _sig("RadarHold", 56, 1, receivers=["PLANT"], comment="No fresh valid radar: range dead-reckoned"),
            _sig("EgoHold", 57, 1, receivers=["PLANT"], comment="No fresh ego frame: speed dead-reckoned"),
            _sig("Transfer", 58, 1, receivers=["PLANT"],
                 comment="Bumpless transfer: command ramps from the applied acceleration"),
            _sig("Distrust", 59, 1, receivers=["PLANT"],
                 comment="Misbehaviour detection: i-1's BSMs disagree with the radar, its link counts as down"),
        ], f"Status of follower {i}"))
    messages.append(_message(ID_CMD_MONITOR, "PLANT_CmdMonitor", 8, "PLANT", [
        _sig("Vehicle", 0, 8, receivers=[]),
        _sig("State", 8, 8, receivers=[], choices=MONITOR_CHOICES,
             comment="Command fallback: OK, HOLD (last command held), DECEL (comfortable braking)"),
        _sig("MissingSteps", 16, 8, receivers=[], comment="Steps without a valid command (saturating)"),
        _sig("RejectedCmds", 24, 8, receivers=[], comment="Commands rejected by the E2E check in this step"),
        _sig("Applied", 32, 16, signed=True, scale=0.001, unit="m/s^2", receivers=[],
             comment="Acceleration applied over the step"),
        _sig("Step", 48, STEP_LOW_BITS, receivers=[], comment="Low 16 bits of the step index"),
    ], "Plant's command monitor: sent for a vehicle whose command is missing, rejected or just restored",
        send_type="Spontaneous"))

    nodes = [
        Node("PLANT", comment="Vehicle dynamics, NGSIM leader replay, sensors, step clock"),
        Node("CHANNEL", comment="V2V channel emulator (drop / deliver)"),
        *[Node(ecu(i), comment=f"CACC-DIFT controller of follower {i}") for i in range(1, n + 1)],
    ]
    definitions: OrderedDict = OrderedDict(
        (d.name, d) for d in (DEF_DBNAME, DEF_BUSTYPE, DEF_CYCLE, DEF_SEND_TYPE, DEF_E2E_PROFILE, DEF_E2E_DATA_ID,
                              DEF_BENCH, DEF_SECOC_AUTHENTIC, DEF_SECOC_PROTECTED))
    db_attributes: OrderedDict = OrderedDict([
        ("DBName", DbcAttribute("platoon", DEF_DBNAME)),
        ("BusType", DbcAttribute("CAN", DEF_BUSTYPE)),
    ])
    bus = Bus("platoon", baudrate=BAUDRATE,
              comment=f"ecu-sim CACC platoon: leader + {n} followers, generated by bus/dbcgen.py")
    return Database(
        messages=messages, nodes=nodes, buses=[bus], version="",
        dbc_specifics=DbcSpecifics(attributes=db_attributes, attribute_definitions=definitions),
        strict=True,
    )


def write_dbc(path: str | Path, followers: int = DEFAULT_FOLLOWERS) -> Path:
    """Write the database for ``followers`` to ``path`` (deterministic text)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cantools.database.dump_file(build_database(followers), str(path), database_format="dbc")
    return path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ecu-sim dbc", description="Generate the platoon DBC file.")
    parser.add_argument("--followers", type=int, default=DEFAULT_FOLLOWERS,
                        help=f"number of followers, 1..{MAX_FOLLOWERS} (default {DEFAULT_FOLLOWERS})")
    parser.add_argument("--output", default=DEFAULT_OUTPUT, help=f"output path (default {DEFAULT_OUTPUT})")
    args = parser.parse_args(argv)
    if not 1 <= args.followers <= MAX_FOLLOWERS:
        parser.error(f"--followers must be in 1..{MAX_FOLLOWERS}")
    path = write_dbc(args.output, args.followers)
    db = build_database(args.followers)
    print(f"wrote {path}: {len(db.messages)} messages, {len(db.nodes)} nodes ({args.followers} followers)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
