"""Worst-case response times of CAN messages: schedulability analysis of a classic CAN bus.

Pure (no I/O).  The analysis is the revised one of Davis, Burns, Bril and Lukkien 2007,
"Controller Area Network (CAN) schedulability analysis: refuted, revisited and revised",
Real-Time Systems 35:239-272, section 5 (fixed-priority non-preemptive, no errors).  Every
message m is a periodic (or sporadic, T_m = minimum inter-arrival) stream with period T_m,
deadline D_m (default T_m) and queuing jitter J_m; its priority is its place in CAN arbitration
(:func:`priority_key`).  With tau_bit the bit time:

* C_m = (g + 8 s_m + 13 + floor((g + 8 s_m - 1) / 4)) tau_bit, g = 34 (11-bit ID) or 54 (29-bit),
  s_m data bytes: :func:`bus.stats.frame_bits` with ``stuffing="max"`` (eq. 5 of the paper).
* B_m = max over lower-priority k of C_k (0 for the lowest): one frame already on the wire.
* the priority level-m busy period t_m = B_m + sum_{k in hep(m)} ceil((t_m + J_k) / T_k) C_k,
  iterated from C_m; it is bounded iff the utilisation of hep(m) is below 1 (else R_m = inf).
* Q_m = ceil((t_m + J_m) / T_m) instances of m in it; for q = 0 .. Q_m - 1
  w_m(q) = B_m + q C_m + sum_{k in hp(m)} ceil((w_m(q) + J_k + tau_bit) / T_k) C_k, iterated from
  w_m(q-1) + C_m (B_m for q = 0; w_m(q) >= w_m(q-1) + C_m, so this starts below the least fixed
  point), and R_m(q) = J_m + w_m(q) - q T_m + C_m.  R_m = max_q R_m(q).

By default (as the paper's algorithm) a message's iteration stops as soon as a value gives
J_m + w - q T_m + C_m > D_m: the message misses its deadline and the R reported is that value,
a lower bound of the true worst case (:attr:`MessageResult.r_exact` is False).  With
``stop_at_deadline=False`` every bounded iteration runs to its fixed point.

Time is counted in bit times (tau_bit = 1) as exact fractions: C and B are integers, a period
of 2.5 ms at 125 kbit/s is 312.5 bit times; seconds appear only in the results' ``*_s`` fields.

:func:`measured` gives the response times of the frames a run of the CAN medium
(:mod:`bus.medium`) delivered, counted as R is: from the release to the end of the intermission.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

from bus.errors import ConfigError
from bus.medium import INTERMISSION, Delivered
from bus.protocol import ID_CHAN_DONE, ID_SIM_FAULT, ID_SIM_SYNC, MAX_FOLLOWERS
from bus.stats import frame_bits

#: the test bench's out-of-band frames (its step clock and fault announcements, not vehicle traffic)
BENCH_MESSAGES = {ID_SIM_SYNC: "SIM_Sync", ID_CHAN_DONE: "CHAN_Done", ID_SIM_FAULT: "SIM_Fault"}

_MAX_STANDARD_ID = 0x7FF
_MAX_EXTENDED_ID = 0x1FFFFFFF
_VEHICLE_SUFFIX = re.compile(r"_(\d+)$")

Number = int | float | Fraction


class RtaError(ConfigError, ValueError):
    """A message set the analysis cannot take (bad period, duplicate ID, missing cycle time)."""


def _exact(value: Number, what: str) -> Fraction:
    """``value`` as an exact fraction; a float by its shortest decimal (0.0025 -> 1/400)."""
    if isinstance(value, bool):
        raise RtaError(f"{what}: expected a number, got {value!r}")
    if isinstance(value, float):
        if not math.isfinite(value):
            raise RtaError(f"{what}: expected a finite number, got {value!r}")
        return Fraction(repr(value))
    if isinstance(value, (int, Fraction)):
        return Fraction(value)
    raise RtaError(f"{what}: expected a number, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class CanMessage:
    """One message stream: its frame, period, deadline (default: the period) and queuing jitter."""

    name: str
    frame_id: int
    is_extended: bool = False
    dlc: int
    period_s: Number
    deadline_s: Number | None = None
    jitter_s: Number = 0

    def __post_init__(self) -> None:
        top = _MAX_EXTENDED_ID if self.is_extended else _MAX_STANDARD_ID
        if isinstance(self.frame_id, bool) or not isinstance(self.frame_id, int) or not 0 <= self.frame_id <= top:
            raise RtaError(f"{self.name}: frame ID {self.frame_id!r} is not a "
                           f"{'29' if self.is_extended else '11'}-bit identifier")
        if isinstance(self.dlc, bool) or not isinstance(self.dlc, int) or not 0 <= self.dlc <= 8:
            raise RtaError(f"{self.name}: DLC {self.dlc!r} is not 0..8 (classic CAN)")
        if self.period <= 0:
            raise RtaError(f"{self.name}: period must be positive, got {self.period_s!r} s")
        if self.deadline <= 0:
            raise RtaError(f"{self.name}: deadline must be positive, got {self.deadline_s!r} s")
        if self.jitter < 0:
            raise RtaError(f"{self.name}: jitter must not be negative, got {self.jitter_s!r} s")

    # exact values in seconds
    @property
    def period(self) -> Fraction:
        return _exact(self.period_s, f"{self.name}: period")

    @property
    def deadline(self) -> Fraction:
        return self.period if self.deadline_s is None else _exact(self.deadline_s, f"{self.name}: deadline")

    @property
    def jitter(self) -> Fraction:
        return _exact(self.jitter_s, f"{self.name}: jitter")

    @property
    def id_text(self) -> str:
        return f"{self.frame_id:08X}" if self.is_extended else f"{self.frame_id:03X}"


def priority_key(frame_id: int, is_extended: bool) -> tuple[int, int, int]:
    """CAN arbitration order, smallest first: the 11-bit base ID, then a standard frame before an
    extended one with the same base ID (its RTR bit is dominant where the extended frame's SRR is
    recessive), then the 18-bit ID extension."""
    if is_extended:
        return (frame_id >> 18) & _MAX_STANDARD_ID, 1, frame_id & 0x3FFFF
    return frame_id, 0, 0


def frame_time_bits(dlc: int, is_extended: bool = False) -> int:
    """C_m in bit times: the longest the frame can take on the wire (tight worst-case stuffing)."""
    return frame_bits(dlc, is_extended, "max")


@dataclass(frozen=True)
class Instance:
    """Instance q of a message in its busy period: queuing delay w and response time R, in bit times."""

    q: int
    w_bits: Fraction
    r_bits: Fraction
    exact: bool  # False: the iteration stopped early (deadline passed), w and R are lower bounds


@dataclass(frozen=True)
class MessageResult:
    message: CanMessage
    priority: int  # 0 = highest
    bitrate: int
    c_bits: int
    b_bits: int
    #: utilisation of this message and every higher-priority one (hep(m))
    utilisation_hep: Fraction
    #: the level-m busy period t_m in bit times, None if unbounded (utilisation_hep >= 1)
    busy_bits: Fraction | None
    #: Q_m, None if the busy period is unbounded
    q_count: int | None
    #: the instances analysed (all Q_m, or up to the first that misses its deadline)
    instances: tuple[Instance, ...]
    #: R_m in bit times, None if unbounded
    r_bits: Fraction | None
    #: R_m is exact (False: a lower bound, the iteration stopped past the deadline; or unbounded)
    r_exact: bool
    schedulable: bool

    @property
    def name(self) -> str:
        return self.message.name

    def _s(self, bits: Fraction | int) -> float:
        return float(Fraction(bits) / self.bitrate)

    @property
    def c_s(self) -> float:
        return self._s(self.c_bits)

    @property
    def b_s(self) -> float:
        return self._s(self.b_bits)

    @property
    def busy_s(self) -> float:
        return math.inf if self.busy_bits is None else self._s(self.busy_bits)

    @property
    def responses_s(self) -> list[float]:
        """R_m(q) for each analysed instance, in seconds."""
        return [self._s(i.r_bits) for i in self.instances]

    @property
    def r_s(self) -> float:
        """R_m in seconds (math.inf if unbounded)."""
        return math.inf if self.r_bits is None else self._s(self.r_bits)

    @property
    def deadline_bits(self) -> Fraction:
        return self.message.deadline * self.bitrate

    @property
    def slack_s(self) -> float:
        """D_m - R_m in seconds (-inf if R_m is unbounded; an upper bound if R_m is a lower bound)."""
        return -math.inf if self.r_bits is None else self._s(self.deadline_bits - self.r_bits)

    def to_dict(self) -> dict[str, Any]:
        m = self.message
        return {
            "id": m.id_text, "name": m.name, "extended": m.is_extended, "dlc": m.dlc, "priority": self.priority,
            "period_s": float(m.period), "deadline_s": float(m.deadline), "jitter_s": float(m.jitter),
            "c_s": self.c_s, "b_s": self.b_s, "c_bits": self.c_bits, "b_bits": self.b_bits,
            "busy_period_s": None if self.busy_bits is None else self.busy_s, "q": self.q_count,
            "responses_s": self.responses_s,
            "r_s": None if self.r_bits is None else self.r_s,
            "r_kind": "unbounded" if self.r_bits is None else "exact" if self.r_exact else "lower_bound",
            "slack_s": None if self.r_bits is None else self.slack_s,
            "schedulable": self.schedulable,
        }


@dataclass(frozen=True)
class Analysis:
    bitrate: int
    #: per message, highest priority first
    results: tuple[MessageResult, ...]
    #: bus utilisation sum C_m / T_m (exact)
    utilisation_exact: Fraction
    stop_at_deadline: bool = True
    _by_name: dict[str, MessageResult] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._by_name.update({r.name: r for r in self.results})

    @property
    def utilisation(self) -> float:
        return float(self.utilisation_exact)

    @property
    def schedulable(self) -> bool:
        return all(r.schedulable for r in self.results)

    @property
    def misses(self) -> list[MessageResult]:
        return [r for r in self.results if not r.schedulable]

    @property
    def worst(self) -> MessageResult | None:
        """The message with the largest R: the lowest-priority one if several share it, the
        highest-priority one among messages with an unbounded busy period."""
        if not self.results:
            return None
        return max(self.results, key=lambda r: (1, 0, -r.priority) if r.r_bits is None else (0, r.r_bits, r.priority))

    @property
    def worst_names(self) -> list[str]:
        """Every message whose R equals the worst (bounded) R; [] if any is unbounded."""
        worst = self.worst
        if worst is None or worst.r_bits is None:
            return []
        return [r.name for r in self.results if r.r_bits == worst.r_bits]

    def __getitem__(self, name: str) -> MessageResult:
        return self._by_name[name]

    def to_dict(self) -> dict[str, Any]:
        worst = self.worst
        return {
            "method": "Davis, Burns, Bril, Lukkien 2007, section 5 (revised analysis, no errors)",
            "bitrate": self.bitrate, "messages": len(self.results), "utilisation": self.utilisation,
            "schedulable": self.schedulable, "misses": [r.name for r in self.misses],
            "worst": None if worst is None else worst.name,
            "stop_at_deadline": self.stop_at_deadline,
            "results": [r.to_dict() for r in self.results],
        }


def analyse(messages: Iterable[CanMessage], bitrate: int, *, stop_at_deadline: bool = True) -> Analysis:
    """Worst-case response time of every message at ``bitrate`` bit/s (module docstring)."""
    if isinstance(bitrate, bool) or not isinstance(bitrate, int) or bitrate <= 0:
        raise RtaError(f"bitrate must be a positive integer (bit/s), got {bitrate!r}")
    msgs = sorted(messages, key=lambda m: priority_key(m.frame_id, m.is_extended))
    seen: dict[tuple[int, int, int], str] = {}
    for m in msgs:
        key = priority_key(m.frame_id, m.is_extended)
        if key in seen:
            raise RtaError(f"{m.name} and {seen[key]} have the same identifier {m.id_text} "
                           "(CAN arbitration needs unique IDs)")
        seen[key] = m.name
    n = len(msgs)
    # exact bit times, then integers in units of 1/scale bit time (scale = common denominator)
    t_f = [m.period * bitrate for m in msgs]
    d_f = [m.deadline * bitrate for m in msgs]
    j_f = [m.jitter * bitrate for m in msgs]
    scale = 1
    for x in (*t_f, *d_f, *j_f):
        scale = math.lcm(scale, x.denominator)
    c_bits = [frame_time_bits(m.dlc, m.is_extended) for m in msgs]
    c = [x * scale for x in c_bits]
    t = [int(x * scale) for x in t_f]
    d = [int(x * scale) for x in d_f]
    j = [int(x * scale) for x in j_f]
    # B_m: the longest lower-priority frame (suffix maximum)
    b = [0] * n
    for i in range(n - 2, -1, -1):
        b[i] = max(b[i + 1], c[i + 1])
    results = []
    hp: dict[tuple[int, int], int] = {}  # (T_k, J_k) -> sum of C_k over hp(m): one term per group
    u_hep = Fraction(0)
    for i, m in enumerate(msgs):
        u_hep += Fraction(c[i], t[i])
        hep = dict(hp)
        hep[(t[i], j[i])] = hep.get((t[i], j[i]), 0) + c[i]
        results.append(_analyse_one(m, i, bitrate, scale, c[i], t[i], d[i], j[i], b[i], hp, hep, u_hep,
                                    stop_at_deadline))
        hp = hep
    return Analysis(bitrate, tuple(results), u_hep, stop_at_deadline)


def _analyse_one(m: CanMessage, i: int, bitrate: int, scale: int, c: int, t: int, d: int, j: int, b: int,
                 hp: dict[tuple[int, int], int], hep: dict[tuple[int, int], int], u_hep: Fraction,
                 stop: bool) -> MessageResult:
    """One message, in integer units of 1/scale bit time (tau_bit = scale)."""
    def bits(x: int) -> Fraction:
        return Fraction(x, scale)

    def result(busy: int | None, q_count: int | None, instances: list[Instance], r: int | None, exact: bool,
               ok: bool) -> MessageResult:
        return MessageResult(m, i, bitrate, c // scale, b // scale, u_hep, None if busy is None else bits(busy),
                             q_count, tuple(instances), None if r is None else bits(r), exact, ok)

    if u_hep >= 1:  # the level-m busy period never ends
        return result(None, None, [], None, False, False)
    tau = scale
    busy = c  # t_m, from C_m
    while True:
        nxt = b + sum(-(-(busy + jk) // tk) * ck for (tk, jk), ck in hep.items())
        if nxt == busy:
            break
        busy = nxt
    q_count = -(-(busy + j) // t)
    instances: list[Instance] = []
    worst: int | None = None
    exact, ok = True, True
    w = b  # w_m(q-1) + C_m for q > 0
    for q in range(q_count):
        base = b + q * c
        w = max(w, base)
        missed = converged = False
        while True:
            nxt = base + sum(-(-(w + jk + tau) // tk) * ck for (tk, jk), ck in hp.items())
            converged = nxt == w
            w = nxt
            r = j + w - q * t + c
            if r > d:
                missed = True
                if stop and not converged:
                    break
            if converged:
                break
        instances.append(Instance(q, bits(w), bits(r), exact=converged))
        worst = r if worst is None or r > worst else worst
        if missed:
            ok = False
            exact = exact and converged
            if stop:
                break
        w += c
    return result(busy, q_count, instances, worst, exact, ok)


# ---- the message set of a DBC -------------------------------------------------------------


def vehicle_of(name: str) -> int | None:
    """The vehicle a platoon message belongs to: the number its name ends in (``PLANT_Radar_3`` -> 3,
    ``V2V_Rx_1_3`` -> 3, the receiver), None for a message of no vehicle (``PLANT_CmdMonitor``)."""
    match = _VEHICLE_SUFFIX.search(name)
    return int(match.group(1)) if match else None


def is_bench(frame_id: int, is_extended: bool, name: str) -> bool:
    """One of the test bench's out-of-band frames (SIM_Sync, CHAN_Done, SIM_Fault)?"""
    return (not is_extended and frame_id in BENCH_MESSAGES) or name in BENCH_MESSAGES.values()


def dbc_followers(db: Any) -> int:
    """Followers a platoon DBC defines (its ECU_AccelCmd_i messages)."""
    return sum(1 for m in _database(db).messages if m.name.startswith("ECU_AccelCmd_"))


def _database(db: Any) -> Any:
    if hasattr(db, "db") and hasattr(db, "decode"):  # bus.codec.Codec
        return db.db
    if not hasattr(db, "messages"):
        raise RtaError(f"expected a cantools Database or a Codec, got {type(db).__name__}")
    return db


def secoc_base(msg: Any) -> str | None:
    """The protected message a SecOC cryptographic PDU authenticates, by base name (``ECU_AccelCmd``,
    ``V2V_BSM`` also for the forwards' ``SEC_Rx``), from its DBC attribute ``SecOCAuthentic``; None
    for any other message."""
    dbc = getattr(msg, "dbc", None)
    attr = None if dbc is None else dbc.attributes.get("SecOCAuthentic")
    if attr is None or not attr.value:
        return None
    base = re.sub(r"(_\d+)+$", "", str(attr.value))
    return "V2V_BSM" if base == "V2V_Rx" else base


def messages_from_dbc(db_or_codec: Any, followers: int | None = None, *, include_bench: bool = False,
                      deadline_factor: Number = 1, jitter_s: Number = 0,
                      secoc: Iterable[str] = ()) -> list[CanMessage]:
    """The message set of a cantools Database (or a :class:`bus.codec.Codec`).

    Every message with its DLC and, as its period, its ``GenMsgCycleTime`` attribute (ms; the
    step protocol's 100 ms; for a spontaneous message read as its minimum inter-arrival time);
    deadline = ``deadline_factor`` x period, jitter ``jitter_s``.  The bench's SIM_Sync,
    CHAN_Done and SIM_Fault (:data:`BENCH_MESSAGES`) are left out unless ``include_bench``; the
    SecOC cryptographic PDUs (sent only with authentication on) unless ``secoc`` names the message
    they protect (``ECU_AccelCmd``, ``V2V_BSM``).
    ``followers`` = N keeps the messages of vehicles 0..N only (a name ending in ``_i``, i <= N;
    ``V2V_Rx_s_d`` with d <= N) and the messages of no vehicle.  RtaError if the DBC has fewer
    followers, or a message left in has no cycle time.
    """
    db = _database(db_or_codec)
    if followers is not None:
        if isinstance(followers, bool) or not isinstance(followers, int) or not 1 <= followers <= MAX_FOLLOWERS:
            raise RtaError(f"followers must be in 1..{MAX_FOLLOWERS}, got {followers!r}")
        have = dbc_followers(db)
        if have < followers:
            raise RtaError(f"{followers} followers, but the DBC defines {have} "
                           "(regenerate it with `ecu-sim dbc --followers N`)")
    factor = _exact(deadline_factor, "deadline factor")
    if factor <= 0:
        raise RtaError(f"deadline factor must be positive, got {deadline_factor!r}")
    out: list[CanMessage] = []
    no_cycle: list[str] = []
    protected = set(secoc)
    for msg in db.messages:
        ext = bool(msg.is_extended_frame)
        if not include_bench and is_bench(msg.frame_id, ext, msg.name):
            continue
        base = secoc_base(msg)
        if base is not None and base not in protected:
            continue
        vehicle = vehicle_of(msg.name)
        if followers is not None and vehicle is not None and vehicle > followers:
            continue
        cycle_ms = msg.cycle_time
        if not cycle_ms:
            no_cycle.append(msg.name)
            continue
        period = Fraction(int(cycle_ms), 1000)
        out.append(CanMessage(name=msg.name, frame_id=msg.frame_id, is_extended=ext, dlc=int(msg.length),
                              period_s=period, deadline_s=period * factor, jitter_s=jitter_s))
    if no_cycle:
        shown = ", ".join(no_cycle[:5]) + (f" and {len(no_cycle) - 5} more" if len(no_cycle) > 5 else "")
        raise RtaError(f"no GenMsgCycleTime (period) for {shown}: the analysis needs every message's period")
    return out


# ---- response times measured on the medium -------------------------------------------------


def response_bits(ev: Delivered) -> int:
    """The response time of a frame the medium delivered, in bit times, counted as R_m is: from
    its release to the end of its intermission, ``end + 3 - released`` (C_m includes the 3
    intermission bits; :attr:`Delivered.end` is the end of EOF, the bus is idle 3 bits later)."""
    return ev.end + INTERMISSION - ev.released


def measured(events: Iterable[object]) -> dict[tuple[int, bool], int]:
    """The largest :func:`response_bits` of each frame, keyed (frame ID, extended) as
    :class:`CanMessage` is, over the :class:`bus.medium.Delivered` events among ``events``
    (error frames and state changes are skipped; a retransmitted frame counts from its first
    release). Compare with ``R_m`` = :attr:`MessageResult.r_bits` at the same bitrate."""
    out: dict[tuple[int, bool], int] = {}
    for ev in events:
        if isinstance(ev, Delivered):
            frame = ev.frame
            key = (frame.arbitration_id, bool(frame.is_extended_id))
            r = ev.end + INTERMISSION - ev.released
            if r > out.get(key, -1):
                out[key] = r
    return out


# ---- the report ---------------------------------------------------------------------------


def _us(seconds: float) -> str:
    return "inf" if math.isinf(seconds) else f"{seconds * 1e6:.1f}"


def _ms(seconds: float) -> str:
    return f"{seconds * 1e3:g}"


def format_table(analysis: Analysis) -> str:
    """One line per message (ID, name, DLC, T, D, C, B, R, slack, OK/MISS), highest priority first.

    ``R`` is printed ``>x`` where it is a lower bound (the iteration stopped past the deadline) and
    ``inf`` where the busy period is unbounded."""
    rows = analysis.results
    width = max([len(r.name) for r in rows] + [4])
    lines = [f"  {'ID':>8}  {'name':<{width}} {'DLC':>3} {'T ms':>7} {'D ms':>7} {'C us':>7} {'B us':>7} "
             f"{'R us':>10} {'slack us':>10}  verdict"]
    for r in rows:
        m = r.message
        rtext = _us(r.r_s)
        slack = _us(r.slack_s) if r.r_bits is not None else "-inf"
        if r.r_bits is not None and not r.r_exact:
            rtext, slack = ">" + rtext, "<" + slack
        lines.append(f"  {m.id_text:>8}  {m.name:<{width}} {m.dlc:>3} {_ms(float(m.period)):>7} "
                     f"{_ms(float(m.deadline)):>7} {_us(r.c_s):>7} {_us(r.b_s):>7} {rtext:>10} {slack:>10}  "
                     f"{'OK' if r.schedulable else 'MISS'}")
    return "\n".join(lines)


def verdict(analysis: Analysis) -> str:
    """The one-line verdict."""
    n = len(analysis.results)
    worst = analysis.worst
    if analysis.schedulable:
        where = "" if worst is None else f"; worst R {worst.r_s * 1e3:.3f} ms ({worst.name}, {worst.message.id_text})"
        return f"schedulable: all {n} messages meet their deadlines at {analysis.bitrate} bit/s{where}"
    misses = analysis.misses
    first = misses[0]
    return (f"NOT schedulable: {len(misses)} of {n} messages miss their deadlines at {analysis.bitrate} bit/s "
            f"(first: {first.name}, {first.message.id_text})")


def format_report(analysis: Analysis, title: str | None = None) -> str:
    """Header, the table, utilisation and the verdict."""
    u = analysis.utilisation
    lines = [title] if title else []
    lines += [format_table(analysis),
              f"utilisation {100 * u:.2f} % of {analysis.bitrate} bit/s (sum C/T, worst-case stuffing)"
              + ("  -- >= 100 %: the lowest-priority busy periods never end" if u >= 1 else ""),
              verdict(analysis)]
    return "\n".join(lines)
