"""The live display of ``ecu-sim up``: step, simulated time, real-time factor, bus load and each
vehicle's mode, drawn with rich on stderr."""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text

from bus.protocol import FAULT, MODE_NAMES, Mode
from ecusim.scenario import Scenario


class Display:
    """Live progress with rich: step, simulated time, real-time factor, each vehicle's mode."""

    COLORS = {Mode.CACC1: "green", Mode.CACC2: "cyan", Mode.CACC3: "yellow", Mode.ACC: "red"}

    def __init__(self, sc: Scenario, bitrate: int) -> None:
        self.sc = sc
        self.bitrate = bitrate
        self.load: float | None = None
        self.frames = 0
        self._last: dict[str, Any] = {}
        self.console = Console(stderr=True)
        self.live = Live(self._render({}), console=self.console, refresh_per_second=8, transient=False)

    def _render(self, p: dict[str, Any]) -> Table:
        t = Table.grid(padding=(0, 2))
        step, steps = p.get("step", 0), p.get("steps", 0)
        wall = p.get("wall", 0.0)
        rtf = (p.get("t", 0.0) / wall) if wall else 0.0
        load = "bus load   -" if self.load is None else f"bus load {self.load:5.1f} %"
        t.add_row(Text(f"{self.sc.name}", style="bold"),
                  f"step {step}/{steps}", f"t = {p.get('t', 0.0):7.1f} s", f"{rtf:6.1f}x real time",
                  f"{self.frames} frames", Text(load, style="red" if (self.load or 0) > 80 else ""))
        modes = Text("modes ")
        for i, m in enumerate(p.get("modes", []), start=1):
            if m in (0, 1, 2, 3):
                mode = Mode(m)
                modes.append(f"{i}:{mode.name} ", style=self.COLORS[mode])
            else:
                name = MODE_NAMES.get(m, "?")
                modes.append(f"{i}:{name} ", style="bold magenta" if m == FAULT else "white")
        t.add_row(modes)
        return t

    def start(self) -> None:
        self.live.start()

    def update(self, p: dict) -> None:
        self._last = p
        self.live.update(self._render(p))

    def bus(self, b: dict) -> None:
        """The recorder's count: bus load over simulated time (the traffic of step 0..k at 100 ms)."""
        self.frames = b["frames"]
        sim = (b["step"] + 1) * self.sc.dt
        self.load = 100.0 * b["bits"] / (sim * self.bitrate) if sim > 0 else None
        self.live.update(self._render(self._last))

    def stop(self) -> None:
        self.live.stop()
