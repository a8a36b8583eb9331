"""The ECU application: the CACC-DIFT controller wrapped in the fail-safe rules of a real ECU.

Pure and deterministic (no I/O, no clock); the ECU process (:mod:`ecu.node`) and the
twin both step it, so a fault has the same effect in both.  The rules (docs/faults.md):

* **Sensors.** A radar frame that did not arrive this step, or arrived with
  ``Valid = 0``, is replaced by dead reckoning from the last valid one (range
  grows by range rate x T per step, range rate held); a missing ego frame by
  the last speed plus T times the last command.  The status flags
  ``RadarHold``/``EgoHold`` say so.  After ``sensor_timeout_s`` without a valid
  frame (or with none ever) the ECU is in FAULT: it stops using the controller
  and ramps its command at ``max_jerk`` to ``-decel``, never below standstill.
* **Bumpless transfer.** The plant reports the acceleration it applied over the
  last step (``PLANT_Ego_i.Accel``).  When that differs from the command this ECU
  sent (its commands were lost or not applied: after a restart, a hang, a
  bus-off, a dropped frame) or the ECU leaves FAULT, the command starts from the
  applied value and moves toward the controller's output by at most
  ``max_jerk * T`` per step, until it meets it (``Transfer`` flag).  In a
  fault-free run the two always agree and the controller's output is sent as is.
* **V2V** frames are the controller's business: alpha and beta follow the
  paper's switching rules (DIFT or FIFT), or a plug-in's command (:mod:`ecu.plugin`).

The control law is CACC-DIFT (:class:`ecu.controller.Controller`, from a
:class:`ControllerParams`) or a plug-in (:class:`ecu.plugin.PluginLaw`, from a
:class:`ecu.plugin.PluginSpec`); these rules wrap either.  A plug-in is also reset when the ECU
enters FAULT (CACC-DIFT keeps its filter states, as it always has).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from bus.protocol import EGO_HOLD, FAULT, RADAR_HOLD, TRANSFER
from ecu.controller import Controller, ControllerParams
from ecu.plugin import V2V, PluginLaw, PluginSpec

_SAME = 0.0005  # half a step of the 0.001 m/s^2 command resolution


@dataclass(frozen=True)
class FailSafeParams:
    sensor_timeout_s: float = 0.5
    decel: float = 2.0  # m/s^2, braking of the FAULT state (positive number)
    max_jerk: float = 2.5  # m/s^3


@dataclass(slots=True)
class EcuOutput:
    u: float  # command sent, m/s^2 (quantised)
    mode: int  # Mode value 0..3, or FAULT
    alpha: int
    beta: int
    e: float  # spacing error, m (0 in FAULT without a range)
    flags: int  # RADAR_HOLD | EGO_HOLD | TRANSFER
    position: float  # own position for the BSM, m


def ramp(current: float, target: float, max_step: float) -> float:
    """``current`` moved toward ``target`` by at most ``max_step``."""
    d = target - current
    return target if abs(d) <= max_step else current + math.copysign(max_step, d)


class EcuLogic:
    """Follower ``vehicle``'s application: sensors in, command, mode and flags out.

    Built from a :class:`ecu.plugin.PluginSpec` it is a :class:`PluginLogic`."""

    def __new__(cls, params: ControllerParams | PluginSpec, *args: Any, **kwargs: Any) -> EcuLogic:
        if cls is EcuLogic and isinstance(params, PluginSpec):
            cls = PluginLogic
        return super().__new__(cls)

    def __init__(self, params: ControllerParams | PluginSpec, failsafe: FailSafeParams, vehicle: int,
                 quantize: Callable[[float], float] = float) -> None:
        #: a plug-in's law (None: CACC-DIFT); it takes the whole V2V frames (``step``'s ``v2v``)
        self.plugin: PluginLaw | None = None
        self.ctrl: Controller | PluginLaw
        if isinstance(params, PluginSpec):
            self.ctrl = self.plugin = PluginLaw(params, vehicle)
        else:
            self.ctrl = Controller(params, vehicle)
        self.vehicle = vehicle
        self.T = params.T
        self.fs = failsafe
        self.q = quantize
        self.timeout_steps = int(round(failsafe.sensor_timeout_s / params.T))
        self.du = failsafe.max_jerk * params.T
        self.radar_last: tuple[float, float] | None = None  # last valid (range, range rate)
        self.radar_age = 0  # steps since it
        self.ego_last: tuple[float, float] | None = None  # last (position, speed)
        self.ego_age = 0
        self.u_sent: float | None = None
        self.transfer = False
        self.fault = False

    def step(self, k: int, radar: tuple[float, float, int] | None, ego: tuple[float, float, float] | None,
             a_pred1: float | None, a_pred2: float | None, v2v: Mapping[int, V2V] | None = None) -> EcuOutput:
        """One step. radar: (range, range rate, valid) received this step, or None;
        ego: (position, speed, applied acceleration of step k-1), or None; a_pred1/2 as for the
        controller; v2v: the delivered frames whole, by hop (only a plug-in reads them)."""
        if (radar is not None and ego is not None and radar[2] and not self.transfer and not self.fault
                and self.u_sent is not None and abs(ego[2] - self.u_sent) <= _SAME):
            # the fault-free case: fresh sensors, the last command applied
            self.radar_last, self.radar_age = (radar[0], radar[1]), 0
            self.ego_last, self.ego_age = (ego[0], ego[1]), 0
            out = self.ctrl.step(radar[0], radar[1], ego[1], a_pred1, a_pred2)
            u = self.q(out.u)
            self.ctrl.applied(u)
            self.u_sent = u
            return EcuOutput(u, int(out.mode), out.alpha, out.beta, out.e, 0, ego[0])
        return self.general_step(k, radar, ego, a_pred1, a_pred2, v2v)

    def general_step(self, k: int, radar: tuple[float, float, int] | None, ego: tuple[float, float, float] | None,
                     a_pred1: float | None, a_pred2: float | None, v2v: Mapping[int, V2V] | None) -> EcuOutput:
        """:meth:`step` by the rules above, whatever came (the fault-free case gives what the fast
        path gives)."""
        T, flags = self.T, 0
        gap: float | None
        rate: float | None
        x: float | None
        v: float | None
        # ---- sensors: fresh, dead-reckoned, or lost
        if radar is not None and radar[2]:
            gap, rate = radar[0], radar[1]
            self.radar_last, self.radar_age = (gap, rate), 0
        else:
            self.radar_age += 1
            gap = rate = None
            if self.radar_last is not None and self.radar_age <= self.timeout_steps:
                g0, rate = self.radar_last
                gap = g0 + rate * T * self.radar_age
                flags |= RADAR_HOLD
        applied = None
        if ego is not None:
            x, v, applied = ego
            self.ego_last, self.ego_age = (x, v), 0
        else:
            self.ego_age += 1
            x = v = None
            if self.ego_last is not None:
                # dead reckoning from its own commands; used for control within the timeout,
                # and after it only to stop the FAULT braking at standstill
                x0, v0 = self.ego_last
                u = self.u_sent or 0.0
                self.ego_last = (x0 + T * v0 + 0.5 * T * T * u, max(0.0, v0 + T * u))
                if self.ego_age <= self.timeout_steps:
                    x, v = self.ego_last
                    flags |= EGO_HOLD
        # what the vehicle actually did over the last step: the plant's word, else our own
        ref = applied if applied is not None else (self.u_sent if self.u_sent is not None else 0.0)
        if self.u_sent is None:
            self.transfer = k > 0  # started (or restarted) in the middle of a run
        elif applied is not None and abs(applied - self.u_sent) > _SAME:
            self.transfer = True  # our last command was not applied
        have_pred1 = a_pred1 is not None
        have_pred2 = a_pred2 is not None
        if gap is None or v is None or rate is None or x is None:  # rate is None only with gap, x only with v
            # FAULT: no usable range or speed; brake comfortably to standstill
            if not self.fault and self.plugin is not None:
                self.plugin.reset()  # the fail-safe has taken over: the law's state is stale
            self.fault = True
            if v is None and self.ego_last is not None:
                x, v = self.ego_last  # the estimate: never brake below standstill
            target = -self.fs.decel
            if v is not None:
                target = max(target, -v / T)
            u = self.q(ramp(ref, target, self.du))
            if v is not None and v + T * u < 0:
                u = self.q(-v / T)
                if v + T * u < 0:  # rounded past standstill: one resolution step back
                    u = self.q(u + 0.001)
            alpha, beta, _ = self.ctrl.select(have_pred1, have_pred2)
            self.ctrl.applied(u)
            self.u_sent = u
            return EcuOutput(u, FAULT, alpha, beta, 0.0, flags, x if x is not None else 0.0)
        if self.fault:
            self.fault = False
            self.transfer = True
        if self.plugin is not None:
            self.plugin.context(k, x, ref, v2v)
        out = self.ctrl.step(gap, rate, v, a_pred1, a_pred2)
        u = out.u
        if self.transfer:
            if abs(u - ref) <= self.du:
                self.transfer = False
            else:
                u = ref + math.copysign(self.du, u - ref)
                flags |= TRANSFER
        u = self.q(u)
        self.ctrl.applied(u)
        self.u_sent = u
        return EcuOutput(u, int(out.mode), out.alpha, out.beta, out.e, flags, x)


class PluginLogic(EcuLogic):
    """The rules around a plug-in: every step by :meth:`EcuLogic.general_step` (CACC-DIFT's fast
    path calls its controller directly), the plug-in given the step's context first."""

    def step(self, k: int, radar: tuple[float, float, int] | None, ego: tuple[float, float, float] | None,
             a_pred1: float | None, a_pred2: float | None, v2v: Mapping[int, V2V] | None = None) -> EcuOutput:
        return self.general_step(k, radar, ego, a_pred1, a_pred2, v2v)
