"""Run the socketcand-protocol hub (the virtual CAN bus) on 127.0.0.1.

The hub is an asyncio TCP server speaking socketcand's rawmode protocol, so python-can's
stock ``interface="socketcand"`` client (and any other socketcand client) connects to it
unchanged::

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

``python -m bus.hub`` and ``ecu-sim bus`` run it standalone; :class:`HubProcess` runs it as a
subprocess for tests, benchmarks and the node launcher.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import dataclasses
import ipaddress
import json
import logging
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import weakref
from pathlib import Path
from typing import Any

log = logging.getLogger("bus.hub")  # also when run as __main__

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 29536
DEFAULT_CHANNEL = "vcan0"
QUEUE_LIMIT = 1 << 20  # bytes waiting in one client's write buffer before frames are dropped
SETTLE_S = 0.25  # hold frames for a new client this long after its rawmode < ok > (or until it sends)
MAX_ERRORS = 100  # malformed lines in a row before a client is disconnected
MAX_LINE = 200  # bytes without '>' before a line counts as oversized
MAX_CHANNEL_NAME = 64
READ_SIZE = 1 << 16
READY_RE = re.compile(r"socketcand hub on (\S+):(\d+)")
STATS_PREFIX = "stats-json "

_HEX = b"0123456789abcdefABCDEF"
_DLC = {b"%d" % i: i for i in range(9)}
_OK = b"< ok >"
_HI, _RAW, _OPEN = 0, 2, 1  # client states


class HubError(Exception):
    """A hub that cannot start (refused host, port in use); the message is one line."""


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
    def from_dict(cls, d: dict[str, Any]) -> "HubStats":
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


class _Channel:
    __slots__ = ("name", "receivers", "batch", "dirty", "frames", "bytes", "dropped", "clients",
                 "clients_total", "ids")

    def __init__(self, name: str):
        self.name = name
        self.receivers: list[_Client] = []  # copy-on-write: safe to iterate while clients leave
        # (sender, joined lines, n, lines, normalised IDs) since the last flush
        self.batch: list[tuple[_Client, bytes, int, list[bytes], list[bytes]]] = []
        self.dirty = False
        self.frames = self.bytes = self.dropped = self.clients = self.clients_total = 0
        self.ids: dict[bytes, list[int]] = {}


# ----------------------------------------------------------------------------- protocol


def parse_send(parts: list[bytes]) -> tuple[bytes, int, bytes] | None:
    """``[b"<", b"send", ID, DLC, *bytes]`` -> (normalised ID, DLC, contiguous upper hex) or None.

    IDs of 1-3 hex digits are standard (<= 0x7FF), 8 digits extended (<= 0x1FFFFFFF); the DLC is
    0..8 and must match the number of data bytes (1-2 hex digits each).
    """
    cid, dlc_txt = parts[2], parts[3]
    n = len(cid)
    dlc = _DLC.get(dlc_txt)
    if dlc is None or len(parts) != 4 + dlc or cid.translate(None, _HEX):
        return None
    if n == 8:
        if int(cid, 16) > 0x1FFFFFFF:
            return None
        idnorm = cid.upper()
    elif n <= 3:
        value = int(cid, 16)
        if value > 0x7FF:
            return None
        idnorm = b"%03X" % value
    else:
        return None
    data = b"".join(parts[4:])
    if len(data) != 2 * dlc:
        if any(len(p) > 2 for p in parts[4:]):
            return None
        data = b"".join(p.rjust(2, b"0") for p in parts[4:])
    if data.translate(None, _HEX):
        return None
    return idnorm, dlc, data.upper()


class _Client(asyncio.BufferedProtocol):
    """One TCP connection to the hub.

    A BufferedProtocol reading into the hub's one preallocated buffer: a plain Protocol's
    ``recv(256 KiB)`` costs an mmap/mremap/munmap per read.
    """

    def __init__(self, hub: "Hub"):
        self.hub = hub
        self.transport: asyncio.Transport | None = None
        self.peer = "?"
        self.state = _HI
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
        self.transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:  # pragma: no cover - not a TCP socket
                pass
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if peer else "?"
        self.hub._joined(self)
        transport.write(b"< hi >")  # type: ignore[attr-defined]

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
        if self.state == _RAW and not self.ready:
            self.make_ready()  # it read its < ok >: it has sent something since
        ch = self.channel
        lines: list[bytes] = []
        ids: list[bytes] = []
        stamp = b"%.6f" % time.time()
        nbytes = 0
        for tok in tokens:
            parts = tok.split()
            if (len(parts) > 3 and parts[1] == b"send" and parts[0] == b"<" and ch is not None
                    and len(tok) <= MAX_LINE):
                frame = parse_send(parts)
                if frame is not None:  # the hot path, inlined
                    idnorm, dlc, hexdata = frame
                    lines.append(b"< frame %s %s %s >" % (idnorm, stamp, hexdata))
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
            n = len(lines)
            self.frames_in += n
            ch.frames += n  # type: ignore[union-attr]
            ch.bytes += nbytes  # type: ignore[union-attr]
            self.hub._enqueue(ch, self, b"".join(lines), n, lines, ids)  # type: ignore[arg-type]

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
        if len(parts) < 2 or parts[0] != b"<":
            return False
        cmd, n = parts[1], len(parts)
        if cmd == b"send" and n > 3 and self.channel is not None:
            frame = parse_send(parts)
            if frame is None:
                return False
            idnorm, dlc, hexdata = frame
            lines.append(b"< frame %s %s %s >" % (idnorm, stamp, hexdata))
            ids.append(idnorm)
            ch = self.channel
            ch.bytes += dlc
            st = ch.ids.setdefault(idnorm, [0, 0])
            st[0] += 1
            st[1] += dlc
        elif cmd == b"open" and n == 3 and self.state == _HI:
            name = parts[2]
            if len(name) > MAX_CHANNEL_NAME or not name.isascii() or b"<" in name:
                return False
            self.state = _OPEN
            self.hub._open(self, name.decode("ascii"))
            self.transport.write(_OK)  # type: ignore[union-attr]
        elif cmd == b"rawmode" and n == 2 and self.state == _OPEN:
            self.state = _RAW
            self.transport.write(_OK)  # type: ignore[union-attr]
            self.hub._subscribe(self)
            self.settle_handle = self.hub._loop.call_later(self.hub.settle, self.make_ready)  # type: ignore
        elif cmd == b"rawfilter" and self.state == _RAW:
            # The hub's one extension of the protocol (stock clients never send it): receive only
            # these IDs (1-3 hex digits standard, 8 extended); no ID = everything again.
            accept = set()
            for cid in parts[2:]:
                norm = parse_send([b"<", b"send", cid, b"0"])
                if norm is None:
                    return False
                accept.add(norm[0])
            self.accept = frozenset(accept) if accept else None
        elif cmd == b"echo" and n == 2:
            self.transport.write(b"< echo >")  # type: ignore[union-attr]
        else:
            return False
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
            self.transport.close()  # type: ignore[union-attr]

    # -- output
    def make_ready(self) -> None:
        if self.ready or self.closing:
            return
        self.ready = True
        if self.settle_handle is not None:
            self.settle_handle.cancel()
            self.settle_handle = None
        if self.held:
            self.transport.write(b"".join(self.held))  # type: ignore[union-attr]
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
        if tr.is_closing():  # type: ignore[union-attr]
            return  # a dead peer: connection_lost is on its way
        if tr.get_write_buffer_size() + len(data) > limit:  # type: ignore[union-attr]
            self._drop(n)
        else:
            tr.write(data)  # type: ignore[union-attr]
            self.frames_out += n

    def _drop(self, n: int) -> None:
        if self.dropped == 0:
            log.warning("%s: output queue full: dropping frames for this client", self.peer)
        self.dropped += n
        self.channel.dropped += n  # type: ignore[union-attr]

    def snapshot(self) -> ClientStats:
        return ClientStats(peer=self.peer, channel=self.channel.name if self.channel else None,
                           connected=not self.closing, frames_in=self.frames_in,
                           frames_out=self.frames_out, dropped=self.dropped,
                           malformed=self.malformed, kicked=self.kicked)


# ----------------------------------------------------------------------------- the hub


class Hub:
    """The socketcand-protocol hub: ``await start()``, ``port``, ``stats()``, ``await stop()``."""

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
        self._server: asyncio.base_events.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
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
            c.transport.close()  # type: ignore[union-attr]
        if self._clients:
            try:
                await asyncio.wait_for(self._all_gone.wait(), grace)
            except asyncio.TimeoutError:
                for c in list(self._clients):
                    c.transport.abort()  # type: ignore[union-attr]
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
        ch.receivers = ch.receivers + [c]  # type: ignore[union-attr]

    def _enqueue(self, ch: _Channel, sender: _Client, data: bytes, n: int, lines: list[bytes],
                 ids: list[bytes]) -> None:
        ch.batch.append((sender, data, n, lines, ids))
        if not ch.dirty:
            ch.dirty = True
            self._dirty.append(ch)
            if self._flush_handle is None:
                # after every socket that was readable in this loop iteration: one write per client
                self._flush_handle = self._loop.call_soon(self._flush)  # type: ignore[union-attr]

    def _flush(self) -> None:
        self._flush_handle = None
        dirty, self._dirty = self._dirty, []
        for ch in dirty:
            ch.dirty = False
            batch, ch.batch = ch.batch, []
            everything = total = senders = None
            for c in ch.receivers:
                if c.accept is not None:
                    self._deliver_filtered(c, batch)
                    continue
                if len(batch) == 1:
                    if batch[0][0] is not c:
                        c.deliver(batch[0][1], batch[0][2])
                    continue
                if everything is None:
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
    def _deliver_filtered(c: _Client, batch) -> None:
        accept = c.accept
        lines = [line for sender, _, _, ls, ids in batch if sender is not c
                 for line, cid in zip(ls, ids) if cid in accept]
        if lines:
            c.deliver(b"".join(lines), len(lines))


# ----------------------------------------------------------------------------- command line


def connect_line(host: str, port: int, channel: str = DEFAULT_CHANNEL) -> str:
    """The one line ``ecu-sim bus`` prints: where the hub is and how to connect to it."""
    cfg = json.dumps({"host": host, "port": port, "tcp_tune": True})
    return (f"ecu-sim bus: socketcand hub on {host}:{port} (any channel name is a bus; the project uses "
            f"{channel}); connect with python-can: can.Bus(interface='socketcand', channel='{channel}', "
            f"host='{host}', port={port}, tcp_tune=True), or CAN_INTERFACE=socketcand CAN_CHANNEL={channel} "
            f"CAN_CONFIG='{cfg}', or: python -m can.logger -i socketcand -c {channel} "
            f"--bus-kwargs host={host} port={port} tcp_tune=True")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default=DEFAULT_HOST, help="address to bind (default: 127.0.0.1)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT,
                        help=f"TCP port (default: {DEFAULT_PORT}; 0 = any free port)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow binding an address other than loopback")
    parser.add_argument("--queue-limit", type=int, default=QUEUE_LIMIT,
                        help="bytes queued per client before its frames are dropped")
    parser.add_argument("--stats-json", action="store_true",
                        help=f"also print the stats as one '{STATS_PREFIX}{{...}}' line (on exit and on SIGUSR1)")


def _say(text: str) -> None:
    """Print a line; a closed stdout (the reader is gone) is not an error worth a traceback."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _print_stats_json(hub: Hub) -> None:
    _say(STATS_PREFIX + json.dumps(hub.stats().to_dict()))


async def _serve(args: argparse.Namespace) -> None:
    hub = Hub(args.host, args.port, allow_remote=args.allow_remote, queue_limit=args.queue_limit)
    await hub.start()
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    if args.stats_json:
        loop.add_signal_handler(signal.SIGUSR1, _print_stats_json, hub)
    _say(connect_line(args.host, hub.port))
    try:
        await stop.wait()
    finally:
        await hub.stop()
    _say(hub.stats().format())
    if args.stats_json:
        _print_stats_json(hub)


def run(args: argparse.Namespace) -> int:
    """``ecu-sim bus``: serve until SIGINT/SIGTERM, then print the stats; 2 on a start error."""
    try:
        asyncio.run(_serve(args))
    except HubError as exc:
        print(f"ecu-sim bus: error: {exc}", file=sys.stderr)
        return 2
    return 0


# ----------------------------------------------------------------------------- as a subprocess


def _parent_death_signal():
    """A preexec_fn giving the child SIGTERM when its parent thread dies (Linux), or None.

    Built in the parent, so that the child runs no import between fork and exec.
    """
    if sys.platform != "linux":
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None

    def set_pdeathsig() -> None:  # pragma: no cover - runs in the child
        prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG

    return set_pdeathsig


def _reap(proc: subprocess.Popen, owner: int) -> None:
    if os.getpid() == owner and proc.poll() is None:
        proc.kill()
        proc.wait(5)


class HubProcess:
    """The hub as a real subprocess (``python -m bus.hub --port 0``), for tests and tools.

    ``with HubProcess() as hub: ... hub.port ...``; :meth:`stop` (or leaving the block, or the
    object being collected, or this process exiting) terminates it, and kills it on timeout.
    On Linux, when started from the main thread, the hub also gets SIGTERM if this process
    dies without cleaning up (even by SIGKILL).
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = 0, *, allow_remote: bool = False,
                 queue_limit: int | None = None, ready_timeout: float = 10.0):
        check_host(host, allow_remote)
        self.host = host
        self._argv = [sys.executable, "-m", "bus.hub", "--host", host, "--port", str(port), "--stats-json"]
        if allow_remote:
            self._argv.append("--allow-remote")
        if queue_limit is not None:
            self._argv += ["--queue-limit", str(queue_limit)]
        self._ready_timeout = ready_timeout
        self._proc: subprocess.Popen | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()
        self.port = 0
        self.output: list[str] = []  # every stdout line read so far
        self.final_stats: HubStats | None = None

    def start(self) -> "HubProcess":
        root = str(Path(__file__).resolve().parents[1])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
        self._proc = subprocess.Popen(self._argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      text=True, env=env, cwd=root,
                                      preexec_fn=_parent_death_signal() if self._tie_to_parent() else None)
        self._finalizer = weakref.finalize(self, _reap, self._proc, os.getpid())
        self._pump_thread = threading.Thread(target=self._pump, args=(self._proc.stdout,), daemon=True,
                                             name="hub-stdout")
        self._pump_thread.start()
        try:
            line = self._next_line(self._ready_timeout, lambda s: READY_RE.search(s) is not None)
        except Exception:
            self.stop()
            raise
        self.port = int(READY_RE.search(line).group(2))  # type: ignore[union-attr]
        return self

    @staticmethod
    def _tie_to_parent() -> bool:
        # PR_SET_PDEATHSIG fires when the *thread* that forked dies: only tie to the main thread
        return threading.current_thread() is threading.main_thread()

    def _pump(self, stream) -> None:
        for line in stream:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def _next_line(self, timeout: float, want) -> str:
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"hub process: no expected output within {timeout} s")
            try:
                line = self._lines.get(timeout=remaining)
            except queue.Empty:
                continue
            if line is None:
                self._lines.put(None)
                raise RuntimeError(f"hub process exited (status {self._proc.wait(5)}): "  # type: ignore
                                   + " | ".join(self.output[-3:]))
            self.output.append(line)
            if want(line):
                return line

    @property
    def pid(self) -> int:
        return self._proc.pid if self._proc else 0

    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def bus_kwargs(self, channel: str = DEFAULT_CHANNEL) -> dict[str, Any]:
        """kwargs for ``can.Bus(**kwargs)`` with python-can's stock socketcand client."""
        return {"interface": "socketcand", "channel": channel, "host": self.host, "port": self.port,
                "tcp_tune": True}

    def stats(self, timeout: float = 5.0) -> HubStats:
        """The running hub's counters (asked for with SIGUSR1)."""
        self._proc.send_signal(signal.SIGUSR1)  # type: ignore[union-attr]
        line = self._next_line(timeout, lambda s: s.startswith(STATS_PREFIX))
        return HubStats.from_dict(json.loads(line[len(STATS_PREFIX):]))

    def kill(self) -> None:
        """SIGKILL the hub (no goodbye to its clients beyond the kernel closing the sockets)."""
        if self.alive():
            self._proc.kill()  # type: ignore[union-attr]
            self._proc.wait(5)  # type: ignore[union-attr]

    def stop(self, timeout: float = 5.0) -> HubStats | None:
        """SIGTERM, wait (kill after ``timeout``); returns the final stats if the hub printed them."""
        proc = self._proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                log.warning("hub process %d did not stop in %.1f s: killing it", proc.pid, timeout)
                proc.kill()
                proc.wait(5)
        try:
            while True:
                line = self._next_line(2.0, lambda s: s.startswith(STATS_PREFIX))
                self.final_stats = HubStats.from_dict(json.loads(line[len(STATS_PREFIX):]))
        except (RuntimeError, TimeoutError):
            pass
        self._pump_thread.join(2.0)
        if proc.stdout and not self._pump_thread.is_alive():
            proc.stdout.close()
        self._finalizer.detach()
        return self.final_stats

    def __enter__(self) -> "HubProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bus.hub", description=__doc__.splitlines()[0])
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_arguments(ap)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
