"""The socketcand-protocol hub (the virtual CAN bus): an asyncio TCP server on 127.0.0.1.

The hub is an asyncio TCP server speaking socketcand's rawmode protocol (the grammar is in
:mod:`bus.hub_protocol`), so python-can's stock ``interface="socketcand"`` client (and any
other socketcand client) connects to it unchanged::

    server: < hi >                        client: < open vcan0 >
    server: < ok >                        client: < rawmode >
    server: < ok >                        client: < send 123 2 11 22 >
    server (to every other client of vcan0): < frame 123 1712345678.123456 1122 >

Each channel name is a separate bus with one global frame order; every frame is stamped once
with the hub's receive time and sent to every *other* client of its channel.

Frames read from all clients in one event-loop iteration are written with one
``transport.write`` per receiving client (the flush runs via ``call_soon``); accepted sockets get
TCP_NODELAY.

Robustness rules (DESIGN section 2):

- a new client is sent no frame until its ``< ok >``s have gone out alone: frames for it are
  held until it sends its next command or ``settle`` seconds after the rawmode ``< ok >``;
- a malformed, unknown or oversized (> 200 bytes without ``>``) line is dropped and counted,
  nothing is written back; after ``max_errors`` malformed lines in a row the client is
  disconnected (a peer that speaks only garbage);
- each client has a bounded output queue (``queue_limit`` bytes in the transport's write
  buffer); frames that do not fit are dropped for that client only, and counted.

``python -m bus.hub_cli`` and ``ecu-sim bus`` run it standalone (:mod:`bus.hub_cli`);
:class:`bus.hub_process.HubProcess` runs it as a subprocess for tests, benchmarks and tools.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import ipaddress
import json
import logging
import os
import re
import socket
import time
from typing import Any, TypeAlias, cast

from bus.errors import HubError
from bus.hub_protocol import (
    ECHO_LINE,
    FRAME_LINE,
    HI_LINE,
    MAX_LINE,
    OK_LINE,
    STAMP_FORMAT,
    STATE_HI,
    STATE_OPEN,
    STATE_RAW,
    Echo,
    Open,
    RawFilter,
    RawMode,
    Send,
    parse_command,
    parse_send,
)

__all__ = ["DEFAULT_CHANNEL", "DEFAULT_HOST", "DEFAULT_PORT", "MAX_ERRORS", "QUEUE_LIMIT", "READY_RE", "SETTLE_S",
           "ChannelStats", "ClientStats", "Hub", "HubError", "HubStats", "IdStats", "check_host", "connect_line"]

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
DEFAULT_CHANNEL = "vcan0"
QUEUE_LIMIT = 1 << 20  # bytes waiting in one client's write buffer before frames are dropped
SETTLE_S = 0.25  # hold frames for a new client this long after its rawmode < ok > (or until it sends)
MAX_ERRORS = 100  # malformed lines in a row before a client is disconnected
READ_SIZE = 1 << 16
READY_RE = re.compile(r"socketcand hub on (\S+):(\d+)")  # matches connect_line()


def check_host(host: str, allow_remote: bool) -> None:
    """Raise HubError unless ``host`` is a loopback address or remote binding is allowed."""
    if allow_remote or host == "localhost":
        return
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise HubError(f"refusing to bind {host or '(all addresses)'}: the hub serves loopback only "
                       f"(127.0.0.1); pass --allow-remote (allow_remote=True) to bind another address")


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
    ids: dict[str, IdStats] = dataclasses.field(default_factory=dict)  # "123" / "00000123"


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
        for name, ch in sorted(self.channels.items()):
            rate = ch.frames / self.uptime_s if self.uptime_s > 0 else 0.0
            lines.append(f"channel {name}: {ch.frames} frames, {ch.bytes} bytes ({rate:.1f} frames/s), "
                         f"{ch.dropped} dropped, {ch.clients_total} clients")
            for cid, s in sorted(ch.ids.items(), key=lambda kv: (len(kv[0]), kv[0])):
                lines.append(f"  {cid:>8}  {s.frames:>10} frames  {s.bytes:>10} bytes")
        return "\n".join(lines)


#: one read's frames in a channel's batch: (sender, joined lines, n, lines, normalised IDs)
_Batch: TypeAlias = "tuple[_Client, bytes, int, list[bytes], list[bytes]]"


class _Channel:
    __slots__ = ("name", "receivers", "batch", "dirty", "frames", "bytes", "dropped", "clients",
                 "clients_total", "ids")

    def __init__(self, name: str):
        self.name = name
        self.receivers: list[_Client] = []  # copy-on-write: safe to iterate while clients leave
        self.batch: list[_Batch] = []  # since the last flush
        self.dirty = False
        self.frames = self.bytes = self.dropped = self.clients = self.clients_total = 0
        self.ids: dict[bytes, list[int]] = {}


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
        self.state = STATE_HI
        self.channel: _Channel | None = None
        self.ready = False  # may be sent frames (its < ok >s went out alone)
        self.closing = False
        self.held: list[bytes] = []
        self.held_bytes = self.held_frames = 0
        self.settle_handle: asyncio.TimerHandle | None = None
        self.tail = b""
        self.skipping = False  # inside an oversized line: drop until the next '>'
        self.streak = 0
        self.frames_in = self.frames_out = self.dropped = self.malformed = 0
        self.kicked = False
        #: None = every frame; else the normalised IDs this client asked for (``< rawfilter ... >``)
        self.accept: frozenset[bytes] | None = None

    # -- asyncio callbacks
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # a TCP server's transports are stream transports (asyncio's _SelectorSocketTransport)
        self.transport = cast(asyncio.Transport, transport)
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:  # pragma: no cover - not a TCP socket
                pass
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if peer else "?"
        self.hub._joined(self)
        self.transport.write(HI_LINE)

    def connection_lost(self, exc: Exception | None) -> None:
        self.closing = True
        if self.settle_handle is not None:
            self.settle_handle.cancel()
        self.hub._left(self)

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
        if len(tail) > MAX_LINE:
            self._bad("oversized line")
            tail = b""
            self.skipping = True
        self.tail = tail
        if not tokens:
            return
        if self.state == STATE_RAW and not self.ready:
            self.make_ready()  # it read its < ok >: it has sent something since
        ch = self.channel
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
                        ch.ids[idnorm] = st = [0, 0]
                    st[0] += 1
                    st[1] += dlc
                    self.streak = 0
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
            self.hub._enqueue(ch, self, b"".join(lines), n, lines, ids)

    # -- everything but a well-formed send
    def _slow(self, tok: bytes, lines: list[bytes], stamp: bytes, ids: list[bytes]) -> None:
        while True:
            if len(tok) > MAX_LINE:
                self._bad("oversized line")
                return
            if self._command(tok.split(), lines, stamp, ids):
                self.streak = 0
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
            case Send(can_id=idnorm, dlc=dlc, data=hexdata):
                ch = self.channel
                assert ch is not None  # sends are accepted once the channel is open
                lines.append(FRAME_LINE % (idnorm, stamp, hexdata))
                ids.append(idnorm)
                ch.bytes += dlc
                st = ch.ids.setdefault(idnorm, [0, 0])
                st[0] += 1
                st[1] += dlc
            case Open(channel=name):
                self.state = STATE_OPEN
                self.hub._open(self, name)
                self.transport.write(OK_LINE)
            case RawMode():
                self.state = STATE_RAW
                self.transport.write(OK_LINE)
                self.hub._subscribe(self)
                self.settle_handle = self.hub._loop.call_later(self.hub.settle, self.make_ready)
            case RawFilter(accept=accept):
                self.accept = accept
            case Echo():
                self.transport.write(ECHO_LINE)
        return True

    def _bad(self, what: bytes | str) -> None:
        self.malformed += 1
        self.hub.malformed += 1
        self.streak += 1
        if log.isEnabledFor(logging.DEBUG):
            log.debug("%s: dropped malformed line %r", self.peer, what[:80])
        if self.streak >= self.hub.max_errors and not self.closing:
            log.info("%s: %d malformed lines in a row: disconnecting", self.peer, self.streak)
            self.kicked = True
            self.hub.kicked += 1
            self.closing = True
            self.transport.close()

    # -- output
    def make_ready(self) -> None:
        if self.ready or self.closing:
            return
        self.ready = True
        if self.settle_handle is not None:
            self.settle_handle.cancel()
            self.settle_handle = None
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

    def _drop(self, n: int) -> None:
        if self.dropped == 0:
            log.warning("%s: output queue full: dropping frames for this client", self.peer)
        self.dropped += n
        ch = self.channel
        assert ch is not None  # frames are delivered to subscribed clients only
        ch.dropped += n

    def snapshot(self) -> ClientStats:
        return ClientStats(peer=self.peer, channel=self.channel.name if self.channel else None,
                           connected=not self.closing, frames_in=self.frames_in,
                           frames_out=self.frames_out, dropped=self.dropped,
                           malformed=self.malformed, kicked=self.kicked)


# ----------------------------------------------------------------------------- the hub


class Hub:
    """The socketcand-protocol hub: ``await start()``, ``port``, ``stats()``, ``await stop()``."""

    _loop: asyncio.AbstractEventLoop  # set by start(); clients (and their callbacks) exist only after it

    def __init__(self, host: str = DEFAULT_HOST, port: int = 0, *, allow_remote: bool = False,
                 queue_limit: int = QUEUE_LIMIT, settle: float = SETTLE_S, max_errors: int = MAX_ERRORS):
        check_host(host, allow_remote)
        self.host = host
        self._requested_port = self._port = port
        self.queue_limit = queue_limit
        self.settle = settle
        self.max_errors = max_errors
        self.malformed = 0
        self.kicked = 0
        self.clients_total = 0
        self._channels: dict[str, _Channel] = {}
        self._clients: set[_Client] = set()
        self._departed: collections.deque[ClientStats] = collections.deque(maxlen=256)
        self._dirty: list[_Channel] = []
        self._flush_handle: asyncio.Handle | None = None
        self._server: asyncio.Server | None = None
        self._started = 0.0
        self._rbuf = memoryview(bytearray(READ_SIZE))  # shared by all clients: reads are sequential
        self._all_gone: asyncio.Event | None = None

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        try:
            self._server = await self._loop.create_server(lambda: _Client(self), self.host,
                                                          self._requested_port, reuse_address=True)
        except OSError as exc:
            why = os.strerror(exc.errno) if exc.errno else str(exc)
            raise HubError(f"cannot bind {self.host}:{self._requested_port}: {why.lower()}") from None
        self._port = self._server.sockets[0].getsockname()[1]
        self._started = time.monotonic()
        log.info("listening on %s:%d", self.host, self._port)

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

    def stats(self) -> HubStats:
        chans = {}
        for name, ch in self._channels.items():
            ids = {k.decode(): IdStats(frames=v[0], bytes=v[1]) for k, v in ch.ids.items()}
            chans[name] = ChannelStats(frames=ch.frames, bytes=ch.bytes, dropped=ch.dropped,
                                       clients=ch.clients, clients_total=ch.clients_total, ids=ids)
        peers = list(self._departed) + [c.snapshot() for c in self._clients]
        return HubStats(uptime_s=time.monotonic() - self._started if self._started else 0.0,
                        clients=len(self._clients), clients_total=self.clients_total,
                        malformed=self.malformed, dropped=sum(c.dropped for c in chans.values()),
                        kicked=self.kicked, channels=chans, peers=peers)

    # -- called by _Client
    def _joined(self, c: _Client) -> None:
        self._clients.add(c)
        self.clients_total += 1
        log.debug("%s: connected", c.peer)

    def _left(self, c: _Client) -> None:
        self._clients.discard(c)
        ch = c.channel
        if ch is not None:
            ch.clients -= 1
            if c in ch.receivers:
                ch.receivers = [r for r in ch.receivers if r is not c]
        self._departed.append(c.snapshot())
        log.debug("%s: disconnected", c.peer)
        if not self._clients and self._all_gone is not None:
            self._all_gone.set()

    def _open(self, c: _Client, name: str) -> None:
        ch = self._channels.get(name)
        if ch is None:
            ch = self._channels[name] = _Channel(name)
        ch.clients += 1
        ch.clients_total += 1
        c.channel = ch

    def _subscribe(self, c: _Client) -> None:
        ch = c.channel
        assert ch is not None  # rawmode comes after open
        ch.receivers = ch.receivers + [c]

    def _enqueue(self, ch: _Channel, sender: _Client, data: bytes, n: int, lines: list[bytes],
                 ids: list[bytes]) -> None:
        ch.batch.append((sender, data, n, lines, ids))
        if not ch.dirty:
            ch.dirty = True
            self._dirty.append(ch)
            if self._flush_handle is None:
                # after every socket that was readable in this loop iteration: one write per client
                self._flush_handle = self._loop.call_soon(self._flush)

    def _flush(self) -> None:
        self._flush_handle = None
        dirty, self._dirty = self._dirty, []
        for ch in dirty:
            ch.dirty = False
            batch, ch.batch = ch.batch, []
            everything, total = b"", 0
            senders: set[_Client] | None = None  # of a batch of several reads, computed once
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

    @staticmethod
    def _deliver_filtered(c: _Client, accept: frozenset[bytes], batch: list[_Batch]) -> None:
        lines = [line for sender, _, _, ls, ids in batch if sender is not c
                 for line, cid in zip(ls, ids, strict=False) if cid in accept]
        if lines:
            c.deliver(b"".join(lines), len(lines))


# ----------------------------------------------------------------------------- how to connect


def connect_line(host: str, port: int, channel: str = DEFAULT_CHANNEL) -> str:
    """The one line ``ecu-sim bus`` prints: where the hub is and how to connect to it."""
    cfg = json.dumps({"host": host, "port": port, "tcp_tune": True})
    return (f"ecu-sim bus: socketcand hub on {host}:{port} (any channel name is a bus; the project uses "
            f"{channel}); connect with python-can: can.Bus(interface='socketcand', channel='{channel}', "
            f"host='{host}', port={port}, tcp_tune=True), or CAN_INTERFACE=socketcand CAN_CHANNEL={channel} "
            f"CAN_CONFIG='{cfg}', or: python -m can.logger -i socketcand -c {channel} "
            f"--bus-kwargs host={host} port={port} tcp_tune=True")

