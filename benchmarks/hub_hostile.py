"""The hub under hostile input (issue 11): figures for what tests/test_hub_hostile.py bounds.

    .venv/bin/python benchmarks/hub_hostile.py [--reps 3]

Each repetition runs a fresh hub subprocess (bus.hub_process.HubProcess) and prints medians of:

  (a) hub RSS before and after an echo flood (2 M `< echo >` from a client that never reads);
  (b) hub RSS before and after 1 M distinct extended IDs, and the time of the stats dump after it;
  (c) a stock python-can pair exchanging 1,400 frames (700/s) while a raw client floods as fast as
      it can: frames lost, p99 latency, and the frames the flooder got in;
  (d) a new stock listener's first frame, sent right after its open returns: latency (7 opens).

Every loop is bounded in count and time; every child process is joined with a deadline.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from test_hub_hostile import measure_first_frame, measure_flood_fairness, rss_kb  # noqa: E402

from bus.hub_process import HubProcess  # noqa: E402


def _open(port: int, rcvbuf: int | None = None) -> socket.socket:
    s = socket.socket()
    if rcvbuf:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.connect(("127.0.0.1", port))
    s.settimeout(5)
    s.recv(16)
    s.sendall(b"< open vcan0 >")
    s.recv(16)
    return s


def echo_flood() -> tuple[float, float]:
    with HubProcess() as hub:
        base = rss_kb(hub.pid)
        s = _open(hub.port, rcvbuf=4096)
        s.settimeout(0.5)
        chunk, deadline = b"< echo >" * 10_000, time.monotonic() + 8
        try:
            for _ in range(200):
                if time.monotonic() > deadline:
                    break
                s.sendall(chunk)
        except OSError:
            pass
        time.sleep(0.3)
        after = rss_kb(hub.pid)
        s.close()
    return base / 1024, after / 1024


def id_flood() -> tuple[float, float, float]:
    with HubProcess() as hub:
        base = rss_kb(hub.pid)
        s = _open(hub.port)
        for start in range(0, 1_000_000, 20_000):
            s.sendall(b"".join(b"< send %08X 1 1 >" % i for i in range(start, start + 20_000)))
        s.sendall(b"< echo >")
        s.settimeout(30)
        s.recv(16)
        t0 = time.monotonic()
        hub.stats(timeout=30)
        dump = time.monotonic() - t0
        after = rss_kb(hub.pid)
        s.close()
    return base / 1024, after / 1024, dump


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    med = statistics.median
    echo = [echo_flood() for _ in range(args.reps)]
    print(f"(a) echo flood: hub RSS {med(e[0] for e in echo):.1f} MB -> {med(e[1] for e in echo):.1f} MB")
    ids = [id_flood() for _ in range(args.reps)]
    print(f"(b) 1 M distinct extended IDs: hub RSS {med(i[0] for i in ids):.1f} MB -> {med(i[1] for i in ids):.1f} MB,"
          f" stats dump {med(i[2] for i in ids) * 1e3:.0f} ms")
    fair = []
    for _ in range(args.reps):
        with HubProcess() as hub:
            fair.append(measure_flood_fairness(hub.port))
    print(f"(c) flood vs a stock pair (1,400 frames): lost {[f[0] for f in fair]}, p99 latency "
          f"{med(f[1] for f in fair) * 1e3:.1f} ms (runs: {', '.join(f'{f[1] * 1e3:.0f}' for f in fair)} ms), "
          f"flooder sent {med(f[2] for f in fair):,.0f} frames in 2.5 s")
    first = []
    for _ in range(args.reps):
        with HubProcess() as hub:
            first += measure_first_frame(hub.port)
    print(f"(d) a new stock listener's first frame: median {med(first) * 1e3:.2f} ms, "
          f"max {max(first) * 1e3:.2f} ms over {len(first)} opens")


if __name__ == "__main__":
    main()
