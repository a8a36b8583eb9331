"""Test-local controller plug-ins (ecu.plugin), loaded by tests/test_controller_plugins.py as
``plugin_probe:Probe`` and ``plugin_probe:DiftPlugin`` (this folder is on sys.path under pytest,
and on the PYTHONPATH of the `ecu-sim up` it starts)."""

from __future__ import annotations

import dataclasses

from ecu.controller import Controller, ControllerParams
from ecu.plugin import Command, Inputs


@dataclasses.dataclass(frozen=True)
class ProbeParams:
    w: float = 1.45  # rad/s
    h: float = 1.0  # s
    k2: float = 0.02  # gain on the i-2 distance from the BSM's position, 1/s^2


class Probe:
    """A linear law that reads every input, so that `up` and the twin must agree on each: the
    ACC law of Gong et al. (exact eq. 16 with alpha = beta = 0), half the BSM accelerations of
    i-1 and i-2, and a small term on the distance to i-2 from its BSM position and the own one,
    (x_{i-2} - x_i) - 2 (L + h v), with L = 5 m and the BSM's age extrapolating x_{i-2}."""

    Params = ProbeParams

    def __init__(self, params: ProbeParams, vehicle: int, T: float) -> None:
        self.p, self.vehicle, self.T = params, vehicle, T
        self.resets = 0
        self.sent: list[float] = []

    def step(self, x: Inputs) -> Command:
        w, h = self.p.w, self.p.h
        e = x.d - h * x.v
        u = (w * w * e + w * x.range_rate) / (1.0 + w * h)
        for hop in (1, 2):
            frame = x.v2v.get(hop)
            if frame is not None:
                u += 0.5 * frame.accel
        two = x.v2v.get(2)
        if two is not None:
            u += self.p.k2 * ((two.position + two.age * x.v) - x.x - 2.0 * (5.0 + h * x.v))
        return Command(u, e)  # no mode: the ECU reports the links that delivered

    def applied(self, u: float) -> None:
        self.sent.append(u)

    def reset(self) -> None:
        self.resets += 1


class DiftPlugin:
    """CACC-DIFT (ecu.controller) behind the plug-in interface: in a fault-free run it must give
    exactly the built-in controller's results (the plug-in path adds nothing of its own)."""

    Params = ControllerParams  # its keyword arguments (defaults: Table 1, h_d = 1 s, L = 5 m)

    def __init__(self, params: ControllerParams, vehicle: int, T: float) -> None:
        self.c = Controller(dataclasses.replace(params, T=T), vehicle)

    def step(self, x: Inputs) -> Command:
        one, two = x.v2v.get(1), x.v2v.get(2)
        out = self.c.step(x.gap, x.range_rate, x.v, None if one is None else one.accel,
                          None if two is None else two.accel)
        return Command(out.u, out.e, out.mode)

    def applied(self, u: float) -> None:
        self.c.applied(u)

    def reset(self) -> None:
        self.c = Controller(self.c.p, self.c.vehicle)
