"""Controller plug-ins: the interface a longitudinal control law implements to run in the ECU.

The ECU's fail-safe rules (:mod:`ecu.logic`: sensor hold, FAULT braking, bumpless transfer)
wrap any control law; only the law is plugged (docs/controllers.md).  A plug-in is a class

* constructed as ``cls(params, vehicle, T)``: its parameters (what its ``Params`` attribute, a
  pydantic model or any callable taking keyword arguments, makes of the scenario's
  ``controller.params``; without one, that mapping read-only), the follower's index i >= 1
  and the control period T in s;
* with ``step(inputs: Inputs) -> Command``, once per step the ECU is not in FAULT;
* with ``reset()``: back to the state it was constructed in; the ECU calls it when it enters
  FAULT (the fail-safe braking has taken over, the law's state is stale);
* optionally with ``applied(u)``: the command actually sent (quantised to the DBC's
  resolution, or ramped by the bumpless transfer, or the FAULT braking), after every step;
* optionally with a static ``headway(params) -> float``: the time headway h (s) of its spacing
  policy, which sets the platoon's initial spacing h v0 + L and the recorded spacing error;
  without one, the scenario's ``controller.h_d``.

The ECU reports a plug-in's :class:`Command` in ``ECU_Status``: ``Mode``, ``Alpha`` and
``Beta`` are the command's ``mode`` and its links; a command without a mode gets the one
of the links that delivered a fresh frame this step (:meth:`PluginLaw.select`), as does
every FAULT step.  Pure and deterministic like :mod:`ecu.controller`: no I/O, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from bus.errors import RunError
from bus.protocol import Mode
from ecu.controller import Output


@dataclass(frozen=True, slots=True)
class V2V:
    """A BSM of predecessor i - hop, delivered for this step (valid CRC, fresh)."""

    accel: float  # the BSM's Accel: the sender's command u_{i-hop}(k-1), m/s^2
    position: float  # the BSM's Position: the sender's front bumper at step k-1, m
    #: s between the sending and this step: in lockstep (and in the twin) T, the BSM of step
    #: k-1; in real time SIM_Sync(k)'s bus stamp minus the frame's
    age: float


NO_FRAMES: Mapping[int, V2V] = {}


@dataclass(frozen=True, slots=True)
class Inputs:
    """What follower i's ECU knows at step k (sensor values held or dead-reckoned by the
    fail-safe rules when a frame is missing, docs/faults.md)."""

    k: int  # step
    gap: float  # radar range to i-1, bumper to bumper, m
    range_rate: float  # v_{i-1} - v_i, m/s
    v: float  # own speed, m/s
    a: float  # own acceleration applied over step k-1 (PLANT_Ego.Accel), m/s^2
    x: float  # own front-bumper position (PLANT_Ego.Position), m
    #: x_{i-1} - x_i - L = gap + vehicle length - L: the distance beyond the standstill
    #: distance L, so that e = d - h v for a constant-time-headway policy (Gong et al. eq. 5)
    d: float
    #: the BSMs delivered this step, by hop (1: from i-1, 2: from i-2); a hop is absent when
    #: no valid, fresh frame came
    v2v: Mapping[int, V2V] = field(default_factory=lambda: NO_FRAMES)


@dataclass(frozen=True, slots=True)
class Command:
    """A plug-in's output: the acceleration command and what ECU_Status reports."""

    u: float  # acceleration command, m/s^2
    e: float = 0.0  # spacing error, m (ECU_Status.SpacingError)
    #: the mode it ran in (its alpha, beta: the links it used); None: the links that delivered
    mode: Mode | None = None


class LongitudinalController(Protocol):
    """A longitudinal control law (see the module docstring for construction and the optional
    ``applied`` and ``headway``)."""

    def step(self, inputs: Inputs) -> Command:
        """One step: the command for the inputs of step k."""
        ...

    def reset(self) -> None:
        """Back to the state of construction."""
        ...


@dataclass(frozen=True)
class PluginSpec:
    """A plug-in as the ECU builds it (made from a scenario by :mod:`ecusim.params`)."""

    name: str  # as the scenario names it (messages)
    make: Callable[[int], LongitudinalController]  # vehicle i -> a new controller
    T: float  # step, s
    offset: float  # vehicle length - L: d = gap + offset


class PluginLaw:
    """A plug-in seen as the fail-safe rules see CACC-DIFT's :class:`ecu.controller.Controller`
    (``step``, ``select``, ``applied``); :meth:`context` gives it the rest of the step's inputs."""

    def __init__(self, spec: PluginSpec, vehicle: int) -> None:
        if vehicle < 1:
            raise ValueError("vehicle must be >= 1 (0 is the leader)")
        self.name = spec.name
        self.vehicle = vehicle
        self.ctrl = spec.make(vehicle)
        self._offset = spec.offset
        self._applied: Callable[[float], Any] | None = getattr(self.ctrl, "applied", None)
        self.k, self.x, self.a = 0, 0.0, 0.0
        self.frames: Mapping[int, V2V] = NO_FRAMES

    def context(self, k: int, x: float, a: float, frames: Mapping[int, V2V] | None) -> None:
        """Step k's own position, applied acceleration and delivered BSMs (None: none)."""
        self.k, self.x, self.a = k, x, a
        self.frames = frames if frames is not None else NO_FRAMES

    def select(self, have_pred1: bool, have_pred2: bool) -> tuple[int, int, Mode]:
        """alpha, beta and the mode of the links that delivered (vehicle 1 has no i-2)."""
        a = 1 if have_pred1 else 0
        b = 1 if (have_pred2 and self.vehicle >= 2) else 0
        return a, b, Mode.from_links(a, b)

    def step(self, gap: float, range_rate: float, v: float, a_pred1: float | None,
             a_pred2: float | None) -> Output:
        """The plug-in's command for this step's context (a_pred1/a_pred2: the accelerations
        of the delivered frames, as CACC-DIFT takes them)."""
        frames = self.frames
        cmd = self.ctrl.step(Inputs(self.k, gap, range_rate, v, self.a, self.x, gap + self._offset, frames))
        if not isinstance(cmd, Command):
            raise RunError(f"controller {self.name}: step() returned {type(cmd).__name__}, not a Command")
        u, e, mode = float(cmd.u), float(cmd.e), cmd.mode
        if not (math.isfinite(u) and math.isfinite(e)):
            raise RunError(f"controller {self.name}: vehicle {self.vehicle} step {self.k}: "
                           f"non-finite command u = {u}, e = {e}")
        if mode is None:
            mode = self.select(a_pred1 is not None, a_pred2 is not None)[2]
        elif not isinstance(mode, Mode):
            raise RunError(f"controller {self.name}: Command.mode {mode!r} is not a Mode or None")
        return Output(u, mode, mode.alpha, mode.beta, e)

    def applied(self, u: float) -> None:
        if self._applied is not None:
            self._applied(u)

    def reset(self) -> None:
        self.ctrl.reset()
