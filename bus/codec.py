"""Encode and decode platoon frames by DBC message and signal name.

Pure (no I/O except :meth:`Codec.load`), shared by every node and by the
in-process twin.  Physical values are saturated to each signal's DBC
[minimum, maximum] before encoding, as a real ECU saturates its outputs.
Protected messages (DBC attribute ``E2EProfile`` = "P02") carry an AUTOSAR E2E
profile 2 CRC in byte 0 and a 4-bit alive counter (signal ``Counter``, low
nibble of byte 1); the CRC is computed by ``cantools.autosar`` with the
message's ``E2EDataID`` attribute.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import can
import cantools
from cantools.database.can import Database, Message
from cantools.database.conversion import LinearConversion
from cantools.typechecking import SignalValueType
from crccheck.crc import Crc8Autosar

from bus.errors import CodecError, DbcError, E2EError, UnknownMessage
from bus.protocol import E2E_PROFILE, counter_of

COUNTER = "Counter"
CRC = "CRC"
_ROLE_VALUE, _ROLE_CRC, _ROLE_COUNTER = 0, 1, 2


# AUTOSAR E2E profile 2 as cantools.autosar computes it for an integer data ID
# (compute_profile2_crc: CRC-8/AUTOSAR over payload[1:] followed by the data ID), table-driven:
# crccheck's Crc8Autosar works bit by bit (~9 us a frame), and every node checks or applies it on
# its hot path. The table comes from crccheck itself: T[x] = the register after byte x from 0
# (its calc() with initvalue 0, less the final XOR 0xFF). tests/test_codec.py checks the result
# against cantools.autosar for many payloads and every data ID.
_CRC_TABLE = bytes(Crc8Autosar.calc(bytes([x]), initvalue=0) ^ 0xFF for x in range(256))


def profile2_crc(payload: bytes, data_id: int) -> int:
    """cantools.autosar.compute_profile2_crc(payload, data_id), fast."""
    t, r = _CRC_TABLE, 0xFF
    for b in payload[1:]:
        r = t[r ^ b]
    return t[r ^ data_id] ^ 0xFF


# signal values as Codec.decode returns them (choice names as plain strings)
_Signals = dict[str, float | int | str]


@dataclass(frozen=True)
class Decoded:
    name: str
    signals: _Signals
    counter: int | None  # the Counter signal, None if the message has none
    e2e_ok: bool | None  # None = message not E2E protected


# Message.decode(message, data, decode_choices, scaling) as Codec.decode calls it: a non-container message
# decodes to a dict (the declared result's other member is for decode_containers=True), of numbers without
# decode_choices.  Typed once here, not with a cast per frame: decode is on every node's hot path.
_decode_numbers = cast("Callable[[Message, bytes, bool, bool], _Signals]", Message.decode)
_decode_choices = cast("Callable[[Message, bytes, bool, bool], dict[str, SignalValueType]]", Message.decode)


def _attribute(message: Message, name: str) -> str | int | float | None:
    """A message's DBC attribute value, else the definition's default, else None."""
    dbc = message.dbc
    if dbc is None:
        return None
    attr = dbc.attributes.get(name)
    value: str | int | float | None
    if attr is not None:
        definition, value = attr.definition, attr.value
    else:
        default = dbc.attribute_definitions.get(name)
        if default is None:
            return None
        definition, value = default, default.default_value
    if definition.type_name == "ENUM" and isinstance(value, int):
        return definition.choices[value]  # DBC stores enum attributes as the choice index
    return value


class Codec:
    def __init__(self, db: Database) -> None:
        self.db = db
        self._by_name: dict[str, Message] = {m.name: m for m in db.messages}
        self._by_id: dict[int, Message] = {m.frame_id: m for m in db.messages if not m.is_extended_frame}
        self._data_ids: dict[str, int | None] = {}
        for m in db.messages:
            if _attribute(m, "E2EProfile") == E2E_PROFILE:
                names = {s.name for s in m.signals}
                if m.length < 2 or CRC not in names or COUNTER not in names:
                    raise DbcError(f"{m.name}: E2E protected but lacks CRC/Counter or is shorter than 2 bytes")
                data_id = _attribute(m, "E2EDataID")
                if data_id is None:  # no value and no definition with a default
                    raise DbcError(f"{m.name}: E2E protected but has no E2EDataID attribute")
                self._data_ids[m.name] = int(data_id)
            else:
                self._data_ids[m.name] = None
        #: per message, what encode fills in for each signal, in order: (name, minimum, maximum, role)
        self._layout: dict[str, tuple[Message, int | None, tuple[tuple[str, float | None, float | None, int], ...]]] = {
            m.name: (m, self._data_ids[m.name],
                     tuple((sig.name, sig.minimum, sig.maximum,
                            _ROLE_CRC if sig.name == CRC else _ROLE_COUNTER if sig.name == COUNTER else _ROLE_VALUE)
                           for sig in m.signals))
            for m in db.messages}
        self._last: tuple[can.Message, Decoded] | None = None  # decode's answer for the last frame object
        #: the test bench's frames (DBC attribute BenchFrame = 1): out of band of the CAN medium
        self.bench_ids: frozenset[int] = frozenset(
            m.frame_id for m in db.messages if not m.is_extended_frame and _attribute(m, "BenchFrame") == 1)
        #: SecOC cryptographic PDUs (DBC attribute SecOCAuthentic): frame ID -> the authentic PDU's name
        self.secoc_authentic: dict[int, str] = {
            m.frame_id: str(_attribute(m, "SecOCAuthentic")) for m in db.messages
            if not m.is_extended_frame and _attribute(m, "SecOCAuthentic")}

    @classmethod
    def load(cls, path: str | Path) -> Codec:
        path = Path(path)
        try:
            db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
        except FileNotFoundError:
            raise DbcError(f"DBC file not found: {path}") from None
        except Exception as exc:  # cantools raises several parse/consistency error types
            detail = " ".join(str(exc).split())[:200]
            raise DbcError(f"cannot load DBC file {path}: {type(exc).__name__}: {detail}") from None
        # database_format="dbc" always gives a CAN database (the union covers the diagnostics formats)
        return cls(cast(Database, db))

    # ---- look-ups -------------------------------------------------------

    def message(self, name: str) -> Message:
        try:
            return self._by_name[name]
        except KeyError:
            raise UnknownMessage(f"no message {name!r} in the DBC") from None

    def e2e_data_id(self, name: str) -> int | None:
        self.message(name)
        return self._data_ids[name]

    @property
    def followers(self) -> int:
        """Number of followers the DBC supports (count of ECU_AccelCmd_i messages)."""
        return sum(1 for name in self._by_name if name.startswith("ECU_AccelCmd_"))

    # ---- encode ---------------------------------------------------------

    def encode_payload(self, name: str, values: Mapping[str, float], counter: int | None = None) -> bytes:
        """The frame's data bytes; see :meth:`encode`."""
        try:
            message, data_id, layout = self._layout[name]
        except KeyError:
            raise UnknownMessage(f"no message {name!r} in the DBC") from None
        if data_id is not None and counter is None:
            raise E2EError(f"{name} is E2E protected: pass counter=")
        data: dict[str, float | int | str] = {}
        taken = 0  # how many of ``values`` were used
        for sig, lo, hi, role in layout:
            if role == _ROLE_CRC and data_id is not None:
                data[sig] = 0  # filled in by the E2E protection below
            elif role == _ROLE_COUNTER and counter is not None:
                data[sig] = counter_of(int(counter))
            else:
                try:
                    value = values[sig]
                except KeyError:
                    raise CodecError(f"{name}: missing signal {sig!r}") from None
                data[sig] = _saturate(value, lo, hi, name, sig)
                taken += 1
        if taken != len(values):
            unknown = set(values) - set(data) - {CRC, COUNTER}
            if unknown:
                raise CodecError(f"{name}: unknown signal(s) {sorted(unknown)}")
        # strict range checks are done above (saturation) and every signal is present
        payload = message.encode(data, scaling=True, strict=False)
        if data_id is not None:
            payload = bytes([profile2_crc(payload, data_id)]) + payload[1:]
        return payload

    def encode(self, name: str, values: Mapping[str, float], counter: int | None = None) -> can.Message:
        """A python-can frame for message ``name``.

        ``values`` maps signal names to physical values (numbers, or choice
        names for signals with a value table); each is saturated to the
        signal's [minimum, maximum].  For E2E protected messages ``counter``
        is required (Counter = counter % 16) and the CRC is computed here;
        for other messages with a Counter signal, ``counter`` is optional.
        """
        payload = self.encode_payload(name, values, counter)
        message = self._layout[name][0]
        return can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=payload, dlc=message.length)

    # ---- decode ---------------------------------------------------------

    def decode(self, msg: can.Message, decode_choices: bool = False) -> Decoded:
        """Decode a received frame; ``e2e_ok`` is the profile 2 CRC check result.

        The answer for the last frame object is kept: in one process (the frame engine) every
        reader of a frame is handed the same object."""
        last = self._last
        if last is not None and last[0] is msg and not decode_choices:
            return last[1]
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            raise UnknownMessage(f"not a DBC frame: {msg}")
        message = self._by_id.get(msg.arbitration_id)
        if message is None:
            raise UnknownMessage(f"unknown frame ID 0x{msg.arbitration_id:03X}")
        data = bytes(msg.data)
        if len(data) != message.length:
            raise CodecError(f"{message.name}: expected {message.length} data bytes, got {len(data)}")
        signals: _Signals = {k: (str(v) if not isinstance(v, (int, float)) else v)
                             for k, v in _decode_choices(message, data, True, True).items()} \
            if decode_choices else _decode_numbers(message, data, False, True)
        data_id = self._data_ids[message.name]
        e2e_ok = None if data_id is None else profile2_crc(data, data_id) == data[0]
        counter = signals.get(COUNTER)
        decoded = Decoded(message.name, signals, None if counter is None else int(counter), e2e_ok)
        if not decode_choices:
            self._last = (msg, decoded)
        return decoded

    # ---- quantisation ---------------------------------------------------

    def quantizer(self, name: str, signal: str) -> Callable[[float], float]:
        """``q(v)`` = the value a receiver decodes after ``encode`` with ``v``.

        Saturates to the signal's range, then applies that signal's own
        cantools conversion (scaled -> raw -> scaled), so the twin sees
        exactly the bus quantisation without building frames.
        """
        sig = self.message(name).get_signal_by_name(signal)
        lo = -math.inf if sig.minimum is None else sig.minimum
        hi = math.inf if sig.maximum is None else sig.maximum
        conv = sig.conversion
        if type(conv) is LinearConversion and not conv.is_float:
            # cantools' LinearConversion arithmetic, inlined: this is the twin's hot path.
            scale, offset = conv.scale, conv.offset

            def q_linear(value: float) -> float:
                if value != value:
                    raise CodecError(f"{name}.{signal}: NaN cannot be encoded")
                value = lo if value < lo else hi if value > hi else value
                return round((value - offset) / scale) * scale + offset

            return q_linear
        to_raw = conv.numeric_scaled_to_raw
        # raw_to_scaled(raw, decode_choices=False) gives a number (choice names only with decode_choices)
        to_scaled = cast("Callable[[float, bool], float]", conv.raw_to_scaled)

        def q(value: float) -> float:
            if value != value:
                raise CodecError(f"{name}.{signal}: NaN cannot be encoded")
            value = lo if value < lo else hi if value > hi else value
            return to_scaled(to_raw(value), False)

        return q


def _saturate(value: float | str, lo: float | None, hi: float | None, message: str, signal: str) -> float | str:
    if isinstance(value, str):
        return value  # a choice name; cantools validates it
    if value != value:
        raise CodecError(f"{message}.{signal}: NaN cannot be encoded")
    if lo is not None and value < lo:
        return lo
    if hi is not None and value > hi:
        return hi
    return value
