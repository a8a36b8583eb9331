#!/usr/bin/env python3
"""Print the frames of follower i's ECU as Markdown tables, read from the DBC with cantools.

docs/device-under-test.md's frame tables are this script's output (tests/test_example_python_ecu.py
checks that they still are)::

    python examples/python_ecu/frame_table.py --vehicle 3 [--dbc dbc/platoon.dbc]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import cantools

DEFAULT_DBC = Path(__file__).resolve().parents[2] / "dbc" / "platoon.dbc"


def attribute(message: Any, name: str) -> Any:
    """A message's DBC attribute (an ENUM as its choice name), else None."""
    dbc = message.dbc
    attr = None if dbc is None else dbc.attributes.get(name)
    if attr is None:
        return None
    value = attr.value
    if attr.definition.type_name == "ENUM" and isinstance(value, int):
        return attr.definition.choices[value]
    return value


def signal_text(sig: Any) -> str:
    kind = "signed" if sig.is_signed else "unsigned"
    bits = f"bit {sig.start}" if sig.length == 1 else f"bits {sig.start}..{sig.start + sig.length - 1}"
    text = f"`{sig.name}` {bits} {kind}" + (" big-endian" if sig.byte_order == "big_endian" else "")
    if sig.scale != 1 or sig.offset != 0:
        text += f" x {sig.scale:g}" + (f" + {sig.offset:g}" if sig.offset else "")
    if sig.unit:
        text += f" {sig.unit}"
    if sig.choices:
        text += " (" + ", ".join(f"{int(v)} {n}" for v, n in sorted(sig.choices.items())) + ")"
    return text


def table(db: Any, names: list[str]) -> list[str]:
    rows = ["| message | ID | bytes | E2E DataID | signals (little-endian unless marked; physical = raw x scale) |",
            "|---|---|---|---|---|"]
    for name in names:
        m = db.get_message_by_name(name)
        e2e = attribute(m, "E2EDataID") if attribute(m, "E2EProfile") == "P02" else None
        sigs = sorted(m.signals, key=lambda s: s.start)
        rows.append(f"| `{name}` | 0x{m.frame_id:03X} | {m.length} | {'-' if e2e is None else f'0x{e2e:02X}'} | "
                    + "; ".join(signal_text(s) for s in sigs) + " |")
    return rows


def frame_tables(db: Any, i: int) -> str:
    reads = ["SIM_Sync", f"PLANT_Radar_{i}", f"PLANT_Ego_{i}"] + [f"V2V_Rx_{i - h}_{i}" for h in (1, 2) if i - h >= 0]
    sends = [f"V2V_BSM_{i}", f"ECU_AccelCmd_{i}", f"ECU_Status_{i}"]
    lines = [f"ECU {i} reads:", "", *table(db, reads), "", f"ECU {i} sends, in this order, on every SIM_Sync:", "",
             *table(db, sends)]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicle", type=int, default=3)
    p.add_argument("--dbc", type=Path, default=DEFAULT_DBC)
    args = p.parse_args()
    print(frame_tables(cantools.database.load_file(str(args.dbc)), args.vehicle), end="")


if __name__ == "__main__":
    main()
