"""Nodes of a run that connect from outside: devices under test (docs/device-under-test.md).

``external: [ecu3]`` (or ``ecu-sim up --external ecu3``) leaves a node to the user: the supervisor
starts everything else, prints what the outside node needs (:func:`announcement`), waits until
as many clients as there are outside nodes have opened the run's channel from processes that
are not the run's own (:func:`is_outside`), then starts the plant.  In lockstep the plant closes a
step without an outside node's answers once ``answer_timeout_s`` has passed (the command monitor
takes over, as for any missing command), and the built-in channel decides its step by then too.

What a node reads and sends is taken from the cores the built-in nodes run (:class:`ecu.node.EcuCore`,
:class:`bus.channel.ChannelCore`), so the printed contract is the one the run keeps.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from bus.channel import ChannelCore
from bus.codec import Codec
from bus.peercred import owning_pid, socket_inode
from ecu.node import EcuCore
from ecusim import params
from ecusim.scenario import Scenario


@dataclass(frozen=True)
class Contract:
    """The frames an outside node takes and the frames it must answer with, by DBC name."""

    node: str
    reads: tuple[str, ...]
    sends: tuple[str, ...]
    #: which received frame its answers follow
    trigger: str


def contract(sc: Scenario, codec: Codec, node: str) -> Contract:
    """What ``node`` (``ecu<i>`` or ``channel``) reads and sends in this scenario."""
    name = {m.frame_id: m.name for m in codec.db.messages}
    if node == "channel":
        ch = ChannelCore(codec, params.channel(sc), sc.platoon.followers, secoc=params.security(sc))
        forwards = [name[i] for j, rx in enumerate(ch.rx_ids)
                    for i in ((rx, ch.sec_rx_ids[j]) if ch.sec_rx_ids else (rx,))]
        return Contract(node, tuple(name[i] for i in ch.listen),
                        (*forwards, "CHAN_Done"),
                        "the BSM that completes a step (all followers' and the leader's), else half a period "
                        "after SIM_Sync")
    ecu = EcuCore(codec, params.controller_params(sc), int(node[3:]), secoc=params.security(sc))
    return Contract(node, tuple(name[i] for i in ecu.listen), ecu.sends, "SIM_Sync")


def vehicles(sc: Scenario) -> list[int]:
    """The followers whose ECU is outside."""
    return [int(n[3:]) for n in sc.external.nodes if n != "channel"]


def announcement(sc: Scenario, codec: Codec, host: str, port: int, channel: str) -> list[str]:
    """What the supervisor prints for the user of each outside node, before it waits for them."""
    ext = sc.external
    mode = sc.timing.mode
    dbc = _shown(sc.dbc)
    msg = codec.message
    lines = []
    for node in ext.nodes:
        c = contract(sc, codec, node)
        lines.append(f"device under test {node}: connect to socketcand {host}:{port} channel {channel} ({mode})")
        lines.append(f"  DBC {dbc}")
        lines.append("  reads  " + ", ".join(f"{n} 0x{msg(n).frame_id:03X}" for n in c.reads))
        lines.append(f"  sends  {', '.join(f'{n} 0x{msg(n).frame_id:03X}' for n in c.sends)} after {c.trigger}")
        if sc.security.enabled and node != "channel":
            source = "security.key_file" if sc.security.key_file else "security.keys" if sc.security.keys else \
                "derived from the seed (bus/secoc.py derive_keys)"
            lines.append(f"  authentication: SecOC {sc.security.profile} (bus/secoc.py), the key of {node}: {source}")
    if mode == "lockstep":
        lines.append(f"  lockstep: answer within {ext.answer_timeout_s:g} s of wall time, else the step closes "
                     f"without you (the plant's command monitor takes over); docs/device-under-test.md")
    else:
        lines.append(f"  real time: a step every {1000 * sc.dt / sc.timing.speedup:g} ms, answers due before the "
                     f"next SIM_Sync; docs/device-under-test.md")
    lines.append(f"waiting up to {ext.connect_timeout_s:g} s for {len(ext.nodes)} outside node(s) to open {channel}")
    return lines


def is_outside(peer: tuple[str, int], hub: tuple[str, int], own: Iterable[int]) -> tuple[bool | None, str]:
    """Whether the client at ``peer`` (connected to the hub at ``hub``) is not one of the run's own
    processes ``own`` (None: it has gone already), and how to name it: its address and, when this
    machine can tell, the process that holds it."""
    where = f"{peer[0]}:{peer[1]}"
    inode = socket_inode(peer, hub)
    if inode is None:
        return None, where
    if owning_pid(inode, own) is not None:
        return False, where
    pid = owning_pid(inode, (int(p) for p in os.listdir("/proc") if p.isdigit()))
    if pid is None:
        return True, where
    try:
        comm = Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        comm = "?"
    return True, f"{where}, pid {pid} ({comm})"


def connected(peer: tuple[str, int], hub: tuple[str, int]) -> bool:
    """Whether the client at ``peer`` is still connected to the hub at ``hub`` (a process holds its socket)."""
    return socket_inode(peer, hub) is not None


def _shown(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)
