"""The CACC of Ploeg et al., "Design and experimental evaluation of cooperative adaptive cruise
control", ITSC 2011: one-vehicle look-ahead, as Plexe's PLOEG controller; a plug-in
(:mod:`ecu.plugin`), built in as ``controller: {type: ploeg}``.

The controller state is the desired acceleration u_i, with dynamics

    h u'_i = -u_i + k_p e_i + k_d e'_i + u_{i-1}

where e_i = x_{i-1} - x_i - L - h v_i is the spacing error of the constant-time-headway
policy (here from the radar: e_i = d - h v_i, :attr:`ecu.plugin.Inputs.d`, as CACC-DIFT's eq. 5
with Ploeg's h), e'_i = v_{i-1} - v_i - h a_i its derivative (radar range rate, and a_i the
acceleration the plant applied over the last step, PLANT_Ego.Accel) and u_{i-1} the
predecessor's command received in its BSM (Accel).  Discretised by forward Euler at T, as
Plexe does (MSCFModel_CC::_ploeg):

    u_i(k) = u_i(k-1) + (T/h) (-u_i(k-1) + k_p e_i(k) + k_d e'_i(k) + u_{i-1}(k-1))

so u_i(k) = (1 - T/h) u_i(k-1) + ...: the filter's pole 1 - T/h lies in (0, 1) only for
T < h, which the constructor requires.  u_i(k-1) is the command the ECU actually sent
(:meth:`Ploeg.applied`: quantised, or ramped by the fail-safe's bumpless transfer), so the
state never winds up away from what the vehicle was told.

**Missing frame** (the project's choice, not the paper's, whose analysis assumes the link):
without a fresh BSM from i-1 this step, u_{i-1} is taken as 0, i.e. the law degrades to its
feedback part (status ACC); with it the status is CACC2 (alpha = 1, beta = 0).  Plexe instead
holds the last value it received for as long as none comes.  Until the first BSM Plexe sends
0; here step 0 (no BSM yet) is the degraded law, which at zero spacing and speed error is
also 0.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from bus.protocol import Mode
from ecu.plugin import Command, Inputs


class PloegParams(BaseModel):
    """Ploeg's gains and headway; defaults as Plexe's (kp = 0.2, kd = 0.7, h = 0.5 s)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    kp: float = Field(0.2, gt=0.0, le=10.0)  # 1/s^2; the feedback s^2 + kd s + kp needs kp, kd > 0
    kd: float = Field(0.7, gt=0.0, le=10.0)  # 1/s
    h: float = Field(0.5, ge=0.1, le=5.0)  # time headway, s (the scenario's range for h_d)


class Ploeg:
    """Ploeg et al. (2011) for follower ``vehicle``; see the module docstring."""

    Params = PloegParams

    def __init__(self, params: PloegParams, vehicle: int, T: float) -> None:
        if not 0.0 < T < params.h:
            raise ValueError(f"h = {params.h:g} s must be longer than the step T = {T:g} s "
                             f"(forward Euler: the pole 1 - T/h must lie in (0, 1))")
        self.p = params
        self.vehicle = vehicle
        self.T = T
        self._k = T / params.h
        self.u = 0.0  # u_i(k-1), m/s^2

    @staticmethod
    def headway(params: PloegParams) -> float:
        return params.h

    def step(self, x: Inputs) -> Command:
        p = self.p
        e = x.d - p.h * x.v  # e_i = x_{i-1} - x_i - L - h v_i
        de = x.range_rate - p.h * x.a  # e'_i = v_{i-1} - v_i - h a_i
        pred = x.v2v.get(1)
        u_pred = pred.accel if pred is not None else 0.0  # missing: the feedback part alone
        self.u += self._k * (-self.u + p.kp * e + p.kd * de + u_pred)
        return Command(self.u, e, Mode.CACC2 if pred is not None else Mode.ACC)

    def applied(self, u: float) -> None:
        self.u = u

    def reset(self) -> None:
        self.u = 0.0
