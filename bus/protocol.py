"""The step protocol: every ID, counter rule and code table that crosses the bus, written once.

The DBC generator (:mod:`bus.dbcgen`) builds ``dbc/platoon.dbc`` from these tables, and every
node reads them (DESIGN sections 3-4).  Vehicle 0 is the leader, followers are 1..N.

ID plan (lower ID = higher priority on CAN arbitration)::

    0x010 SIM_Sync, 0x011 CHAN_Done, 0x012 SIM_Fault   sync, fault announcements
    0x100+i ECU_AccelCmd_i                   commands
    0x140+i SEC_AccelCmd_i                   its SecOC cryptographic PDU (bus.secoc)
    0x200+i PLANT_Radar_i, 0x280+i PLANT_Ego_i   sensors
    0x400+j V2V_BSM_j, 0x480+2*dst+(dst-src-1) V2V_Rx_src_dst   V2V
    0x440+j SEC_BSM_j, 0x500+2*dst+(dst-src-1) SEC_Rx_src_dst   their cryptographic PDUs
    0x600+i ECU_Status_i, 0x640 PLANT_CmdMonitor   status
"""

from __future__ import annotations

from enum import IntEnum

#: followers the 11-bit ID plan can address (0x100 + i < 0x140, 0x480 + 2 * 63 + 1 < 0x500; the SecOC
#: PDUs: 0x140 + i < 0x200, 0x440 + j < 0x480, 0x500 + 2 * 63 + 1 < 0x600)
MAX_FOLLOWERS = 63
CYCLE_TIME_MS = 100
BITRATE = 500_000  # the DBC bus's nominal bitrate

# ---- IDs ----------------------------------------------------------------------------------

ID_SIM_SYNC = 0x010
ID_CHAN_DONE = 0x011
ID_SIM_FAULT = 0x012
ID_ACCEL_CMD = 0x100
ID_RADAR = 0x200
ID_EGO = 0x280
ID_V2V_BSM = 0x400
ID_V2V_RX = 0x480
ID_STATUS = 0x600
#: SecOC cryptographic PDUs (bus.secoc), each sent right after the authentic PDU it authenticates
ID_SEC_ACCEL_CMD = 0x140
ID_SEC_BSM = 0x440
ID_SEC_RX = 0x500
ID_CMD_MONITOR = 0x640
#: the dos_flood attack's frames: the highest priority an 11-bit ID has (issue 14)
ID_DOS_FLOOD = 0x000
#: the test bench's own frames (the step clock, the channel's done, fault announcements): out of
#: band of the CAN medium (DBC attribute ``BenchFrame`` = 1), never vehicle traffic
BENCH_IDS = frozenset({ID_SIM_SYNC, ID_CHAN_DONE, ID_SIM_FAULT})


def v2v_rx_id(src: int, dst: int) -> int:
    """Frame ID of the channel's forward of V2V_BSM_src to ECU_dst (src = dst-1 or dst-2)."""
    return ID_V2V_RX + 2 * dst + (dst - src - 1)


def sec_rx_id(src: int, dst: int) -> int:
    """Frame ID of the channel's forward of SEC_BSM_src to ECU_dst, right after V2V_Rx_src_dst."""
    return ID_SEC_RX + 2 * dst + (dst - src - 1)


# ---- counters and the step clock -----------------------------------------------------------

#: SIM_Sync Step value that ends the run: every node exits
END_OF_RUN = 0xFFFFFFFF
STEP_BITS = 32  # SIM_Sync.Step, CHAN_Done.Step
COUNTER_BITS = 4  # the E2E alive counter (and ECU_Status.Counter)
COUNTER_MODULO = 1 << COUNTER_BITS
STEP_LOW_BITS = 16  # status, monitor and fault frames carry the low 16 bits of the step
STEP_LOW_MASK = (1 << STEP_LOW_BITS) - 1


def counter_of(k: int) -> int:
    """The alive counter of step k's frames (AUTOSAR E2E profile 2: the counter wraps)."""
    return k % COUNTER_MODULO


def counter_lag(counter: int, k: int) -> int:
    """How many steps before step k a frame with this counter was sent (0..15, modulo the wrap)."""
    return (k - counter) % COUNTER_MODULO


# ---- end-to-end protection -----------------------------------------------------------------

E2E_PROFILE = "P02"  # AUTOSAR E2E profile 2 (DBC attribute E2EProfile)
E2E_ID_V2V_BASE = 0x80  # E2EDataID of V2V_BSM_j is 0x80 + j; of ECU_AccelCmd_i, i

# ---- authentication (bus.secoc: SecOC cryptographic PDUs) ------------------------------------

SECOC_PDU_LENGTH = 8  # message link (1 byte), truncated freshness value (2), truncated MAC (5)
SECOC_FV_BITS = 16  # freshness value bits carried (SecOCFreshnessValueTruncLength)
SECOC_MAC_BYTES = 5  # MAC bytes carried, its leading 40 bits (SecOCAuthInfoTruncLength)


# ---- code tables ---------------------------------------------------------------------------


class Mode(IntEnum):
    """The four controllers of the paper's Fig. 2; values are ECU_Status Mode's choices."""

    CACC1 = 0  # alpha = 1, beta = 1
    CACC2 = 1  # alpha = 1, beta = 0
    CACC3 = 2  # alpha = 0, beta = 1
    ACC = 3  # alpha = 0, beta = 0

    @classmethod
    def from_links(cls, alpha: int, beta: int) -> Mode:
        return _MODE_OF[(alpha, beta)]

    @property
    def alpha(self) -> int:
        return 1 if self in (Mode.CACC1, Mode.CACC2) else 0

    @property
    def beta(self) -> int:
        return 1 if self in (Mode.CACC1, Mode.CACC3) else 0


_MODE_OF = {(1, 1): Mode.CACC1, (1, 0): Mode.CACC2, (0, 1): Mode.CACC3, (0, 0): Mode.ACC}

FAULT = 7  # ECU_Status Mode of the fail-safe state
NO_STATUS = -2  # recorded mode of a follower whose ECU said nothing that step (crashed, hung, off)
LEADER_MODE = -1  # recorded mode of vehicle 0
#: ECU_Status Mode choices (the DBC's value table)
MODE_CHOICES = {m.value: m.name for m in Mode} | {FAULT: "FAULT"}
#: names of every recorded mode value (trajectory.csv, events, figures)
MODE_NAMES = MODE_CHOICES | {NO_STATUS: "NONE", LEADER_MODE: "LEADER"}

#: ECU_Status flag bits, as the plant records them (signal names RadarHold, EgoHold, Transfer,
#: Distrust: the misbehaviour detector distrusts the predecessor, ecu.misbehaviour)
RADAR_HOLD, EGO_HOLD, TRANSFER, DISTRUST = 1, 2, 4, 8
FLAG_SIGNALS = ((RADAR_HOLD, "RadarHold"), (EGO_HOLD, "EgoHold"), (TRANSFER, "Transfer"), (DISTRUST, "Distrust"))
#: each flag's events when it is set and cleared
FLAG_EVENTS = ((RADAR_HOLD, "radar_hold_on", "radar_hold_off"), (EGO_HOLD, "ego_hold_on", "ego_hold_off"),
               (TRANSFER, "transfer_on", "transfer_off"), (DISTRUST, "v2v_distrust", "v2v_trust"))

#: PLANT_CmdMonitor State values
MONITOR_OK, MONITOR_HOLD, MONITOR_DECEL = 0, 1, 2
MONITOR_CHOICES = {MONITOR_OK: "OK", MONITOR_HOLD: "HOLD", MONITOR_DECEL: "DECEL"}

#: fault kinds and their SIM_Fault Kind codes (the scenario's ``faults:`` list uses the names)
FAULT_KIND_CODES = {"link_down": 1, "v2v_blackout": 2, "burst_loss": 3, "v2v_delay": 4, "ecu_crash": 5,
                    "ecu_hang": 6, "ecu_restart": 7, "frame_corrupt": 8, "frame_drop": 9, "babbling_node": 10,
                    "node_bus_off": 11, "radar_dropout": 12, "radar_noise": 13,
                    "bit_errors": 14, "spoof": 15, "replay": 16, "falsify": 17, "dos_flood": 18,
                    "bus_off_attack": 19}
FAULT_KINDS = tuple(FAULT_KIND_CODES)
FAULT_KIND_CHOICES = {code: name.upper() for name, code in FAULT_KIND_CODES.items()}
#: the attacks of issue 14 (an attacker node on the bus; falsify: an insider ECU)
ATTACK_KINDS = ("spoof", "replay", "falsify", "dos_flood", "bus_off_attack")
#: faults the supervisor carries out on processes (the plant pauses at their edges in lockstep)
PROCESS_KINDS = ("ecu_crash", "ecu_hang", "ecu_restart", "babbling_node", "node_bus_off")
#: SIM_Fault Phase values
PHASE_START, PHASE_END = 1, 2
PHASE_CHOICES = {PHASE_START: "START", PHASE_END: "END"}
#: SIM_Fault Target values other than a vehicle number
TARGET_MESSAGE_FLAG, TARGET_PLANT, TARGET_ALL = 0xF000, 0xFFFE, 0xFFFF
#: messages frame faults may name: base name -> E2E protected
FRAME_FAULT_MESSAGES = {"ECU_AccelCmd": True, "V2V_BSM": True, "PLANT_Radar": False, "PLANT_Ego": False}
