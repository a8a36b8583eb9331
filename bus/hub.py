"""The socketcand-protocol hub (the virtual CAN bus): an asyncio TCP server on 127.0.0.1.

The hub is an asyncio TCP server speaking socketcand's rawmode protocol (the grammar is in
:mod:`bus.hub_protocol`), so python-can's stock ``interface="socketcand"`` client (and any
other socketcand client) connects to it unchanged::

    server: < hi >                        client: < open vcan0 >
    server: < ok >                        client: < rawmode >
    server: < ok >                        client: < send 123 2 11 22 >
    server (to every other client of vcan0): < frame 123 1712345678.123456 1122 >

Each channel name is a separate bus with one global frame order; every frame is stamped once
with the hub's receive time and sent to every *other* client of its channel. A CAN error frame
(:meth:`Hub.error_frame`) goes to every client of its channel, in that order, as socketcand's
``< error CLASS SEC.USEC >`` line (:func:`bus.hub_protocol.error_line`).

Frames read from all clients in one event-loop iteration are written with one
``transport.write`` per receiving client (the flush runs via ``call_soon``); accepted sockets get
TCP_NODELAY.

Who may connect (a closed hub):

- a loopback client is accepted only if its socket belongs to the user running the hub: the
  kernel's row for the *client's* socket (local address:port = the hub's peer, remote = the
  hub's address:port; :mod:`bus.peercred`, netlink sock_diag or ``/proc/net/tcp``/``tcp6``)
  gives its uid. Anyone else is closed before ``< hi >``: one (rate-limited) log line and the
  ``refused`` counter; nothing it sends is read;
- a non-loopback client only if its address is in the ``allow_remote`` list of addresses or
  networks (``--allow-remote 10.0.0.0/8,192.168.1.5``). socketcand has no authentication: the
  allow-list is all there is.

Robustness rules (DESIGN section 2; issue 11):

- **the stock client's open race.** python-can's ``SocketCanDaemonBus`` reads each handshake
  answer with one ``recv(256)`` and requires it to be exactly ``< ok >``: a frame that arrives in
  the same read as the rawmode ``< ok >`` fails its open. So a new client is sent no frame
  until its rawmode ``< ok >`` has been *consumed*: frames for it are held until (a) it sends
  anything else (it read the ``< ok >`` before it could; the project's own client sends
  ``< echo >``), or (b) for a loopback client, the kernel shows the ``< ok >`` read: the hub's
  send queue for it is empty (SIOCOUTQ: the bytes reached the client's socket) and then the
  client's receive queue is empty (sock_diag's rqueue: it read them). The hub polls (b) every
  :data:`READY_POLL_S` (0.5 ms) from the ``< ok >`` on, so a stock client that only listens
  gets its first frame about a millisecond after its open returns; or (c) ``settle`` seconds
  after the ``< ok >`` (a remote client that only listens: the old 250 ms hold);
- **malformed lines** (unknown, not allowed in the client's state, or oversized: more than
  :data:`~bus.hub_protocol.MAX_LINE` bytes without ``>``, 64 KiB for ``< rawfilter >``) are
  dropped and counted, nothing is written back. A leaky bucket disconnects a client: each bad
  line adds 1, one leaks away per second; at ``max_errors`` (100) it is kicked, so 100 bad lines
  in a burst, or a steady 99 bad per good one, end the connection, a stray bad line never does;
- **timeouts.** A client must send ``< open >`` within ``handshake_timeout`` (5 s) of
  connecting, and a client that opened but is not in rawmode must send a valid line at least
  every ``idle_timeout`` (10 s; a send-only client keeps sending). A rawmode client is never
  timed out (a listener may be silent for ever);
- **fd pressure.** At most ``max_pending`` (128) clients may be connected without having
  opened a channel; one more closes the oldest of them. ``start`` raises RLIMIT_NOFILE to its
  hard limit; an accept that fails with EMFILE closes the oldest pending client too (asyncio
  itself retries the accept a second later, no busy loop);
- **bounded memory.** Each client has a bounded output queue (``queue_limit`` bytes in the
  transport's write buffer, held frames included; ``< echo >`` answers count against it and are
  dropped when it is full); frames that do not fit are dropped for that client only, and
  counted. The per-ID table of a channel keeps :data:`MAX_IDS` IDs, the rest is added up under
  ``other``; at most :data:`MAX_CHANNELS` channels exist (empty ones are forgotten first);
- **fairness.** Every sender has a token bucket of ``fair_rate`` (50,000) frames/s, burst
  ``fair_burst`` (2,000 frames): a sender above it is *heavy*. A receiver with more than ``fair_queue`` (64 KiB) waiting
  in its write buffer *lags* (asyncio's ``pause_writing``; ``resume_writing`` below a quarter
  of it). While a receiver of its channel lags, a heavy sender is not read (``pause_reading``:
  TCP pushes back on it, it loses nothing) until every receiver has caught up; a receiver that
  has lagged for more than ``lag_grace`` (0.5 s) no longer holds anyone back (it may have stopped
  reading: its frames are then dropped at ``queue_limit``, as before). Each pause is counted
  (``throttled``, per sender, channel and hub). Accepted sockets get SO_SNDBUF 64 KiB (the
  kernel doubles it), so little of a flood waits in the kernel either: a well-behaved pair's
  frames wait behind at most ~300 KiB of it, never ``queue_limit``, and none is dropped. Senders below the rate
  (every node of a run) are never paused;
- log lines of one kind are rate-limited (:class:`_LogLimiter`: 3 a second, then a count of
  the suppressed ones).

``python -m bus.hub_cli`` and ``ecu-sim bus`` run it standalone (:mod:`bus.hub_cli`);
:class:`bus.hub_process.HubProcess` runs it as a subprocess for tests, benchmarks and tools.
"""

from __future__ import annotations

import asyncio
import binascii
import collections
import dataclasses
import fcntl
import ipaddress
import json
import logging
import os
import re
import resource
import socket
import struct
import termios
import time
from collections.abc import Callable, Iterable
from typing import Any, TypeAlias, cast

import can

from bus.attack import AttackConfig, Attacker
from bus.errors import HubError
from bus.hub_medium import ChannelMedium, MediumConfig
from bus.hub_protocol import (
    CAN_ERR_MASK,
    ECHO_LINE,
    FRAME_LINE,
    HI_LINE,
    MAX_LINE,
    OK_LINE,
    STAMP_FORMAT,
    STATE_HI,
    STATE_OPEN,
    STATE_RAW,
    At,
    Done,
    Echo,
    Leave,
    Open,
    Participate,
    RawFilter,
    RawMode,
    Send,
    Unwake,
    Wake,
    error_line,
    line_limit,
    parse_command,
    parse_send,
)
from bus.peercred import peer_socket

__all__ = ["DEFAULT_CHANNEL", "DEFAULT_HOST", "DEFAULT_PORT", "FAIR_BURST", "FAIR_QUEUE", "FAIR_RATE",
           "HANDSHAKE_TIMEOUT",
           "IDLE_TIMEOUT", "MAX_CHANNELS", "MAX_ERRORS", "MAX_IDS", "MAX_PENDING", "QUEUE_LIMIT", "READY_RE",
           "SETTLE_S", "ChannelStats", "ClientStats", "Hub", "HubError", "HubStats", "IdStats", "check_host",
           "connect_line", "parse_allow_list", "reachable_address"]

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
DEFAULT_CHANNEL = "vcan0"
QUEUE_LIMIT = 1 << 20  # bytes waiting in one client's write buffer before frames are dropped
SETTLE_S = 0.25  # hold frames for a new client at most this long after its rawmode < ok >
READY_POLL_S = 0.0005  # how often the hub looks whether a new local client has read its < ok >
MAX_ERRORS = 100  # the malformed-line bucket's size (one bad line leaks away per second)
ERROR_LEAK_S = 1.0
HANDSHAKE_TIMEOUT = 5.0  # s from connecting to < open >
IDLE_TIMEOUT = 10.0  # s without a valid line for a client that opened but is not in rawmode
MAX_PENDING = 128  # clients connected that have not opened a channel; one more closes the oldest
MAX_IDS = 4096  # per-ID counters per channel; the rest is added up under "other"
MAX_CHANNELS = 256
OTHER_ID = "other"
FAIR_RATE = 50_000.0  # frames/s a sender may send before it counts as heavy ...
FAIR_BURST = 2_000.0  # ... after a burst of this many (a lockstep step of 63 followers is ~200)
FAIR_QUEUE = 64 << 10  # bytes queued for a receiver beyond which it lags (heavy senders wait)
LAG_GRACE = 0.5  # s a receiver may lag before heavy senders stop waiting for it (it may not read)
SNDBUF = 64 << 10  # SO_SNDBUF of accepted sockets (bounds what waits in the kernel for a slow reader)
LOG_BURST = 3  # log lines of one kind per second
MAX_HELD_LINES = 4096  # the CAN medium's lines held for a participant until its mark, at most
READ_SIZE = 1 << 16
READY_RE = re.compile(r"socketcand hub on (\S+):(\d+)")  # matches connect_line()
_OUTQ = getattr(termios, "TIOCOUTQ", 0x5411)  # SIOCOUTQ: bytes not yet acknowledged by the peer
_INT = struct.Struct("i")

AllowList: TypeAlias = "tuple[ipaddress.IPv4Network | ipaddress.IPv6Network, ...]"


def parse_allow_list(allow: str | Iterable[str] | bool | None) -> AllowList:
    """``"10.0.0.0/8,192.168.1.5"`` (or a list of such words) -> networks; None/False/"" -> ()."""
    if allow is None or allow is False:
        return ()
    if allow is True:
        raise HubError("allow_remote needs the addresses or networks to allow (e.g. 10.0.0.0/8,192.168.1.5)")
    words = allow.split(",") if isinstance(allow, str) else list(allow)
    nets = []
    for w in (w.strip() for w in words):
        if not w:
            continue
        try:
            nets.append(ipaddress.ip_network(w, strict=False))
        except ValueError:
            raise HubError(f"--allow-remote: {w!r} is not an address or network (e.g. 10.0.0.0/8)") from None
    if not nets:
        raise HubError("--allow-remote: no address or network given (e.g. 10.0.0.0/8,192.168.1.5)")
    return tuple(nets)


def check_host(host: str, allow_remote: str | Iterable[str] | bool | None) -> None:
    """Raise HubError unless ``host`` is a loopback address or an allow-list of remote clients
    is given (``allow_remote``: addresses/networks, see :func:`parse_allow_list`)."""
    if parse_allow_list(allow_remote) or host == "localhost":
        return
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise HubError(f"refusing to bind {host or '(all addresses)'}: the hub serves loopback only "
                       f"(127.0.0.1); pass --allow-remote ADDRESSES (allow_remote=...) to bind another address")


def reachable_address(host: str, allow: AllowList = ()) -> str:
    """The address to tell clients: ``host``, or for a wildcard bind (0.0.0.0, ::, "") the
    address this machine would use toward the first allowed network (no packet is sent)."""
    if host not in ("", "0.0.0.0", "::"):
        return host
    targets = [str(n.network_address) for n in allow if not n.network_address.is_unspecified] + ["192.0.2.1"]
    for target in targets:
        fam = socket.AF_INET6 if ":" in target else socket.AF_INET
        try:
            with socket.socket(fam, socket.SOCK_DGRAM) as s:
                s.connect((target, 9))
                addr = s.getsockname()[0]
            if not ipaddress.ip_address(addr).is_unspecified:
                return str(addr)
        except OSError:
            continue
    try:
        return socket.gethostbyname(socket.gethostname())
    except OSError:
        return DEFAULT_HOST


class _LogLimiter:
    """At most :data:`LOG_BURST` lines of one kind per second; then one line with the count."""

    def __init__(self) -> None:
        self._window: dict[str, list[float | int]] = {}  # kind -> [window start, lines, suppressed]

    def __call__(self, kind: str, level: int, msg: str, *args: object) -> None:
        now = time.monotonic()
        w = self._window.get(kind)
        if w is None or now - w[0] >= 1.0:
            if w is not None and w[2]:
                log.log(level, "(%d more %s lines suppressed)", w[2], kind)
            w = self._window[kind] = [now, 0, 0]
        if w[1] < LOG_BURST:
            w[1] += 1
            log.log(level, msg, *args)
        else:
            w[2] += 1

    def flush(self) -> None:
        for kind, w in self._window.items():
            if w[2]:
                log.warning("(%d more %s lines suppressed)", w[2], kind)
        self._window.clear()


# ----------------------------------------------------------------------------- statistics


@dataclasses.dataclass
class IdStats:
    frames: int = 0
    bytes: int = 0  # payload bytes


@dataclasses.dataclass
class ChannelStats:
    frames: int = 0
    bytes: int = 0
    dropped: int = 0  # frame deliveries dropped for slow clients
    clients: int = 0  # connected now
    clients_total: int = 0
    ids: dict[str, IdStats] = dataclasses.field(default_factory=dict)  # "123" / "00000123" / "other"
    throttled: int = 0  # times a heavy sender was paused because a receiver lagged
    ids_other: int = 0  # distinct IDs beyond MAX_IDS, counted under "other"
    error_frames: int = 0  # CAN error frames shown on it (Hub.error_frame; not in frames/bytes/ids)
    medium_refused: int = 0  # frames its CAN medium refused: a full transmit queue, a bus-off node


@dataclasses.dataclass
class ClientStats:
    peer: str
    channel: str | None
    connected: bool
    frames_in: int = 0
    frames_out: int = 0
    dropped: int = 0
    malformed: int = 0
    kicked: bool = False  # disconnected for too many malformed lines
    throttled: int = 0  # times it was paused (heavy while a receiver lagged)


@dataclasses.dataclass
class HubStats:
    """A snapshot of the hub's counters (:meth:`Hub.stats`)."""

    uptime_s: float = 0.0
    clients: int = 0
    clients_total: int = 0
    malformed: int = 0
    dropped: int = 0
    kicked: int = 0
    channels: dict[str, ChannelStats] = dataclasses.field(default_factory=dict)
    peers: list[ClientStats] = dataclasses.field(default_factory=list)
    refused: int = 0  # connections of another user, or of an address not allowed
    timed_out: int = 0  # handshake or idle timeout
    evicted: int = 0  # pending clients closed for a newer one (max_pending, EMFILE)
    throttled: int = 0
    echo_dropped: int = 0  # < echo > answers that did not fit in the client's queue
    accept_errors: int = 0  # accept() failures (EMFILE ...)
    error_frames: int = 0  # CAN error frames, all channels (Hub.error_frame)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HubStats:
        chans = {name: ChannelStats(**{**c, "ids": {k: IdStats(**v) for k, v in c["ids"].items()}})
                 for name, c in d["channels"].items()}
        return cls(**{**d, "channels": chans, "peers": [ClientStats(**p) for p in d["peers"]]})

    def format(self) -> str:
        """Human-readable summary, one channel per paragraph, one ID per line."""
        lines = [f"hub: {self.uptime_s:.1f} s up, {self.clients_total} clients seen "
                 f"({self.clients} connected), {self.malformed} malformed lines, "
                 f"{self.dropped} frames dropped for slow clients, {self.kicked} clients kicked"]
        extra = [f"{v} {k.replace('_', ' ')}" for k, v in (
            ("refused", self.refused), ("timed_out", self.timed_out), ("evicted", self.evicted),
            ("throttled", self.throttled), ("echo_dropped", self.echo_dropped),
            ("accept_errors", self.accept_errors), ("error_frames", self.error_frames)) if v]
        if extra:
            lines.append("hub: " + ", ".join(extra))
        for name, ch in sorted(self.channels.items()):
            rate = ch.frames / self.uptime_s if self.uptime_s > 0 else 0.0
            lines.append(f"channel {name}: {ch.frames} frames, {ch.bytes} bytes ({rate:.1f} frames/s), "
                         f"{ch.dropped} dropped, {ch.clients_total} clients"
                         + (f", {ch.throttled} throttled" if ch.throttled else "")
                         + (f", {ch.error_frames} error frames" if ch.error_frames else "")
                         + (f", {ch.medium_refused} refused by the CAN medium" if ch.medium_refused else ""))
            for cid, s in sorted(ch.ids.items(), key=lambda kv: (kv[0] == OTHER_ID, len(kv[0]), kv[0])):
                more = f"  ({ch.ids_other} IDs)" if cid == OTHER_ID else ""
                lines.append(f"  {cid:>8}  {s.frames:>10} frames  {s.bytes:>10} bytes{more}")
        return "\n".join(lines)


#: one read's frames in a channel's batch: (sender, joined lines, n, lines, normalised IDs);
#: an error frame (Hub.error_frame) has no sender and the class as an extended ID
_Batch: TypeAlias = "tuple[_Client | None, bytes, int, list[bytes], list[bytes]]"
_OTHER = OTHER_ID.encode()
#: one line of the medium: (sender, line, normalised ID, only this client, not these clients)
_Out: TypeAlias = "tuple[_Client | None, bytes, bytes, _Client | None, frozenset]"


class _Channel:
    __slots__ = ("name", "receivers", "batch", "dirty", "frames", "bytes", "dropped", "clients",
                 "clients_total", "ids", "throttled", "ids_other", "lagging", "paused", "recheck", "error_frames",
                 "medium", "mout", "attacker")

    def __init__(self, name: str):
        self.name = name
        self.receivers: list[_Client] = []  # copy-on-write: safe to iterate while clients leave
        self.batch: list[_Batch] = []  # since the last flush
        self.dirty = False
        self.frames = self.bytes = self.dropped = self.clients = self.clients_total = 0
        self.throttled = self.ids_other = self.error_frames = 0
        self.ids: dict[bytes, list[int]] = {}
        self.lagging: dict[_Client, None] = {}  # receivers with more than fair_queue bytes waiting
        self.paused: dict[_Client, None] = {}  # heavy senders not read while a receiver lags
        self.recheck: asyncio.TimerHandle | None = None
        #: the CAN medium (bus.hub_medium), None: the ideal medium (instant broadcast)
        self.medium: ChannelMedium | None = None
        self.mout: list[_Out] = []  # the medium's lines since the last flush, in order
        #: the attacker node of an attack run (bus.attack): it sees the channel's frames in order
        self.attacker: Attacker | None = None

    def count(self, idnorm: bytes, dlc: int) -> None:
        """One frame of this ID in the per-ID counters (the hot path in data_received inlines it)."""
        st = self.ids.get(idnorm)
        if st is None:
            st = self.new_id(idnorm)
        st[0] += 1
        st[1] += dlc

    def new_id(self, idnorm: bytes) -> list[int]:
        """The counters for an ID not seen yet: its own while fewer than MAX_IDS, else "other"."""
        if len(self.ids) < MAX_IDS:
            st = self.ids[idnorm] = [0, 0]
            return st
        self.ids_other += 1
        other = self.ids.get(_OTHER)
        if other is None:
            other = self.ids[_OTHER] = [0, 0]
        return other


# ----------------------------------------------------------------------------- a client


class _Client(asyncio.BufferedProtocol):
    """One TCP connection to the hub.

    A BufferedProtocol reading into the hub's one preallocated buffer: a plain Protocol's
    ``recv(256 KiB)`` costs an mmap/mremap/munmap per read.
    """

    #: set by connection_made (the hub only sees a client after it: Hub._joined)
    transport: asyncio.Transport

    def __init__(self, hub: Hub):
        self.hub = hub
        self.peer = "?"
        self.peer_addr: tuple[str, int] | None = None
        self.local_addr: tuple[str, int] | None = None
        self.local = False  # a loopback peer (the kernel can tell whether it read its < ok >)
        self.state = STATE_HI
        self.channel: _Channel | None = None
        self.ready = False  # may be sent frames (its < ok >s have been consumed)
        self.closing = False
        self.refused = False
        self.held: list[bytes] = []
        self.held_bytes = self.held_frames = 0
        self.ready_at = 0.0  # loop time after which frames flow even unobserved (settle)
        self.timer: asyncio.TimerHandle | None = None  # handshake / idle timeout, then the ready poll
        self.tail = b""
        self.skipping = False  # inside an oversized line: drop until the next '>'
        self.errors = 0  # the malformed-line bucket
        self.errors_at = 0.0
        self.frames_in = self.frames_out = self.dropped = self.malformed = self.throttled = 0
        self.kicked = False
        self.tokens = hub.fair_burst  # the fairness bucket (frames)
        self.tokens_at = time.monotonic()
        self.heavy = False
        self.lag_since = 0.0  # when its write buffer went over fair_queue (pause_writing)
        self.paused = False  # a heavy sender whose reading is paused while a receiver lags
        #: None = every frame; else the normalised IDs this client asked for (``< rawfilter ... >``)
        self.accept: frozenset[bytes] | None = None
        #: the CAN medium's lines held for a participant until its next mark (Hub._flush_medium)
        self.mheld: list[bytes] = []

    # -- asyncio callbacks
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # a TCP server's transports are stream transports (asyncio's _SelectorSocketTransport)
        self.transport = cast(asyncio.Transport, transport)
        peer = transport.get_extra_info("peername")
        local = transport.get_extra_info("sockname")
        self.peer = f"{peer[0]}:{peer[1]}" if peer else "?"
        if peer and local:
            self.peer_addr, self.local_addr = (peer[0], peer[1]), (local[0], local[1])
        why = self.hub._admit(self)
        if why is not None:
            self.refused = self.closing = True
            self.transport.abort()
            self.hub._refuse(self, why)
            return
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                if self.hub.sndbuf:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.hub.sndbuf)
            except OSError:  # pragma: no cover - not a TCP socket
                pass
        self.transport.set_write_buffer_limits(high=self.hub.fair_queue, low=self.hub.fair_queue // 4)
        self.hub._joined(self)
        self.timer = self.hub._loop.call_later(self.hub.handshake_timeout, self._timeout, "handshake")
        self.transport.write(HI_LINE)

    def connection_lost(self, exc: Exception | None) -> None:
        self.closing = True
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None
        if not self.refused:
            self.hub._left(self)
            ch = self.channel
            if ch is not None and ch.medium is not None:
                ch.medium.left(self)  # a participant that is gone owes nothing
            if ch is not None:
                ch.lagging.pop(self, None)
                ch.paused.pop(self, None)
                if ch.paused:
                    self.hub._unthrottle(ch)

    def pause_writing(self) -> None:
        """More than ``fair_queue`` bytes wait for this client: it lags (heavy senders wait)."""
        self.lag_since = time.monotonic()
        ch = self.channel
        if ch is not None and not self.closing:
            ch.lagging[self] = None

    def resume_writing(self) -> None:
        ch = self.channel
        if ch is not None:
            ch.lagging.pop(self, None)
            if ch.paused:
                self.hub._unthrottle(ch)

    def get_buffer(self, sizehint: int) -> memoryview:
        return self.hub._rbuf

    def buffer_updated(self, nbytes: int) -> None:
        self.data_received(self.hub._rbuf[:nbytes].tobytes())

    def data_received(self, data: bytes) -> None:
        if self.closing:
            return
        if self.skipping:
            i = data.find(b">")
            if i < 0:
                return
            data = data[i + 1:]
            self.skipping = False
        if self.tail:
            data = self.tail + data
        tokens = data.split(b">")
        tail = tokens.pop()
        if len(tail) > MAX_LINE and len(tail) > line_limit(tail):
            self._bad("oversized line")
            tail = b""
            self.skipping = True
        self.tail = tail
        if not tokens:
            return
        if self.state == STATE_RAW and not self.ready:
            self.make_ready()  # it read its < ok >: it has sent something since
        ch = self.channel
        if ch is not None and ch.medium is not None:
            self._medium_tokens(tokens, ch, ch.medium)
            return
        if ch is not None and ch.attacker is not None:
            self._attack_tokens(tokens, ch, ch.attacker)
            return
        self._ideal_tokens(tokens, ch)

    def _ideal_tokens(self, tokens: list[bytes], ch: _Channel | None) -> None:
        """The ideal medium: each frame to every other client of the channel, in the read's order."""
        lines: list[bytes] = []
        ids: list[bytes] = []
        stamp = STAMP_FORMAT % time.time()
        frame_fmt = FRAME_LINE
        nbytes = 0
        for tok in tokens:
            parts = tok.split()
            if (len(parts) > 3 and parts[1] == b"send" and parts[0] == b"<" and ch is not None
                    and len(tok) <= MAX_LINE):
                frame = parse_send(parts)
                if frame is not None:  # the hot path, inlined
                    idnorm, dlc, hexdata = frame
                    lines.append(frame_fmt % (idnorm, stamp, hexdata))
                    ids.append(idnorm)
                    nbytes += dlc
                    st = ch.ids.get(idnorm)
                    if st is None:
                        st = ch.new_id(idnorm)
                    st[0] += 1
                    st[1] += dlc
                    continue
            self._slow(tok, lines, stamp, ids)
            if self.closing:
                break
            ch = self.channel
        if lines:
            assert ch is not None  # lines come from sends, which need an open channel
            n = len(lines)
            self.frames_in += n
            ch.frames += n
            ch.bytes += nbytes
            # the fairness bucket: refilled at fair_rate frames/s up to fair_burst, one token a frame
            now = time.monotonic()
            hub = self.hub
            bucket = self.tokens + (now - self.tokens_at) * hub.fair_rate
            burst = hub.fair_burst
            self.tokens = bucket = (burst if bucket > burst else bucket) - n
            self.tokens_at = now
            self.heavy = bucket < 0
            if self.state == STATE_OPEN:
                self._progress()
            if self.heavy and ch.lagging:
                self.hub._throttle(self, ch)
            self.hub._enqueue(ch, self, b"".join(lines), n, lines, ids)

    # -- an attack run on the ideal medium: the attacker's frames right after their trigger
    def _attack_tokens(self, tokens: list[bytes], ch: _Channel, attacker: Attacker) -> None:
        listen, start = attacker.listen, 0
        for i, tok in enumerate(tokens):
            parts = tok.split()
            if not (len(parts) > 3 and parts[1] == b"send" and parts[0] == b"<" and len(tok) <= MAX_LINE):
                continue
            frame = parse_send(parts)
            if frame is None or len(frame[0]) != 3 or int(frame[0], 16) not in listen:
                continue
            injected = attacker.see(can.Message(arbitration_id=int(frame[0], 16), is_extended_id=False,
                                                data=bytes.fromhex(frame[2].decode("ascii"))))
            if injected:
                self._ideal_tokens(tokens[start:i + 1], ch)
                start = i + 1
                if self.closing or self.channel is not ch:
                    return
                self.hub._inject(ch, injected)
        if start < len(tokens):
            self._ideal_tokens(tokens[start:], ch)

    # -- the CAN medium (bus.hub_medium): frames go to the model, not straight to the others
    def _medium_tokens(self, tokens: list[bytes], ch: _Channel, med: ChannelMedium) -> None:
        scratch: list[bytes] = []
        stamp = STAMP_FORMAT % time.time()
        med.read()
        for tok in tokens:
            if tok == b"< done " and self.state == STATE_RAW:  # the most common line after a send
                med.done(self)
                continue
            parts = tok.split()
            if len(parts) > 3 and parts[1] == b"send" and parts[0] == b"<" and len(tok) <= MAX_LINE:
                frame = parse_send(parts)
                if frame is not None:
                    self._to_medium(ch, med, *frame)
                    continue
            self._slow(tok, scratch, stamp, [])
            if self.closing or self.channel is not ch:
                break
        med.pump()

    def _to_medium(self, ch: _Channel, med: ChannelMedium, idnorm: bytes, dlc: int, hexdata: bytes) -> None:
        self.frames_in += 1
        ch.frames += 1
        ch.bytes += dlc
        ch.count(idnorm, dlc)
        med.frame(self, self.peer, can.Message(arbitration_id=int(idnorm, 16), is_extended_id=len(idnorm) == 8,
                                               data=bytes.fromhex(hexdata.decode("ascii")), dlc=dlc),
                  (idnorm, hexdata))

    # -- everything but a well-formed send
    def _slow(self, tok: bytes, lines: list[bytes], stamp: bytes, ids: list[bytes]) -> None:
        while True:
            if len(tok) > MAX_LINE and len(tok) > line_limit(tok.lstrip()):
                self._bad("oversized line")
                return
            if self._command(tok.split(), lines, stamp, ids):
                return
            i = tok.rfind(b"<")
            if i <= 0:
                self._bad(tok)
                return
            self._bad(tok[:i])  # junk or a half line before a '<': count it, parse the rest
            if self.closing:
                return
            tok = tok[i:]

    def _command(self, parts: list[bytes], lines: list[bytes], stamp: bytes, ids: list[bytes]) -> bool:
        cmd = parse_command(parts, self.state)
        if cmd is None:
            return False
        match cmd:
            case Send(can_id=idnorm, dlc=dlc, data=hexdata) if self.channel is not None and \
                    self.channel.medium is not None:
                self._to_medium(self.channel, self.channel.medium, idnorm, dlc, hexdata)
            case Participate(name=name, delay=delay, triggers=triggers):
                if self.channel is not None and self.channel.medium is not None:
                    self.channel.medium.participate(self, name, delay, triggers)
            case Wake(at=at):
                if self.channel is not None and self.channel.medium is not None:
                    self.channel.medium.wake(self, at)
            case Leave():
                if self.channel is not None and self.channel.medium is not None:
                    self.channel.medium.leave(self)
            case Unwake():
                if self.channel is not None and self.channel.medium is not None:
                    self.channel.medium.unwake(self)
            case At(at=at):
                if self.channel is not None and self.channel.medium is not None:
                    self.channel.medium.at(self, at)
            case Done():
                if self.channel is not None and self.channel.medium is not None:
                    self.channel.medium.done(self)
            case Send(can_id=idnorm, dlc=dlc, data=hexdata):
                ch = self.channel
                assert ch is not None  # sends are accepted once the channel is open
                lines.append(FRAME_LINE % (idnorm, stamp, hexdata))
                ids.append(idnorm)
                ch.bytes += dlc
                ch.count(idnorm, dlc)
            case Open(channel=name):
                if not self.hub._open(self, name):
                    return False  # no room for another channel
                self.state = STATE_OPEN
                self.transport.write(OK_LINE)
                self._progress()
            case RawMode():
                self.state = STATE_RAW
                self.transport.write(OK_LINE)
                self.hub._subscribe(self)
                if self.timer is not None:
                    self.timer.cancel()
                self.ready_at = self.hub._loop.time() + self.hub.settle
                self.timer = self.hub._loop.call_later(READY_POLL_S if self.local else self.hub.settle,
                                                       self._poll_ready)
            case RawFilter(accept=accept):
                self.accept = accept
            case Echo():
                tr = self.transport
                if tr.get_write_buffer_size() + len(ECHO_LINE) + self.held_bytes > self.hub.queue_limit:
                    self.hub.echo_dropped += 1
                else:
                    tr.write(ECHO_LINE)
                if self.state == STATE_OPEN:
                    self._progress()
        return True

    def _progress(self) -> None:
        """A client that opened but is not in rawmode: restart its idle timeout."""
        if self.timer is not None:
            self.timer.cancel()
        self.timer = self.hub._loop.call_later(self.hub.idle_timeout, self._timeout, "idle")

    def _timeout(self, what: str) -> None:
        self.timer = None
        if self.closing or self.state == STATE_RAW:
            return
        self.hub.timed_out += 1
        self.hub._log(f"{what} timeout", logging.INFO, "%s: %s timeout: closing", self.peer, what)
        self.closing = True
        self.transport.close()

    def _bad(self, what: bytes | str) -> None:
        self.malformed += 1
        self.hub.malformed += 1
        now = time.monotonic()
        leaked = int((now - self.errors_at) / ERROR_LEAK_S)
        if leaked:
            self.errors = max(0, self.errors - leaked)
            self.errors_at = now if self.errors == 0 else self.errors_at + leaked * ERROR_LEAK_S
        self.errors += 1
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s: dropped malformed line %r", self.peer, what[:80])
        if self.errors >= self.hub.max_errors and not self.closing:
            self.hub._log("kicked", logging.INFO, "%s: %d malformed lines (%d recently): disconnecting",
                          self.peer, self.malformed, self.errors)
            self.kicked = True
            self.hub.kicked += 1
            self.closing = True
            self.transport.close()

    # -- output
    def _poll_ready(self) -> None:
        """Until frames may flow: has a loopback client read its rawmode < ok >? (module docstring)"""
        self.timer = None
        if self.ready or self.closing:
            return
        if self.hub._loop.time() >= self.ready_at or self._ok_consumed():
            self.make_ready()
        else:
            self.timer = self.hub._loop.call_later(READY_POLL_S, self._poll_ready)

    def _ok_consumed(self) -> bool:
        if not self.local or self.transport.get_write_buffer_size():
            return False
        sock = self.transport.get_extra_info("socket")
        if sock is None or self.peer_addr is None or self.local_addr is None:
            return False
        try:
            if _INT.unpack(fcntl.ioctl(sock.fileno(), _OUTQ, b"\0" * _INT.size))[0]:
                return False  # not all of it reached the client's socket yet
        except OSError:
            return False
        found = peer_socket(self.peer_addr, self.local_addr)
        return found is not None and found[1] == 0

    def make_ready(self) -> None:
        if self.ready or self.closing:
            return
        self.ready = True
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None
        if self.held:
            self.transport.write(b"".join(self.held))
            self.frames_out += self.held_frames
            self.held = []
            self.held_bytes = self.held_frames = 0

    def deliver(self, data: bytes, n: int) -> None:
        if self.closing:
            return
        limit = self.hub.queue_limit
        if not self.ready:
            if self.held_bytes + len(data) > limit:
                self._drop(n)
            else:
                self.held.append(data)
                self.held_bytes += len(data)
                self.held_frames += n
            return
        tr = self.transport
        if tr.is_closing():
            return  # a dead peer: connection_lost is on its way
        if tr.get_write_buffer_size() + len(data) > limit:
            self._drop(n)
        else:
            tr.write(data)
            self.frames_out += n

    def queued(self) -> int:
        """Bytes waiting for this client in the hub (held frames or the transport's buffer)."""
        return self.held_bytes if not self.ready else self.transport.get_write_buffer_size()

    def _drop(self, n: int) -> None:
        if self.dropped == 0:
            self.hub._log("queue full", logging.WARNING, "%s: output queue full: dropping frames for this client",
                          self.peer)
        self.dropped += n
        ch = self.channel
        assert ch is not None  # frames are delivered to subscribed clients only
        ch.dropped += n

    def snapshot(self) -> ClientStats:
        return ClientStats(peer=self.peer, channel=self.channel.name if self.channel else None,
                           connected=not self.closing, frames_in=self.frames_in,
                           frames_out=self.frames_out, dropped=self.dropped,
                           malformed=self.malformed, kicked=self.kicked, throttled=self.throttled)


# ----------------------------------------------------------------------------- the hub


#: Hub(on_open=...): (channel, client address, hub address) of a client that opened a channel in rawmode
OnOpen = Callable[[str, tuple[str, int], tuple[str, int]], None]


class Hub:
    """The socketcand-protocol hub: ``await start()``, ``port``, ``stats()``, ``await stop()``.

    ``allow_remote``: the non-loopback addresses or networks that may connect (a string
    ``"10.0.0.0/8,192.168.1.5"`` or a list); without it only loopback can be bound. ``same_user``
    (default): loopback clients of another user are refused.
    """

    _loop: asyncio.AbstractEventLoop  # set by start(); clients (and their callbacks) exist only after it

    def __init__(self, host: str = DEFAULT_HOST, port: int = 0, *,
                 allow_remote: str | Iterable[str] | bool | None = None,
                 queue_limit: int = QUEUE_LIMIT, settle: float = SETTLE_S, max_errors: int = MAX_ERRORS,
                 handshake_timeout: float = HANDSHAKE_TIMEOUT, idle_timeout: float = IDLE_TIMEOUT,
                 max_pending: int = MAX_PENDING, fair_rate: float = FAIR_RATE, fair_burst: float = FAIR_BURST,
                 fair_queue: int = FAIR_QUEUE,
                 lag_grace: float = LAG_GRACE, sndbuf: int = SNDBUF, same_user: bool = True,
                 medium: MediumConfig | None = None, on_open: OnOpen | None = None,
                 attack: AttackConfig | None = None):
        check_host(host, allow_remote)
        self.allow = parse_allow_list(allow_remote)
        self.host = host
        self._requested_port = self._port = port
        self.queue_limit = queue_limit
        self.settle = settle
        self.max_errors = max_errors
        self.handshake_timeout = handshake_timeout
        self.idle_timeout = idle_timeout
        self.max_pending = max_pending
        self.fair_rate = fair_rate
        self.fair_burst = fair_burst
        self.fair_queue = fair_queue
        self.lag_grace = lag_grace
        self.sndbuf = sndbuf
        self.uid: int | None = os.geteuid() if same_user else None
        #: every channel's CAN medium (bus.hub_medium); None: the ideal medium
        self.medium = medium
        #: the attacks of a run (bus.attack), on the channel they name; None: none
        self.attack = attack
        #: told of every client that opened a channel and asked for its frames (``< rawmode >``):
        #: (channel, the client's address, the hub's)
        self.on_open = on_open
        self.malformed = self.kicked = self.clients_total = 0
        self.refused = self.timed_out = self.evicted = self.echo_dropped = self.accept_errors = 0
        self.throttled = self.error_frames = 0
        self._channels: dict[str, _Channel] = {}
        self._clients: set[_Client] = set()
        self._pending: dict[_Client, None] = {}  # not opened yet, oldest first
        self._departed: collections.deque[ClientStats] = collections.deque(maxlen=256)
        self._dirty: list[_Channel] = []
        self._flush_handle: asyncio.Handle | None = None
        self._server: asyncio.Server | None = None
        self._started = 0.0
        self._rbuf = memoryview(bytearray(READ_SIZE))  # shared by all clients: reads are sequential
        self._all_gone: asyncio.Event | None = None
        self._log = _LogLimiter()

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        _raise_nofile()
        self._loop.set_exception_handler(self._loop_error)
        try:
            self._server = await self._loop.create_server(lambda: _Client(self), self.host,
                                                          self._requested_port, reuse_address=True, backlog=1024)
        except OSError as exc:
            why = os.strerror(exc.errno) if exc.errno else str(exc)
            raise HubError(f"cannot bind {self.host}:{self._requested_port}: {why.lower()}") from None
        self._port = self._server.sockets[0].getsockname()[1]
        self._started = time.monotonic()
        log.info("listening on %s:%d", self.host, self._port)
        if self.allow:
            log.warning("clients from %s may connect: the socketcand protocol has no authentication, "
                        "anyone at those addresses can read and write the bus",
                        ", ".join(str(n) for n in self.allow))

    @property
    def port(self) -> int:
        """The bound port (the real one after binding port 0)."""
        return self._port

    async def stop(self, grace: float = 1.0) -> None:
        """Stop listening, close every client (flushing what fits in ``grace`` seconds)."""
        if self._server is None:
            return
        self._server.close()
        self._all_gone = asyncio.Event()
        for c in list(self._clients):
            c.closing = True
            c.transport.close()
        if self._clients:
            try:
                await asyncio.wait_for(self._all_gone.wait(), grace)
            except TimeoutError:
                for c in list(self._clients):
                    c.transport.abort()
                await asyncio.sleep(0)
        await self._server.wait_closed()
        self._server = None
        self._log.flush()

    def medium_lateness_ms(self) -> dict[str, float]:
        """Real time on the CAN medium: how far (ms, early or late) from their end on the model's
        clock the hub wrote frames (p50, p99, max over every channel); {} without."""
        lat = sorted(abs(x) for ch in self._channels.values() if ch.medium is not None for x in ch.medium.lateness)
        if not lat:
            return {}
        return {"p50": 1000 * lat[len(lat) // 2], "p99": 1000 * lat[min(len(lat) - 1, int(0.99 * len(lat)))],
                "max": 1000 * lat[-1], "frames": len(lat)}

    def attack_counts(self) -> dict[int, int]:
        """Per attack (its fault number): frames injected, falsified seen, error frames caused (bus.attack)."""
        out: dict[int, int] = {}
        for ch in self._channels.values():
            if ch.attacker is not None:
                for index, n in ch.attacker.counts.items():
                    out[index] = out.get(index, 0) + n
        return out

    def can_events(self) -> list[dict]:
        """The CAN medium's ``can_state`` events of every channel (lockstep), in time order."""
        return [ev for ch in self._channels.values() if ch.medium is not None for ev in ch.medium.events]

    def stats(self) -> HubStats:
        chans = {}
        for name, ch in self._channels.items():
            ids = {k.decode(): IdStats(frames=v[0], bytes=v[1]) for k, v in ch.ids.items()}
            med = ch.medium  # its error frames (destroyed transmissions) count with the hub's own
            chans[name] = ChannelStats(frames=ch.frames, bytes=ch.bytes, dropped=ch.dropped,
                                       clients=ch.clients, clients_total=ch.clients_total, ids=ids,
                                       throttled=ch.throttled, ids_other=ch.ids_other,
                                       error_frames=ch.error_frames + (med.error_frames if med else 0),
                                       medium_refused=med.refused if med else 0)
        peers = list(self._departed) + [c.snapshot() for c in self._clients]
        return HubStats(uptime_s=time.monotonic() - self._started if self._started else 0.0,
                        clients=len(self._clients), clients_total=self.clients_total,
                        malformed=self.malformed, dropped=sum(c.dropped for c in chans.values()),
                        kicked=self.kicked, channels=chans, peers=peers, refused=self.refused,
                        timed_out=self.timed_out, evicted=self.evicted, throttled=self.throttled,
                        echo_dropped=self.echo_dropped, accept_errors=self.accept_errors,
                        error_frames=self.error_frames + sum(
                            ch.medium.error_frames for ch in self._channels.values() if ch.medium))

    def error_frame(self, channel: str, err_id: int, data: bytes, stamp: float) -> None:
        """Show a CAN error frame to every rawmode client of ``channel``, as socketcand does.

        ``err_id``: the error class (``CAN_ERR_*`` of linux/can/error.h, :mod:`bus.can_error`;
        without CAN_ERR_FLAG, within CAN_ERR_MASK); ``data``: the SocketCAN frame's detail bytes (at
        most 8); ``stamp``: when it happened (``time.time()`` seconds, as frame stamps).

        Each client gets ``< error CLASS SEC.USEC >`` (:func:`bus.hub_protocol.error_line`). Like
        socketcand's the line has no data: ``data`` is checked, not sent. It goes out in the channel's
        global order, after the frames already read in this loop iteration, through the same
        queues (held for a client that has not read its ``< ok >`` yet, dropped and counted as
        ``dropped`` for one whose queue is full). Every receiver gets it, the transmitter of a
        destroyed frame included (every node on the bus sees an error flag).
        A client with a ``< rawfilter >`` gets it only if it asked for the class as an extended ID:
        the filter is the exact-ID filter of its python-can bus, and python-can matches an error
        frame from socketcand as ``arbitration_id=CLASS, is_extended_id=True``, so the client would
        drop any other (socketcand itself has no per-client filter: which classes it sends is the
        daemon's ``-e`` error mask, src/state_raw.c CAN_RAW_ERR_FILTER; the hub sends every class).
        Counted in ``error_frames`` (channel and hub), not in ``frames``/``bytes``/``ids``. A channel
        nobody has opened has no receiver: nothing is sent or counted. Call it on the hub's loop.
        """
        if not 0 <= err_id <= CAN_ERR_MASK:
            raise ValueError(f"error class {err_id:#x} is not within CAN_ERR_MASK (0x1FFFFFFF)")
        if len(data) > 8:
            raise ValueError(f"an error frame has at most 8 data bytes, got {len(data)}")
        ch = self._channels.get(channel)
        if ch is None:
            return
        ch.error_frames += 1
        self.error_frames += 1
        line = error_line(err_id, stamp)
        self._enqueue(ch, None, line, 1, [line], [b"%08X" % err_id])

    # -- who may connect
    def _admit(self, c: _Client) -> str | None:
        """None if ``c`` may connect, else why not."""
        if c.peer_addr is None or c.local_addr is None:
            return "no peer address"
        try:
            addr = ipaddress.ip_address(c.peer_addr[0].split("%")[0])
        except ValueError:
            return "unknown peer address"
        mapped = getattr(addr, "ipv4_mapped", None)
        if mapped is not None:
            addr = mapped
        # a client on this machine (loopback, or one of its own addresses): its socket is in this
        # kernel's tables, and only the hub's user may connect, whatever the allow-list says
        found = None if self.uid is None else peer_socket(c.peer_addr, c.local_addr)
        if found is None and self.uid is not None and mapped is not None:  # IPv4 client, dual-stack socket
            found = peer_socket((str(mapped), c.peer_addr[1]),
                                (c.local_addr[0].removeprefix("::ffff:"), c.local_addr[1]))
        if not addr.is_loopback and found is None:  # another host
            if any(addr in net for net in self.allow):
                return None
            return "address not in the allow-list (--allow-remote)"
        c.local = addr.is_loopback
        if self.uid is None:
            return None
        if found is None:
            return "cannot tell which user owns it"
        if found[0] != self.uid:
            return f"owned by uid {found[0]}, the hub serves uid {self.uid} only"
        return None

    def _refuse(self, c: _Client, why: str) -> None:
        self.refused += 1
        self._log("refused", logging.WARNING, "%s: connection refused: %s", c.peer, why)

    def _loop_error(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        msg = str(context.get("message", ""))
        if "accept" in msg:
            self.accept_errors += 1
            self._evict_oldest(8)  # free descriptors (asyncio retries the accept in a second)
            self._log("accept error", logging.WARNING, "accept failed (%s): closed the oldest unopened clients",
                      context.get("exception") or msg)
            return
        self._log("event loop error", logging.ERROR, "event loop: %s: %s", msg, context.get("exception"))

    def _evict_oldest(self, n: int = 1) -> None:
        for c in list(self._pending)[:n]:
            self._pending.pop(c, None)
            self.evicted += 1
            self._log("evicted", logging.INFO, "%s: closed: too many clients that have not opened a channel",
                      c.peer)
            c.closing = True
            c.transport.abort()

    # -- called by _Client
    def _joined(self, c: _Client) -> None:
        self._clients.add(c)
        self.clients_total += 1
        self._pending[c] = None
        if len(self._pending) > self.max_pending:
            self._evict_oldest()
        log.debug("%s: connected", c.peer)

    def _left(self, c: _Client) -> None:
        self._clients.discard(c)
        self._pending.pop(c, None)
        ch = c.channel
        if ch is not None:
            ch.clients -= 1
            if c in ch.receivers:
                ch.receivers = [r for r in ch.receivers if r is not c]
        self._departed.append(c.snapshot())
        log.debug("%s: disconnected", c.peer)
        if not self._clients and self._all_gone is not None:
            self._all_gone.set()

    def _open(self, c: _Client, name: str) -> bool:
        ch = self._channels.get(name)
        if ch is None:
            if len(self._channels) >= MAX_CHANNELS:
                for old in [k for k, v in self._channels.items() if v.clients == 0]:
                    del self._channels[old]
                if len(self._channels) >= MAX_CHANNELS:
                    return False
            ch = self._channels[name] = _Channel(name)
            if self.attack is not None and name == self.attack.channel:
                ch.attacker = Attacker(self.attack)
            if self.medium is not None:
                ch.medium = ChannelMedium(self.medium, self._loop, self._emitter(ch), time.time(),
                                          attacker=ch.attacker)
        ch.clients += 1
        ch.clients_total += 1
        c.channel = ch
        self._pending.pop(c, None)
        return True

    def _subscribe(self, c: _Client) -> None:
        ch = c.channel
        assert ch is not None  # rawmode comes after open
        ch.receivers = ch.receivers + [c]
        if self.on_open is not None and c.peer_addr is not None and c.local_addr is not None:
            self.on_open(ch.name, c.peer_addr, c.local_addr)  # from now on it gets every frame (held until ready)

    def _enqueue(self, ch: _Channel, sender: _Client | None, data: bytes, n: int, lines: list[bytes],
                 ids: list[bytes]) -> None:
        ch.batch.append((sender, data, n, lines, ids))
        if not ch.dirty:
            ch.dirty = True
            self._dirty.append(ch)
            if self._flush_handle is None:
                # after every socket that was readable in this loop iteration: one write per client
                self._flush_handle = self._loop.call_soon(self._flush)

    def _inject(self, ch: _Channel, frames: list[can.Message]) -> None:
        """The attacker's frames (no sender: every client gets them), after what was read so far."""
        stamp = STAMP_FORMAT % time.time()
        lines, ids, nbytes = [], [], 0
        for f in frames:
            idnorm, data = b"%03X" % f.arbitration_id, bytes(f.data)
            lines.append(FRAME_LINE % (idnorm, stamp, binascii.hexlify(data).upper()))
            ids.append(idnorm)
            ch.count(idnorm, len(data))
            nbytes += len(data)
        ch.frames += len(lines)
        ch.bytes += nbytes
        self._enqueue(ch, None, b"".join(lines), len(lines), lines, ids)

    def _emitter(self, ch: _Channel) -> Any:
        """The medium's output for channel ``ch``: its lines join ``ch.mout`` in order."""
        def emit(sender: Any, line: bytes, idnorm: bytes, only: Any, skip: frozenset) -> None:
            ch.mout.append((sender, line, idnorm, only, skip))
            if not ch.dirty:
                ch.dirty = True
                self._dirty.append(ch)
                if self._flush_handle is None:
                    self._flush_handle = self._loop.call_soon(self._flush)
        return emit

    @staticmethod
    def _flush_medium(ch: _Channel) -> None:
        """The medium's lines to each client, in order. A participant of the simulated time acts
        only at its marks, so what it is sent waits, in order, until a line is for it alone (a
        mark, its controller's state): one write per mark instead of one per batch."""
        out, ch.mout = ch.mout, []
        med = ch.medium
        assert med is not None
        by_id: dict[bytes, list[int]] = {}  # positions of the lines for everyone, by ID
        only: dict[_Client, list[int]] = {}  # positions of the lines for one client
        everyone = []
        for pos, (_, _, idnorm, one, _) in enumerate(out):
            if one is None:
                by_id.setdefault(idnorm, []).append(pos)
                everyone.append(pos)
            else:
                only.setdefault(one, []).append(pos)
        for c in ch.receivers:
            accept, own = c.accept, only.get(c)
            if accept is None:
                positions = everyone
            else:  # a node that listens to a few IDs: their lines only, in the channel's order
                ids = accept if len(accept) < len(by_id) else [cid for cid in by_id if cid in accept]
                positions = [pos for cid in ids if cid in by_id for pos in by_id[cid]]
                if len(positions) > 1:
                    positions.sort()
            if own:
                positions = sorted(positions + own)
            mine = [out[pos][1] for pos in positions
                    if out[pos][3] is c or (out[pos][0] is not c and c not in out[pos][4])]
            if not mine and not c.mheld:
                continue
            if own is None and len(c.mheld) < MAX_HELD_LINES and med.participant(c):
                c.mheld += mine
                continue
            if c.mheld:
                mine, c.mheld = c.mheld + mine, []
            c.deliver(b"".join(mine), len(mine))

    def _flush(self) -> None:
        self._flush_handle = None
        dirty, self._dirty = self._dirty, []
        for ch in dirty:
            ch.dirty = False
            if ch.medium is not None:
                self._flush_medium(ch)
                continue
            batch, ch.batch = ch.batch, []
            everything, total = b"", 0
            senders: set[_Client | None] | None = None  # of a batch of several reads, computed once
            for c in ch.receivers:
                accept = c.accept
                if accept is not None:
                    self._deliver_filtered(c, accept, batch)
                    continue
                if len(batch) == 1:
                    if batch[0][0] is not c:
                        c.deliver(batch[0][1], batch[0][2])
                    continue
                if senders is None:
                    everything = b"".join([b[1] for b in batch])
                    total = sum(b[2] for b in batch)
                    senders = {b[0] for b in batch}
                if c in senders:
                    mine = [b for b in batch if b[0] is not c]
                    if mine:
                        c.deliver(b"".join([b[1] for b in mine]), sum(b[2] for b in mine))
                else:
                    c.deliver(everything, total)

    # -- fairness (module docstring)
    def _live_laggers(self, ch: _Channel, sender: _Client | None) -> bool:
        """Is a receiver of ``ch`` (other than ``sender``) lagging, and not for longer than
        ``lag_grace`` (a client that stopped reading must not stall a sender for ever)?"""
        now = time.monotonic()
        return any(r is not sender and now - r.lag_since < self.lag_grace for r in ch.lagging)

    def _throttle(self, sender: _Client, ch: _Channel) -> None:
        if sender.paused or not self._live_laggers(ch, sender):
            return
        sender.paused = True
        sender.throttled += 1
        ch.throttled += 1
        self.throttled += 1
        ch.paused[sender] = None
        sender.transport.pause_reading()
        self._log("throttled", logging.INFO, "%s: sending above %.0f frames/s while a receiver lags: "
                  "not read until it catches up", sender.peer, self.fair_rate)
        if ch.recheck is None:
            ch.recheck = self._loop.call_later(self.lag_grace, self._recheck, ch)

    def _recheck(self, ch: _Channel) -> None:
        ch.recheck = None
        if ch.paused:
            self._unthrottle(ch)
            if ch.paused:
                ch.recheck = self._loop.call_later(self.lag_grace / 4, self._recheck, ch)

    def _unthrottle(self, ch: _Channel) -> None:
        for s in list(ch.paused):
            if not self._live_laggers(ch, s):
                del ch.paused[s]
                s.paused = False
                if not s.closing:
                    s.transport.resume_reading()

    @staticmethod
    def _deliver_filtered(c: _Client, accept: frozenset[bytes], batch: list[_Batch]) -> None:
        lines = [line for sender, _, _, ls, ids in batch if sender is not c
                 for line, cid in zip(ls, ids, strict=False) if cid in accept]
        if lines:
            c.deliver(b"".join(lines), len(lines))


def _raise_nofile() -> None:
    """Raise this process's open-file limit to its hard limit (idle sockets must not lock out a node)."""
    try:
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        if hard == resource.RLIM_INFINITY:
            hard = max(soft, 1 << 20)
        if soft < hard:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    except (OSError, ValueError):  # pragma: no cover - not allowed: keep the soft limit
        pass


# ----------------------------------------------------------------------------- how to connect


def connect_line(host: str, port: int, channel: str = DEFAULT_CHANNEL) -> str:
    """The one line ``ecu-sim bus`` prints: where the hub is and how to connect to it."""
    cfg = json.dumps({"host": host, "port": port, "tcp_tune": True})
    return (f"ecu-sim bus: socketcand hub on {host}:{port} (any channel name is a bus; the project uses "
            f"{channel}); connect with python-can: can.Bus(interface='socketcand', channel='{channel}', "
            f"host='{host}', port={port}, tcp_tune=True), or CAN_INTERFACE=socketcand CAN_CHANNEL={channel} "
            f"CAN_CONFIG='{cfg}', or: python -m can.logger -i socketcand -c {channel} "
            f"--bus-kwargs host={host} port={port} tcp_tune=True")
