"""Throughput and latency of the socketcand hub, beside python-can's in-process virtual bus.

    .venv/bin/python benchmarks/hub_throughput.py [--reps 5] [--procs 12] [--ticks 600] [--quick]

Runs a hub subprocess (bus.hub_process.HubProcess) on 127.0.0.1 and client processes (fork) that open
the bus through bus.factory.open_bus, and prints medians over --reps repetitions of:

  (a) fan-out: 1 sender process blasting N frames -> 12 receiver processes: delivered frames/s
      and p50/p99 latency (under saturation, so this latency is mostly queueing);
  (b) lockstep: 12 processes each send 7 frames per tick (bus.send each), then wait for the 77
      frames of the other 11 for that tick; the next tick starts at once: ticks/s, the CPU it
      costs, and the same pattern on python-can's `virtual` bus (12 threads in one process);
      also with HubBus.send_many (the 7 frames in one write);
  (c) the same 12 processes paced at a 10 Hz tick: per-frame p50/p99 latency (send -> recv)
      and the time until a tick is complete; also 2 processes, 1 frame each per tick (the hub's
      own latency, without 12 processes competing for 2 cores);
  (d) the rate the hub accepts from 1, 2 and 4 blasting senders (raw sockets writing
      pre-encoded `< send >` lines, so the client is not the limit; one rawmode receiver), and
      from 2 python-can senders (HubBus.send per frame).

Targets (issue 3, 2-core machine): (b) >= 300 ticks/s, (c) p99 < 5 ms, (d) >= 80,000 frames/s.
Latency uses CLOCK_MONOTONIC, which every process on the machine shares. Every process is
joined with a deadline and killed if it is still there.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import socket
import statistics
import struct
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from bus.factory import open_bus  # noqa: E402
from bus.hub_process import HubProcess  # noqa: E402
from ecusim.scenario import BusConfig  # noqa: E402

CTX = mp.get_context("fork")
WAIT = 20.0  # s: the longest any worker waits for anything
PAYLOAD = struct.Struct("<II")  # (tick or sequence number, send time in us mod 2**32)


def _us() -> int:
    return (time.monotonic_ns() // 1000) & 0xFFFFFFFF


def _pct(values: list[float], p: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, int(round(p / 100 * (len(values) - 1))))]


def _hub_bus(port: int) -> can.BusABC:
    return open_bus(BusConfig(options={"port": port}), timeout=10)


def _proc_cpu(pid: int) -> float:
    """user+system CPU seconds of a running process (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ----------------------------------------------------------------------------- workers


def lockstep_worker(idx, nproc, per_tick, ticks, period, batch, make_bus, ready, go, results):
    """Send per_tick frames per tick, wait for per_tick*(nproc-1) of the others; report times/latencies."""
    try:
        bus = make_bus()
    except Exception as exc:  # report instead of leaving the orchestrator waiting
        results.put((idx, "error", repr(exc)))
        return
    try:
        ids = [0x100 + idx * 8 + k for k in range(per_tick)]
        expected = per_tick * (nproc - 1)
        counts: dict[int, int] = defaultdict(int)
        frame_lat: list[int] = []
        tick_lat: list[float] = []
        ready.put(idx)
        if not go.wait(WAIT):
            results.put((idx, "error", "no go"))
            return
        t0 = time.monotonic()
        unpack, pack, Message = PAYLOAD.unpack_from, PAYLOAD.pack, can.Message
        for t in range(ticks):
            if period:
                delay = t0 + t * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            start = time.monotonic()
            if batch:
                stamp = _us()
                bus.send_many([Message(arbitration_id=cid, is_extended_id=False, data=pack(t, stamp)) for cid in ids])
            else:
                for cid in ids:
                    bus.send(Message(arbitration_id=cid, is_extended_id=False, data=pack(t, _us())))
            while counts[t] < expected:
                m = bus.recv(WAIT)
                if m is None:
                    results.put((idx, "error", f"tick {t}: timed out with {counts[t]}/{expected}"))
                    return
                tk, sent = unpack(m.data)
                counts[tk] += 1
                if period:
                    frame_lat.append((_us() - sent) & 0xFFFFFFFF)
            del counts[t]
            if period:
                tick_lat.append(time.monotonic() - start)
        results.put((idx, "ok", (t0, time.monotonic(), frame_lat, tick_lat)))
    finally:
        bus.shutdown()


def fanout_receiver(idx, n, port, ready, results):
    bus = _hub_bus(port)
    try:
        ready.put(idx)
        lat, got = [], 0
        unpack = PAYLOAD.unpack_from
        deadline = time.monotonic() + WAIT
        while got < n and time.monotonic() < deadline:
            m = bus.recv(1.0)
            if m is not None:
                got += 1
                lat.append((_us() - unpack(m.data)[1]) & 0xFFFFFFFF)
        results.put((idx, got, time.monotonic(), lat))
    finally:
        bus.shutdown()


def fanout_sender(n, port, go, results):
    bus = _hub_bus(port)
    try:
        go.wait(WAIT)
        t0 = time.monotonic()
        for i in range(n):
            bus.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=PAYLOAD.pack(i, _us())))
        results.put(("sender", t0, time.monotonic()))
    finally:
        bus.shutdown()


def _raw_open(port: int, rawmode: bool) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    s.recv(64)  # < hi >
    s.sendall(b"< open vcan0 >")
    s.recv(64)  # < ok >
    if rawmode:
        s.sendall(b"< rawmode >")
        s.recv(64)  # < ok >
        s.sendall(b"< echo >")  # ready at once
    return s


def raw_blaster(idx, port, seconds, go, results):
    """Open (no rawmode: send only) and write pre-encoded sends in 1000-line chunks."""
    s = _raw_open(port, rawmode=False)
    chunk = b"".join(b"< send %03X 8 %s >" % (0x200 + idx, b" ".join(b"%02X" % ((i + k) & 0xFF) for k in range(8)))
                     for i in range(1000))
    go.wait(WAIT)
    end, sent = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        s.sendall(chunk)
        sent += 1000
    s.close()
    results.put(("blaster", idx, sent))


def bus_blaster(idx, port, seconds, go, results):
    bus = _hub_bus(port)
    go.wait(WAIT)
    end, sent = time.monotonic() + seconds, 0
    msg = can.Message(arbitration_id=0x300 + idx, is_extended_id=False, data=bytes(range(8)))
    while time.monotonic() < end:
        for _ in range(100):
            bus.send(msg)
        sent += 100
    bus.shutdown()
    results.put(("blaster", idx, sent))


def raw_counter(port, stop, results):
    """A rawmode receiver that only counts frames, until told to stop."""
    s = _raw_open(port, rawmode=True)
    results.put(("counter-peer", "{}:{}".format(*s.getsockname())))
    s.settimeout(0.2)
    got = 0
    while not stop.is_set():
        try:
            data = s.recv(1 << 16)
        except TimeoutError:
            continue
        if not data:
            break
        got += data.count(b"frame")
    s.close()
    results.put(("counter", got))


# ----------------------------------------------------------------------------- orchestration


class Procs:
    """Start processes; join them with a deadline; kill whatever is left, always."""

    def __init__(self):
        self.procs: list[mp.Process] = []

    def start(self, target, *args) -> mp.Process:
        p = CTX.Process(target=target, args=args, daemon=True)
        p.start()
        self.procs.append(p)
        return p

    def join(self, timeout: float = WAIT) -> None:
        deadline = time.monotonic() + timeout
        for p in self.procs:
            p.join(max(0.0, deadline - time.monotonic()))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            if p.is_alive():
                p.kill()
            p.join(5)


def _collect(q, n: int, what: str) -> list:
    out, deadline = [], time.monotonic() + WAIT + 10
    while len(out) < n:
        out.append(q.get(timeout=max(0.1, deadline - time.monotonic())))
    errors = [r for r in out if isinstance(r, tuple) and len(r) == 3 and r[1] == "error"]
    if errors:
        raise RuntimeError(f"{what}: {errors[0]}")
    return out


def run_lockstep(make_bus, nproc: int, ticks: int, *, per_tick: int = 7, period: float = 0.0,
                 batch: bool = False, threads: bool = False, hub_pid: int = 0):
    """One run: (ticks/s, frame latencies us, tick latencies s, client CPU s, hub CPU s)."""
    t0, hub0 = os.times(), _proc_cpu(hub_pid) if hub_pid else 0.0
    if threads:
        ready, results, go = queue.Queue(), queue.Queue(), threading.Event()
        workers = [threading.Thread(target=lockstep_worker, daemon=True,
                                    args=(i, nproc, per_tick, ticks, period, batch, make_bus(i), ready, go, results))
                   for i in range(nproc)]
        for w in workers:
            w.start()
        _collect(ready, nproc, "ready")
        go.set()
        res = _collect(results, nproc, "lockstep")
        for w in workers:
            w.join(WAIT)
        t1 = os.times()
        client_cpu = (t1.user + t1.system) - (t0.user + t0.system)
    else:
        ready, results, go = CTX.Queue(), CTX.Queue(), CTX.Event()
        with Procs() as procs:
            for i in range(nproc):
                procs.start(lockstep_worker, i, nproc, per_tick, ticks, period, batch, make_bus(i), ready, go, results)
            _collect(ready, nproc, "ready")
            go.set()
            res = _collect(results, nproc, "lockstep")
            procs.join()
        t1 = os.times()
        client_cpu = (t1.children_user + t1.children_system) - (t0.children_user + t0.children_system)
    hub_cpu = _proc_cpu(hub_pid) - hub0 if hub_pid else 0.0
    starts, ends = [r[2][0] for r in res], [r[2][1] for r in res]
    frame_lat = [x for r in res for x in r[2][2]]
    tick_lat = [x for r in res for x in r[2][3]]
    return ticks / (max(ends) - min(starts)), frame_lat, tick_lat, client_cpu, hub_cpu


def hub_buses(port: int):
    """make_bus for run_lockstep: each worker opens its own bus in its own process."""
    return lambda i: (lambda: _hub_bus(port))


def virtual_buses(run_id: str):
    """make_bus for run_lockstep(threads=True): python-can's in-process virtual bus."""
    def per_worker(i):
        bus = can.Bus(interface="virtual", channel=run_id, receive_own_messages=False)
        return lambda: bus
    return per_worker


def bench_fanout(port: int, n: int, receivers: int):
    ready, results, go = CTX.Queue(), CTX.Queue(), CTX.Event()
    with Procs() as procs:
        for i in range(receivers):
            procs.start(fanout_receiver, i, n, port, ready, results)
        procs.start(fanout_sender, n, port, go, results)
        _collect(ready, receivers, "ready")
        go.set()
        res = _collect(results, receivers + 1, "fanout")
        procs.join()
    sender = next(r for r in res if r[0] == "sender")
    recv = [r for r in res if r[0] != "sender"]
    got = sum(r[1] for r in recv)
    span = max(r[2] for r in recv) - sender[1]
    return got / span, got, n * receivers, n / (sender[2] - sender[1]), [x for r in recv for x in r[3]]


def bench_blast(hub: HubProcess, senders: int, seconds: float, kind: str):
    results, go, stop = CTX.Queue(), CTX.Event(), CTX.Event()
    target = raw_blaster if kind == "raw" else bus_blaster
    with Procs() as procs:
        procs.start(raw_counter, hub.port, stop, results)
        peer = _collect(results, 1, "counter")[0][1]
        for i in range(senders):
            procs.start(target, i, hub.port, seconds, go, results)
        time.sleep(0.3)
        go.set()
        time.sleep(0.3)  # warm up
        s0, t0 = hub.stats(), time.monotonic()
        time.sleep(seconds - 0.6)
        s1, t1 = hub.stats(), time.monotonic()
        _collect(results, senders, "blast")
        time.sleep(0.3)
        stop.set()
        _collect(results, 1, "counter")
        procs.join()
    frames = s1.channels["vcan0"].frames - s0.channels["vcan0"].frames
    dropped = [p.dropped for p in s1.peers if p.peer == peer]
    return frames / (t1 - t0), dropped[0] if dropped else -1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--procs", type=int, default=12)
    ap.add_argument("--ticks", type=int, default=600, help="lockstep ticks per repetition")
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and shorter runs")
    args = ap.parse_args()
    reps, ticks, n_fan, paced_ticks, secs = args.reps, args.ticks, 20000, 50, 2.5
    if args.quick:
        reps, ticks, n_fan, paced_ticks, secs = 2, 300, 5000, 20, 1.5
    med, P = statistics.median, args.procs
    print(f"hub throughput benchmark: {P} processes, {reps} repetitions, {os.cpu_count()} CPUs, "
          f"python-can {can.__version__}, python {sys.version.split()[0]}")

    with HubProcess(queue_limit=8 << 20) as hub:
        # (a) fan-out
        runs = [bench_fanout(hub.port, n_fan, P) for _ in range(reps)]
        lat = [x for r in runs for x in r[4]]
        print(f"(a) fan-out 1 -> {P}: {med(r[0] for r in runs):,.0f} frames/s delivered in total "
              f"(sender {med(r[3] for r in runs):,.0f} frames/s; {sum(r[1] for r in runs)}/"
              f"{sum(r[2] for r in runs)} received); latency under saturation p50 "
              f"{_pct(lat, 50) / 1000:.1f} ms, p99 {_pct(lat, 99) / 1000:.1f} ms")

        # (b) lockstep: hub (send, send_many) and virtual
        run_lockstep(hub_buses(hub.port), P, ticks // 4)  # warm-up, not counted
        single = [run_lockstep(hub_buses(hub.port), P, ticks, hub_pid=hub.pid) for _ in range(reps)]
        batched = [run_lockstep(hub_buses(hub.port), P, ticks, batch=True, hub_pid=hub.pid) for _ in range(reps)]
        vticks = max(100, ticks // 3)
        virt = [run_lockstep(virtual_buses(f"bench-{i}"), P, vticks, threads=True) for i in range(max(2, reps // 2))]
        tps = [r[0] for r in single]
        print(f"(b) lockstep {P} x 7 frames/tick: hub {med(tps):.0f} ticks/s (min {min(tps):.0f}, max "
              f"{max(tps):.0f}; {med(tps) * P * 7:,.0f} frames/s in, x{P - 1} out); with send_many "
              f"{med(r[0] for r in batched):.0f} ticks/s; python-can virtual (threads) "
              f"{med(r[0] for r in virt):.0f} ticks/s; target >= 300")
        print(f"    CPU per tick (incl. start-up): hub clients {med(r[3] for r in single) / ticks * 1000:.2f} ms + "
              f"hub {med(r[4] for r in single) / ticks * 1000:.2f} ms; "
              f"virtual {med(r[3] for r in virt) / vticks * 1000:.2f} ms")

        # (c) 10 Hz paced
        for label, kw in ((f"{P} x 7 frames, send", dict(nproc=P)),
                          (f"{P} x 7 frames, send_many", dict(nproc=P, batch=True)),
                          ("2 x 1 frame", dict(nproc=2, per_tick=1))):
            paced = [run_lockstep(hub_buses(hub.port), ticks=paced_ticks, period=0.1, **kw)
                     for _ in range(max(1, reps // 2))]
            flat = [x for r in paced for x in r[1]]
            tlat = [x for r in paced for x in r[2]]
            print(f"(c) 10 Hz tick, {label}: frame latency p50 {_pct(flat, 50) / 1000:.2f} ms, p99 "
                  f"{_pct(flat, 99) / 1000:.2f} ms (n={len(flat)}); tick complete p50 {_pct(tlat, 50) * 1000:.2f} ms, "
                  f"p99 {_pct(tlat, 99) * 1000:.2f} ms; target p99 < 5 ms")

        # (d) accepted rate
        for senders, kind in ((1, "raw"), (2, "raw"), (4, "raw"), (2, "python-can")):
            rs = [bench_blast(hub, senders, secs, kind) for _ in range(max(1, reps // 2))]
            print(f"(d) {senders} {kind} sender(s) blasting, 1 receiver: hub accepts {med(r[0] for r in rs):,.0f} "
                  f"frames/s ({sum(r[1] for r in rs)} dropped for the receiver); target >= 80,000")
        stats = hub.stop()
    if stats is not None:
        print(f"hub totals: {stats.channels['vcan0'].frames:,} frames in, {stats.dropped:,} dropped, "
              f"{stats.malformed} malformed, {stats.clients_total} clients")


if __name__ == "__main__":
    main()
