"""Hostile input never takes over or ends a run: the hub part (issue 11, items 1, 5 and 8).

Every test runs a real hub process (HubProcess) and talks to it over real sockets, from this
process or from forked children (one of them switched to user ``nobody``); every loop is bounded
in count and time. The figures these tests bound are printed by ``benchmarks/hub_hostile.py``.
"""

from __future__ import annotations

import encodings.idna  # noqa: F401  (loaded before a child drops to nobody, who cannot read it)
import multiprocessing as mp
import os
import socket
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import can
import pytest
from conftest import Raw, peer
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus.factory import open_bus, quiet_stock_client
from bus.hub import MAX_IDS, MAX_PENDING, Hub
from bus.hub_process import HubProcess
from bus.hub_protocol import MAX_LINE, STATE_HI, STATE_OPEN, STATE_RAW, Send, parse_command, parse_send
from ecusim.scenario import BusConfig

ROOT = Path(__file__).resolve().parents[1]
CTX = mp.get_context("fork")
WAIT = 10.0
NOBODY = 65534
quiet_stock_client()  # the stock client's per-read "Got incomplete message" warning


def stamp(i: int) -> bytes:
    """8 bytes: a 16-bit sequence number and the send time (CLOCK_MONOTONIC, shared by every
    process, in us, 48 bits)."""
    return struct.pack("<H", i & 0xFFFF) + (time.monotonic_ns() // 1000 & (1 << 48) - 1).to_bytes(6, "little")


def unstamp(data: bytes) -> tuple[int, float]:
    """(sequence number, seconds since it was stamped)."""
    now = time.monotonic_ns() // 1000 & (1 << 48) - 1
    return struct.unpack_from("<H", data)[0], ((now - int.from_bytes(data[2:8], "little")) % (1 << 48)) / 1e6


# ---------------------------------------------------------------------------- helpers


@pytest.fixture
def hub():
    with HubProcess() as h:
        yield h


def node_bus(port: int, channel: str = "vcan0") -> can.BusABC:
    return open_bus(BusConfig(channel=channel, options={"port": port}), timeout=5)


def stock_bus(port: int, channel: str = "vcan0") -> can.BusABC:
    return can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port, tcp_tune=True)


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def frames_of(data: bytes) -> list[bytes]:
    return [t.strip() + b" >" for t in data.split(b">") if t.strip().startswith(b"< frame")]


# ---------------------------------------------------------------------------- the grammar (pure)

_TOKENS = st.sampled_from([b"<", b">", b"send", b"open", b"rawmode", b"rawfilter", b"echo", b"123", b"7FF",
                           b"800", b"1ABCDEF0", b"20000000", b"8", b"2", b"0", b"9", b"-1", b"1", b"12", b"123",
                           b"zz", b"vcan0", b"\xff", b"", b"<<", b"\x00"])


@settings(max_examples=400, deadline=None)
@given(st.lists(st.one_of(_TOKENS, st.binary(max_size=12)), max_size=14),
       st.sampled_from([STATE_HI, STATE_OPEN, STATE_RAW]))
def test_the_grammar_never_raises_and_only_accepts_what_it_should(words, state):
    parts = b" ".join(words).split()
    cmd = parse_command(parts, state)
    if isinstance(cmd, Send):
        assert state != STATE_HI
        assert len(parts) == 4 + cmd.dlc and len(cmd.data) == 2 * cmd.dlc
        assert all(1 <= len(p) <= 2 for p in parts[4:])  # each byte one token of 1-2 hex digits
        assert bytes.fromhex(cmd.data.decode()) == bytes(int(p, 16) for p in parts[4:])


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x1FFFFFFF), st.booleans(), st.binary(max_size=8), st.booleans())
def test_every_frame_a_client_can_write_parses_to_itself(can_id, ext, data, short_digits):
    ext = ext or can_id > 0x7FF
    cid = b"%08X" % can_id if ext else b"%03X" % can_id
    digits = [(b"%x" if short_digits else b"%02X") % b for b in data]  # the stock client writes "%x"
    assert parse_send([b"<", b"send", cid, b"%d" % len(data), *digits]) == (cid, len(data), data.hex().upper().encode())


def test_send_bytes_must_be_one_token_each_matching_the_dlc():
    assert parse_send(b"< send 123 2 12 34".split()) == (b"123", 2, b"1234")
    assert parse_send(b"< send 123 2 1 2".split()) == (b"123", 2, b"0102")
    for bad in (b"< send 123 2 123 4", b"< send 123 2 1 234", b"< send 123 2 1234", b"< send 123 3 12 34",
                b"< send 123 1 12 34", b"< send 123 2 12 3g"):
        assert parse_send(bad.split()) is None, bad


# ---------------------------------------------------------------------------- parser over a real hub

_PIECES = st.sampled_from([b"< send 123 2 11 22 >", b"< send 123 2 123 4 >", b"< open fuzz >", b"< open vcan0 >",
                           b"< rawmode >", b"< rawfilter 123 >", b"< rawfilter >", b"< echo >", b"<", b">", b" ",
                           b"< send 1ABCDEF0 8 1 2 3 4 5 6 7 8 >", b"< send 20000000 0 >", b"x" * 250,
                           b"< rawfilter " + b"123 " * 100, b"\xff\x00", b"< frame 123 1.0 11 >"])


@pytest.fixture(scope="module")
def fuzz_hub():
    with HubProcess() as h:
        tx, rx = node_bus(h.port, "pair"), node_bus(h.port, "pair")
        yield h, tx, rx
        tx.shutdown()
        rx.shutdown()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(stream=st.lists(st.one_of(_PIECES, st.binary(max_size=64)), max_size=40))
def test_no_byte_stream_crashes_the_hub_or_changes_what_others_receive(fuzz_hub, stream):
    hub, tx, rx = fuzz_hub
    raw = Raw(hub.port)
    try:
        raw.sock.sendall(b"".join(stream))
        raw.drain(0.02)
    except OSError:
        pass  # kicked or closed: fine
    finally:
        raw.close()
    seq = int(time.monotonic_ns() & 0xFFFF)
    tx.send(can.Message(arbitration_id=0x321, is_extended_id=False, data=struct.pack("<H", seq)))
    got = rx.recv(5.0)
    assert got is not None and got.arbitration_id == 0x321 and bytes(got.data) == struct.pack("<H", seq)
    assert rx.recv(0.0) is None  # nothing else: the fuzz client never reaches channel "pair"
    assert hub.alive()


# ---------------------------------------------------------------------------- a closed hub


def _as_nobody_try(port: int, out, host: str = "127.0.0.1") -> None:
    """Child process: become ``nobody``, connect, try to send frames; report what came back."""
    os.setgroups([])
    os.setgid(NOBODY)
    os.setuid(NOBODY)
    got = b""
    try:
        s = socket.create_connection((host, port), timeout=3)
        try:
            s.sendall(b"< open vcan0 >< rawmode >< send 123 1 66 >< send 124 1 66 >")
        except OSError:
            pass
        s.settimeout(2)
        while True:
            chunk = s.recv(4096)
            if not chunk:
                break
            got += chunk
    except OSError as exc:
        got += f"[{type(exc).__name__}]".encode()
    try:
        if host == "127.0.0.1":
            stock_bus(port).shutdown()
            got += b"[stock opened]"
    except Exception as exc:  # noqa: BLE001 - any failure is the point
        got += f"[stock failed: {type(exc).__name__}]".encode()
    out.put((os.getuid(), got))


def _run_as_nobody(port: int, host: str = "127.0.0.1") -> tuple[int, bytes]:
    """:func:`_as_nobody_try` in a forked child: (its uid, what it got back)."""
    out = CTX.Queue()
    p = CTX.Process(target=_as_nobody_try, args=(port, out, host), daemon=True)
    p.start()
    try:
        return out.get(timeout=WAIT)
    finally:
        p.join(5)
        if p.is_alive():
            p.kill()


@pytest.mark.skipif(os.geteuid() != 0, reason="switching a test process to user nobody needs root")
def test_a_client_of_another_user_is_refused_and_reaches_nothing(hub):
    listener = Raw(hub.port).open()
    uid, got = _run_as_nobody(hub.port)
    assert uid == NOBODY
    assert b"< hi >" not in got and b"[stock opened]" not in got, got
    assert listener.drain(0.3) == b""  # nothing of what it sent reached the bus
    stats = hub.stats()
    assert stats.refused == 2 and stats.channels["vcan0"].frames == 0
    # the same user's stock client works unchanged
    a, b = stock_bus(hub.port), stock_bus(hub.port)
    try:
        a.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"\x01\x0f"))
        m = b.recv(WAIT)
        assert m is not None and m.arbitration_id == 0x42 and bytes(m.data) == b"\x01\x0f"
    finally:
        a.shutdown()
        b.shutdown()


def _non_loopback_address() -> str | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))
            addr = s.getsockname()[0]
        except OSError:
            return None
    return None if addr.startswith("127.") else addr


def test_allow_remote_takes_an_allow_list_warns_and_prints_a_reachable_address():
    addr = _non_loopback_address()
    proc = subprocess.Popen([sys.executable, "-m", "bus.hub_cli", "--host", "0.0.0.0", "--port", "0",
                             "--allow-remote", f"{addr or '192.0.2.0'}/24,10.1.2.3", "--stats-json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stdout is not None and proc.stderr is not None
        first = proc.stdout.readline()
        assert "0.0.0.0" not in first, first
        port = int(first.split("socketcand hub on ")[1].split()[0].rsplit(":", 1)[1])
        warning = proc.stderr.readline()
        assert "no authentication" in warning and "10.1.2.3" in warning
        if addr is None:
            pytest.skip("no non-loopback address on this machine to connect from")
        assert f"socketcand hub on {addr}:{port}" in first
        inside = Raw(port, addr, source=addr)  # in the allow-list: served
        inside.expect(b"< hi >")
        inside.close()
    finally:
        proc.terminate()
        proc.wait(10)
    proc = subprocess.run([sys.executable, "-m", "bus.hub_cli", "--host", "0.0.0.0", "--port", "0",
                           "--allow-remote", "not-an-address"], capture_output=True, text=True, timeout=20, cwd=ROOT)
    assert proc.returncode == 2 and "not-an-address" in proc.stderr


@pytest.mark.skipif(os.geteuid() != 0, reason="switching a test process to user nobody needs root")
def test_another_user_on_this_machine_is_refused_on_its_own_address_in_the_allow_list():
    """--allow-remote opens the hub to other hosts, not to other users of this one: a client
    whose socket is in this kernel's tables is held to the hub's user, whatever its address."""
    addr = _non_loopback_address()
    if addr is None:
        pytest.skip("no non-loopback address on this machine to connect from")
    with HubProcess("0.0.0.0", allow_remote=f"{addr}/24") as hub:
        listener = Raw(hub.port).open()
        uid, got = _run_as_nobody(hub.port, addr)
        assert uid == NOBODY and b"< hi >" not in got, got
        assert listener.drain(0.3) == b""
        assert hub.stats().refused == 1
        mine = Raw(hub.port, addr, source=addr)  # the hub's own user on the same address is served
        mine.expect(b"< hi >")
        mine.close()


def test_another_host_is_admitted_only_from_the_allow_list():
    """The admission rule for a peer that is not on this machine (its socket is in no table of
    this kernel): served only from the allow-list. (A second host would need a network
    namespace; the rule is checked on the hub's own decision.)"""
    hub = Hub("0.0.0.0", allow_remote="10.0.0.0/8")
    local = ("192.0.2.2", 29536)
    assert hub._admit(SimpleNamespace(peer_addr=("10.1.2.3", 40000), local_addr=local, local=False)) is None
    why = hub._admit(SimpleNamespace(peer_addr=("203.0.113.5", 40000), local_addr=local, local=False))
    assert why == "address not in the allow-list (--allow-remote)"


# ---------------------------------------------------------------------------- bounded hub


def test_echo_before_open_is_ignored_and_counted(hub):
    raw = Raw(hub.port)
    raw.expect(b"< hi >")
    raw.sock.sendall(b"< echo >")
    assert raw.drain(0.3) == b""
    assert peer(hub.stats(), raw.peer).malformed == 1
    raw.sock.sendall(b"< open vcan0 >< echo >")
    assert raw.drain(0.3) == b"< ok >< echo >"


def test_an_echo_flood_that_never_reads_is_bounded(hub):
    # 2 M echoes (16 MB of requests, 16 MB of answers) from a client that never reads: the
    # answers count against its 1 MiB queue. Before the fix the hub grew from 54 to 347 MB.
    base = rss_kb(hub.pid)
    raw = Raw(hub.port, rcvbuf=4096).open(rawmode=False)
    chunk = b"< echo >" * 10_000
    raw.sock.settimeout(0.5)
    sent, deadline = 0, time.monotonic() + 8
    try:
        while sent < 200 and time.monotonic() < deadline:
            raw.sock.sendall(chunk)
            sent += 1
    except (TimeoutError, OSError):
        pass  # the hub stopped reading it (its queue is full): fine
    time.sleep(0.3)
    grown = (rss_kb(hub.pid) - base) / 1024
    stats = hub.stats()
    raw.close()
    assert stats.echo_dropped > 0
    assert grown < 20, f"hub RSS grew {grown:.1f} MB under an echo flood"


def test_a_million_distinct_extended_ids_are_bounded(hub):
    base = rss_kb(hub.pid)
    raw = Raw(hub.port).open(rawmode=False)
    n = 1_000_000
    for start in range(0, n, 20_000):
        raw.sock.sendall(b"".join(b"< send %08X 1 1 >" % i for i in range(start, start + 20_000)))
    raw.sock.sendall(b"< echo >")
    raw.sock.settimeout(30)
    raw.expect(b"< echo >")  # every send before it has been read
    t0 = time.monotonic()
    stats = hub.stats(timeout=10)
    dump_s = time.monotonic() - t0
    grown = (rss_kb(hub.pid) - base) / 1024
    raw.close()
    ch = stats.channels["vcan0"]
    assert ch.frames == n and len(ch.ids) == MAX_IDS + 1 and ch.ids["other"].frames == n - MAX_IDS
    assert ch.ids_other == n - MAX_IDS
    assert grown < 30, f"hub RSS grew {grown:.1f} MB for 1 M distinct IDs (was 165 MB)"
    assert dump_s < 2.0, f"the stats dump took {dump_s:.2f} s (was ~9 s)"


def test_a_silent_socket_is_closed_but_a_silent_listener_is_not():
    with HubProcess(extra_args=["--handshake-timeout", "0.5", "--idle-timeout", "0.8"]) as hub:
        silent = Raw(hub.port)  # connects, never opens
        opened = Raw(hub.port).open(rawmode=False)  # opens, then says nothing
        listener = Raw(hub.port).open()  # rawmode, only listens
        t0 = time.monotonic()
        assert silent.closed_within(3.0)
        assert 0.4 < time.monotonic() - t0 < 2.0
        assert opened.closed_within(3.0)
        time.sleep(1.0)
        sender = Raw(hub.port).open()
        sender.sock.sendall(b"< send 123 1 11 >")
        assert frames_of(listener.drain(0.5))[0].startswith(b"< frame 123 ")
        assert not listener.eof
        assert hub.stats().timed_out == 2


def _idle_sockets(port: int, n: int, ready, done) -> None:
    """Child process: open ``n`` connections that never say anything, hold them until ``done``."""
    idle = []
    for _ in range(n):
        s = socket.socket()
        s.setblocking(False)
        try:
            s.connect(("127.0.0.1", port))
        except BlockingIOError:
            pass
        idle.append(s)
    ready.set()
    done.wait(30)


def test_a_thousand_idle_sockets_do_not_lock_out_a_node(hub):
    ready, done = CTX.Event(), CTX.Event()
    holder = CTX.Process(target=_idle_sockets, args=(hub.port, 1100, ready, done), daemon=True)
    holder.start()
    try:
        assert ready.wait(WAIT)
        deadline = time.monotonic() + 10
        while hub.stats().clients_total < 1100 and time.monotonic() < deadline:
            time.sleep(0.2)  # until the hub has accepted every one of them
        t0 = time.monotonic()
        a, b = stock_bus(hub.port), stock_bus(hub.port)
        open_s = time.monotonic() - t0
        try:
            for i in range(20):
                a.send(can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=bytes([i])))
            got = [b.recv(WAIT) for _ in range(20)]
            assert [m.arbitration_id for m in got if m is not None] == [0x100 + i for i in range(20)]
        finally:
            a.shutdown()
            b.shutdown()
        stats = hub.stats()
        assert stats.evicted >= 1100 - MAX_PENDING - 10
        assert open_s < 3.0
    finally:
        done.set()
        holder.join(10)
        if holder.is_alive():
            holder.kill()


def test_a_rawfilter_of_200_ids_works(hub):
    rx = Raw(hub.port).open()
    ids = [0x1000000 + 7 * i for i in range(200)]
    line = b"< rawfilter " + b" ".join(b"%08X" % i for i in ids) + b" >"
    assert len(line) > 200 * 9
    rx.sock.sendall(line)
    rx.sock.sendall(b"< echo >")
    rx.expect(b"< echo >")
    tx = Raw(hub.port).open()
    tx.sock.sendall(b"".join(b"< send %08X 1 1 >" % i for i in (ids[0], ids[0] + 1, ids[199], ids[100])))
    got = frames_of(rx.drain(0.5))
    assert [f.split()[2] for f in got] == [b"%08X" % ids[0], b"%08X" % ids[199], b"%08X" % ids[100]]
    assert hub.stats().malformed == 0


def test_ambiguous_send_bytes_are_refused(hub):
    rx = Raw(hub.port).open()
    tx = Raw(hub.port).open()
    tx.sock.sendall(b"< send 123 2 123 4 >< send 123 2 1 234 >< send 123 2 12 34 >")
    got = frames_of(rx.drain(0.5))
    assert len(got) == 1 and got[0].split()[4] == b"1234"
    assert peer(hub.stats(), tx.peer).malformed == 2


def test_interleaved_bad_lines_disconnect(hub):
    rx = Raw(hub.port).open()
    tx = Raw(hub.port).open()
    block = b"< bogus >" * 99 + b"< send 123 1 11 >"
    tx.sock.sendall(block * 3)
    assert tx.closed_within(2.0)
    stats = hub.stats()
    assert peer(stats, tx.peer).kicked and peer(stats, tx.peer).malformed == 100
    assert len(frames_of(rx.drain(0.3))) == 1  # the one good line before the 100th bad one


def test_bad_lines_leak_away_with_time(hub):
    # the bucket holds 100 and leaks one a second: 99 in a burst, 2 s later two more: still served
    tx = Raw(hub.port).open()
    tx.sock.sendall(b"< bogus >" * 99)
    time.sleep(2.1)
    tx.sock.sendall(b"< bogus >< bogus >< echo >")
    assert tx.drain(0.3) == b"< echo >" and not tx.eof
    assert peer(hub.stats(), tx.peer).malformed == 101


# ---------------------------------------------------------------------------- fairness and the open race


def _flooder(port: int, seconds: float, out) -> None:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.recv(64)
    s.sendall(b"< open vcan0 >")
    s.recv(64)
    chunk = b"".join(b"< send 7%02X 8 %s >" % (i % 64, b"11 22 33 44 55 66 77 88") for i in range(2000))
    s.settimeout(0.2)
    sent, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            s.sendall(chunk)
            sent += 2000
        except TimeoutError:
            pass  # paused by the hub: fine, keep trying until the time is up
    s.close()
    out.put(sent)


def _pair_sender(port: int, n: int, seconds: float, go) -> None:
    bus = stock_bus(port)
    go.wait(WAIT)
    t0 = time.monotonic()
    for i in range(n):
        delay = t0 + i * seconds / n - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        bus.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=stamp(i)))
    time.sleep(0.5)
    bus.shutdown()


def measure_flood_fairness(port: int, n: int = 1400, seconds: float = 2.0) -> tuple[int, float, int]:
    """(pair frames lost, p99 latency s, flooder frames sent): a stock pair during a flood."""
    rx = stock_bus(port)
    go = CTX.Event()
    out = CTX.Queue()
    sender = CTX.Process(target=_pair_sender, args=(port, n, seconds, go), daemon=True)
    flood = CTX.Process(target=_flooder, args=(port, seconds + 0.5, out), daemon=True)
    try:
        sender.start()
        time.sleep(0.3)
        flood.start()
        time.sleep(0.3)
        go.set()
        lat, seen = [], set()
        deadline = time.monotonic() + seconds + 8
        while len(seen) < n and time.monotonic() < deadline:
            m = rx.recv(0.5)
            if m is not None and m.arbitration_id == 0x10:
                i, age = unstamp(bytes(m.data))
                seen.add(i)
                lat.append(age)
        flooded = out.get(timeout=WAIT)
    finally:
        rx.shutdown()
        for p in (sender, flood):
            p.join(5)
            if p.is_alive():
                p.kill()
    lat.sort()
    return n - len(seen), lat[int(0.99 * (len(lat) - 1))] if lat else float("inf"), flooded


def test_a_flooding_client_cannot_make_a_well_behaved_pair_lose_frames(hub):
    # A raw client blasting as fast as it can for ~2.5 s while a stock python-can pair exchanges
    # 1,400 frames (700/s). The flooder is heavy (> 50,000 frames/s) and is not read while the
    # stock receiver lags (> 64 KiB queued), so the receiver's backlog is at most that plus the
    # kernel's buffers (SO_SNDBUF 64 KiB = 128 KiB, and the receiver's window ~64-128 KiB):
    # ~300 KiB of 41-byte lines ~ 7,500 frames, which the stock client (~40,000-80,000 frames/s
    # here) reads in < 200 ms; measured p99 30-75 ms. Before: 250 of 1,400 lost, 1.2 s latency.
    lost, p99, flooded = measure_flood_fairness(hub.port)
    stats = hub.stats()
    assert flooded > 100_000  # it did flood
    assert lost == 0, f"{lost} frames lost"
    assert p99 < 0.25, f"p99 latency {p99 * 1e3:.0f} ms"
    assert stats.throttled > 0
    # drops only for the pair's sender, a stock client that never reads (it lags for ever)
    assert all(p.dropped == 0 for p in stats.peers if p.frames_in == 0), stats.peers


def measure_first_frame(port: int, runs: int = 7) -> list[float]:
    """Seconds from a new stock listener's open returning to its first frame (sent at once)."""
    tx = node_bus(port)
    out = []
    try:
        for i in range(runs):
            rx = stock_bus(port)
            t_open = time.monotonic()
            tx.send(can.Message(arbitration_id=0x77, is_extended_id=False, data=stamp(i)))
            m = rx.recv(2.0)
            t_recv = time.monotonic()
            rx.shutdown()
            assert m is not None and unstamp(bytes(m.data))[0] == i
            out.append(t_recv - t_open)
    finally:
        tx.shutdown()
    return out


def test_a_listening_stock_client_gets_its_first_frame_at_once(hub):
    # Before: 250 ms (the hold for the stock client's open race); now the hub sees it read its
    # < ok > (its receive queue is empty) within a poll of 0.5 ms.
    lat = measure_first_frame(hub.port)
    assert statistics.median(lat) < 0.010, [f"{x * 1e3:.1f} ms" for x in lat]
    assert max(lat) < 0.050, [f"{x * 1e3:.1f} ms" for x in lat]


def test_a_listener_sees_frames_sent_during_its_open_only_after_its_ok(hub):
    # The race itself: frames flowing while a stock client opens must never arrive with its
    # < ok > (the stock client would raise "Expected '< ok >'").
    tx = Raw(hub.port).open()
    for _ in range(20):
        tx.sock.sendall(b"< send 123 1 11 >" * 50)
        rx = stock_bus(hub.port)
        rx.shutdown()
    assert hub.stats().malformed == 0


def test_max_line_is_still_enforced_for_other_commands(hub):
    raw = Raw(hub.port).open()
    raw.sock.sendall(b"< send 123 1 " + b"1" * (MAX_LINE + 10) + b" >")
    raw.sock.sendall(b"< echo >")
    assert raw.drain(0.3) == b"< echo >"
    assert peer(hub.stats(), raw.peer).malformed == 1
