"""Who owns the other end of a loopback TCP connection, and how much it has not read yet.

On Linux both sockets of a loopback connection live in this kernel, so the hub can look up the
*client's* socket: the one whose local address:port is the hub's peer and whose remote is the
hub's own address:port. Its row gives the owner's uid (the hub's closed-by-default rule) and its
receive queue, the bytes the hub wrote that the client has not read yet (the hub's trigger for
sending frames to a newly opened stock client: its ``< ok >`` has been consumed).

:func:`peer_socket` asks the kernel with one NETLINK_SOCK_DIAG request for exactly that socket
(O(1), ~20 us); where netlink is not available it scans ``/proc/net/tcp`` / ``tcp6`` (the same
columns: ``local_address rem_address ... tx_queue:rx_queue ... uid``).
"""

from __future__ import annotations

import ipaddress
import os
import socket
import struct
from collections.abc import Iterable

__all__ = ["PeerSocket", "owning_pid", "peer_socket", "socket_inode"]

NETLINK_SOCK_DIAG = 4
SOCK_DIAG_BY_FAMILY = 20
NLMSG_ERROR = 2
NLM_F_REQUEST = 1
_NLMSGHDR = struct.Struct("=IHHII")
_REQ = struct.Struct("=BBBBI")  # inet_diag_req_v2 head: family, protocol, ext, pad, states
_PORTS = struct.Struct("!HH")
_TAIL = struct.Struct("=III")  # interface, cookie[2]
_MSG_TAIL = struct.Struct("=IIIII")  # expires, rqueue, wqueue, uid, inode (after the 48-byte sockid)
_NOCOOKIE = 0xFFFFFFFF
_ALL_STATES = 0xFFFFFFFF

#: (uid, rqueue): the owner of the client's socket and the bytes waiting in its receive queue
PeerSocket = tuple[int, int]

_netlink_ok = True


def _family(addr: str) -> int:
    return socket.AF_INET6 if ":" in addr else socket.AF_INET


def _diag(peer: tuple[str, int], local: tuple[str, int]) -> PeerSocket | None:
    fam = _family(peer[0])

    def packed(a: str) -> bytes:
        return socket.inet_pton(fam, a).ljust(16, b"\0")

    sockid = (_PORTS.pack(peer[1], local[1]) + packed(peer[0]) + packed(local[0])
              + _TAIL.pack(0, _NOCOOKIE, _NOCOOKIE))
    req = _REQ.pack(fam, socket.IPPROTO_TCP, 0, 0, _ALL_STATES) + sockid
    with socket.socket(socket.AF_NETLINK, socket.SOCK_DGRAM, NETLINK_SOCK_DIAG) as nl:
        nl.settimeout(1.0)
        nl.sendto(_NLMSGHDR.pack(_NLMSGHDR.size + len(req), SOCK_DIAG_BY_FAMILY, NLM_F_REQUEST, 1, 0) + req,
                  (0, 0))
        data = nl.recv(8192)
    _, kind, _, _, _ = _NLMSGHDR.unpack_from(data)
    if kind == NLMSG_ERROR or len(data) < _NLMSGHDR.size + 4 + 48 + _MSG_TAIL.size:
        return None  # no such socket (ENOENT): it is gone already
    _, rqueue, _, uid, _ = _MSG_TAIL.unpack_from(data, _NLMSGHDR.size + 4 + 48)
    return uid, rqueue


def _proc_addr(addr: str, port: int) -> str:
    """``127.0.0.1``, 80 -> ``0100007F:0050`` (the kernel prints each 32-bit word in host order)."""
    raw = ipaddress.ip_address(addr).packed
    words = [raw[i:i + 4] for i in range(0, len(raw), 4)]
    return "".join(f"{int.from_bytes(w, 'little'):08X}" for w in words) + f":{port:04X}"


def _proc_row(addr: tuple[str, int], remote: tuple[str, int]) -> list[str] | None:
    """The ``/proc/net/tcp`` (``tcp6``) row of the socket at ``addr`` connected to ``remote``."""
    path = "/proc/net/tcp6" if _family(addr[0]) == socket.AF_INET6 else "/proc/net/tcp"
    want_local, want_remote = _proc_addr(*addr), _proc_addr(*remote)
    try:
        with open(path, encoding="ascii") as f:
            next(f, None)
            for line in f:
                cols = line.split()
                if len(cols) > 9 and cols[1] == want_local and cols[2] == want_remote:
                    return cols
    except OSError:
        return None
    return None


def _proc(peer: tuple[str, int], local: tuple[str, int]) -> PeerSocket | None:
    cols = _proc_row(peer, local)
    return None if cols is None else (int(cols[7]), int(cols[4].split(":")[1], 16))


def peer_socket(peer: tuple[str, int], local: tuple[str, int]) -> PeerSocket | None:
    """(uid, unread bytes) of the socket at ``peer`` connected to ``local`` (both addresses as
    strings, as ``getpeername``/``getsockname`` give them), or None if there is no such socket."""
    global _netlink_ok
    if _netlink_ok:
        try:
            return _diag(peer, local)
        except OSError:
            _netlink_ok = False  # no sock_diag in this kernel (or not allowed): the /proc tables
    return _proc(peer, local)


def socket_inode(addr: tuple[str, int], remote: tuple[str, int]) -> int | None:
    """The inode of the TCP socket at ``addr`` connected to ``remote`` (from ``/proc/net/tcp`` /
    ``tcp6``), or None if there is none (or it is closed): with :func:`owning_pid`, which process
    made a connection."""
    cols = _proc_row(addr, remote)
    return None if cols is None else int(cols[9]) or None  # 0: closed, no process holds it (TIME_WAIT)


def owning_pid(inode: int, pids: Iterable[int]) -> int | None:
    """Which of ``pids`` holds socket ``inode`` open (its ``/proc/PID/fd`` links), or None."""
    want = f"socket:[{inode}]"
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                if os.readlink(f"/proc/{pid}/fd/{fd}") == want:
                    return pid
            except OSError:
                continue
    return None
