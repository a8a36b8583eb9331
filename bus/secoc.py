"""SecOC-style authentication of the platoon's frames: the pure profile (no I/O).

AUTOSAR SecOC (SWS SecureOnboardCommunication) with a *secured I-PDU collection*: a classic CAN
frame has no room left, so the authenticator travels in a separate cryptographic PDU that names
the authentic PDU it belongs to by a message link.  The profile, ``cmac40-fv16``:

* cryptographic PDU, 8 bytes: byte 0 the message link (byte 0 of the authentic PDU: its E2E
  CRC), bytes 1-2 the freshness value truncated to its low 16 bits (little-endian), bytes 3-7
  the MAC truncated to its 40 most significant bits (SecOC keeps the leading bits);
* MAC = AES-128-CMAC (RFC 4493) over DataID (2 bytes, big-endian: the message's E2EDataID) ||
  the authentic PDU's payload || the full freshness value (8 bytes, big-endian), the data to
  authenticate of SecOC's "DataID || Authentic I-PDU || Complete Freshness Value";
* freshness value = the step the frame belongs to (time-based: the bench's step clock).  A
  receiver reconstructs the full value from the 16 bits as the nearest value at or below its own
  step, accepts it only in [expected - W, expected] and only if it is newer than the last one it
  accepted from that sender for that message (a replay of the same step is refused too);
* one AES-128 key per sender (``plant``, ``ecu1`` .. ``ecuN``).

:class:`Authenticator` is a sender's side of one message, :class:`Verifier` a receiver's side
of one message stream (one sender, one message), with the pairing of authentic and
cryptographic PDUs.  :class:`Profile` is what a node core gets (built by ``ecusim.params``).
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

import can
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from bus.protocol import SECOC_FV_BITS, SECOC_MAC_BYTES, SECOC_PDU_LENGTH

PROFILE = "cmac40-fv16"
KEY_BYTES = 16  # AES-128
FV_BITS = SECOC_FV_BITS
FV_MODULO = 1 << FV_BITS
MAC_BYTES = SECOC_MAC_BYTES
PDU_LENGTH = SECOC_PDU_LENGTH
#: authentic PDUs a receiver keeps per stream while it waits for their authenticator
DEPTH = 4
#: the messages a scenario may protect (V2V_BSM includes its forwards V2V_Rx)
MESSAGES = ("ECU_AccelCmd", "V2V_BSM")
#: the cryptographic PDU of each protected message, by base name (bus.protocol has their IDs)
SEC_OF = {"ECU_AccelCmd": "SEC_AccelCmd", "V2V_BSM": "SEC_BSM", "V2V_Rx": "SEC_Rx"}
HKDF_SALT = b"ecu-sim SecOC bench test keys v1"
KEY_RE = re.compile(r"[0-9A-Fa-f]{32}")
SENDER_RE = re.compile(r"plant|ecu([1-9]\d{0,2})")


def sender(j: int) -> str:
    """The key owner of vehicle j's frames: the plant sends the leader's (j = 0)."""
    return "plant" if j == 0 else f"ecu{j}"


def senders(followers: int) -> list[str]:
    return ["plant", *(f"ecu{i}" for i in range(1, followers + 1))]


def cmac(key: bytes, data: bytes) -> bytes:
    """The full 16-byte AES-CMAC of ``data`` (RFC 4493), by the ``cryptography`` package."""
    c = CMAC(algorithms.AES(key))
    c.update(data)
    return c.finalize()


def derive_keys(seed: int, names: Iterable[str]) -> dict[str, bytes]:
    """Deterministic bench keys from the scenario seed: HKDF-SHA256 (RFC 5869), salt
    :data:`HKDF_SALT`, info = the sender's name, input = the seed as 8 bytes big-endian.
    Test keys for a bench, not secrets: anyone who knows the seed has them."""
    out = {}
    for name in names:
        kdf = HKDF(algorithm=hashes.SHA256(), length=KEY_BYTES, salt=HKDF_SALT, info=name.encode())
        out[name] = kdf.derive(seed.to_bytes(8, "big"))
    return out


REDACTED = "<redacted>"  # what a written scenario says instead of a key


def parse_key(text: Any, where: str) -> bytes:
    """A key given as 32 hex digits; ValueError naming ``where`` (never the value) otherwise."""
    if not isinstance(text, str):
        raise ValueError(f"{where}: a key is a string of 32 hex digits (quote it in YAML), "
                         f"not {type(text).__name__}")
    if text == REDACTED:
        raise ValueError(f"{where}: the key was redacted (a run folder's scenario.yaml holds no keys): "
                         f"give it again, or use security.key_file")
    if KEY_RE.fullmatch(text) is None:
        what = "not all hex digits" if len(text) == 32 else f"{len(text)} characters"
        raise ValueError(f"{where}: a key is 32 hex digits (AES-128); this one has {what}")
    return bytes.fromhex(text)


#: a run of hex digits this long in a name may be (part of) a key: never shown
_HEX_RUN = re.compile(r"[0-9A-Fa-f]{6}")


def _showable(name: str) -> bool:
    return len(name) <= 16 and name.isprintable() and _HEX_RUN.search(name) is None


def parse_keys(data: Any, followers: int | None = None, where: str = "") -> dict[str, bytes]:
    """A mapping sender -> 32 hex digits (a key file's document, or the scenario's ``keys``);
    ``followers``: the senders that exist (None: any ``plant`` / ``ecu1`` .. ``ecu999``).
    ValueError, one line without any key material, for anything else."""
    pre = f"{where}: " if where else ""
    if not isinstance(data, Mapping):
        raise ValueError(f"{pre}expected a mapping of sender -> key (plant, ecu1, ...), not {type(data).__name__}")
    out = {}
    for name, value in data.items():
        m = SENDER_RE.fullmatch(name) if isinstance(name, str) else None
        if m is None or followers is not None and m.group(1) is not None and int(m.group(1)) > followers:
            # (a name is shown only if it cannot be key material: an inverted mapping key -> sender
            # would otherwise echo the key; the longest sender name has 6 characters)
            shown = name if isinstance(name, str) and _showable(name) else "?"
            known = "plant, ecu1 .. ecuN" if followers is None else f"plant, ecu1 .. ecu{followers}"
            raise ValueError(f"{pre}unknown sender {shown!r} (senders: {known})")
        out[name] = parse_key(value, f"{where}: {name}" if where else name)
    return out


def reconstruct(low: int, ref: int) -> int:
    """The full freshness value whose low :data:`FV_BITS` bits are ``low``: the nearest value at
    or below ``ref`` (the receiver's own step); negative when there is none."""
    return ref - ((ref - low) % FV_MODULO)


class Authenticator:
    """The sender's SecOC for one message (one key, one DataID)."""

    def __init__(self, key: bytes, data_id: int) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"an AES-128 key has {KEY_BYTES} bytes, not {len(key)}")
        self._base = CMAC(algorithms.AES(key))  # copied per MAC: the key schedule is done once
        self._head = data_id.to_bytes(2, "big")

    def mac(self, payload: bytes, fv: int) -> bytes:
        """The truncated MAC: the 40 leading bits of CMAC(DataID || payload || FV)."""
        c = self._base.copy()
        c.update(self._head + payload + fv.to_bytes(8, "big"))
        return c.finalize()[:MAC_BYTES]

    def secure(self, payload: bytes, fv: int) -> bytes:
        """The cryptographic PDU of authentic PDU ``payload`` with freshness value ``fv``."""
        return bytes((payload[0], fv & 0xFF, (fv >> 8) & 0xFF)) + self.mac(payload, fv)


T = TypeVar("T")


@dataclass
class Verifier(Generic[T]):
    """A receiver's SecOC for one stream (one sender's one message): the authentic PDUs not yet
    authenticated (the last :data:`DEPTH`, each with the step it came in and what the receiver
    decoded from it), the window W and the last accepted freshness value."""

    auth: Authenticator
    window: int = 0
    pending: deque[tuple[int, bytes, T]] = field(default_factory=lambda: deque(maxlen=DEPTH))
    last: int | None = None  # the freshness value accepted last

    def authentic(self, payload: bytes, item: T, step: int) -> None:
        """An authentic PDU arrived at the receiver's ``step``; it waits for its cryptographic PDU."""
        self.pending.append((step, payload, item))

    def fresh(self, fv: int, expected: int) -> bool:
        """In the window [expected - W, expected] and newer than the last accepted (SWS: the
        freshness value must be greater than the last one accepted)."""
        return expected - self.window <= fv <= expected and fv >= 0 and (self.last is None or fv > self.last)

    def check(self, payload: bytes, sec: bytes, expected: int) -> bool:
        """Whether ``sec`` authenticates ``payload`` at the receiver's step ``expected`` (state unchanged)."""
        if len(sec) != PDU_LENGTH or not payload or sec[0] != payload[0]:
            return False
        fv = reconstruct(sec[1] | sec[2] << 8, expected)
        return self.fresh(fv, expected) and self.auth.mac(payload, fv) == sec[3:]

    def cryptographic(self, sec: bytes, expected: int) -> T | None:
        """A cryptographic PDU arrived at the receiver's step ``expected``: the newest pending
        authentic PDU with its link byte that it verifies is accepted (taken from the pending
        ones; its freshness value becomes the last one); None if it verifies none."""
        if len(sec) != PDU_LENGTH:
            return None
        fv = reconstruct(sec[1] | sec[2] << 8, expected)
        if not self.fresh(fv, expected):
            return None
        link, mac = sec[0], sec[3:]
        pending = self.pending
        for n in range(len(pending) - 1, -1, -1):
            _, payload, item = pending[n]
            if payload[0] == link and self.auth.mac(payload, fv) == mac:
                del pending[n]
                self.last = fv
                return item
        return None

    def end_step(self, before: int) -> int:
        """The authentic PDUs that came before step ``before`` and were never authenticated are
        rejected: dropped, and their number returned."""
        pending = self.pending
        if not pending:
            return 0
        n = len(pending)
        while pending and pending[0][0] < before:  # (arrival order is step order)
            pending.popleft()
        return n - len(pending)

    def clear(self) -> None:
        """The connection was cut: what was pending is gone (the last accepted value stays)."""
        self.pending.clear()


def sec_frame(frame_id: int, auth: Authenticator, payload: bytes, fv: int) -> can.Message:
    """The cryptographic PDU of ``payload`` as a frame."""
    return can.Message(arbitration_id=frame_id, data=auth.secure(payload, fv), is_extended_id=False)


class FrameFaults(Protocol):
    """What a sender asks the run's fault plan about a frame it signs."""

    def __bool__(self) -> bool: ...

    def send(self, message: str, k: int, frame: can.Message) -> can.Message | None:
        """The frame handed to SecOC at step k: None (dropped) or the frame (maybe falsified)."""
        ...

    def wire(self, message: str, k: int, frame: can.Message) -> can.Message:
        """The signed frame as it goes on the wire at step k: corrupted or unchanged."""
        ...


def secured(name: str, k: int, frame: can.Message, sign: tuple[int, Authenticator] | None,
            plan: FrameFaults | None) -> list[can.Message]:
    """The frames a sender puts on the bus for message ``name`` of step k: the frame and, with
    ``sign`` = (SEC frame ID, authenticator), its cryptographic PDU. The fault plan drops (and
    falsifies) before signing and corrupts after, on the wire."""
    if not plan:
        return [frame] if sign is None else [frame, sec_frame(sign[0], sign[1], bytes(frame.data), k)]
    sent = plan.send(name, k, frame)
    if sent is None:
        return []
    out = [plan.wire(name, k, sent)]
    if sign is not None:
        out.append(sec_frame(sign[0], sign[1], bytes(sent.data), k))
    return out


@dataclass(frozen=True)
class Profile:
    """A run's authentication, as every node core gets it: the keys per sender, the protected
    messages (base names of :data:`MESSAGES`) and the receivers' window W in steps (0 in lockstep)."""

    keys: Mapping[str, bytes]
    messages: frozenset[str] = frozenset(MESSAGES)
    window: int = 0

    def protects(self, base: str) -> bool:
        return base in self.messages

    def authenticator(self, j: int, data_id: int) -> Authenticator:
        """For vehicle j's frames (j = 0: the plant's) with this DataID."""
        return Authenticator(self.keys[sender(j)], data_id)

    def verifier(self, j: int, data_id: int) -> Verifier[Any]:
        return Verifier(self.authenticator(j, data_id), self.window)

    def __repr__(self) -> str:  # never the keys
        return f"Profile(senders={sorted(self.keys)}, messages={sorted(self.messages)}, window={self.window})"
