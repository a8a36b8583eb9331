"""The CACC-DIFT controller of Gong et al. (2019), section III, as a pure object.

One :class:`Controller` per follower.  Each step it takes what the ECU knows
(radar gap and range rate to vehicle i-1, its own speed, and the accelerations
received over V2V from i-1 and i-2, or ``None`` when not received) and returns
the acceleration command and the mode it used.  No I/O, no clock: the ECU
process, the in-process twin, the tests and the analysis all run this code.

Notation follows the paper: ``w`` is the PD cut-off frequency w_K (eq. 13),
``h_d`` the desired time headway (eq. 4), ``L`` the standstill distance,
``alpha``/``beta`` the V2V indicators for predecessors i-1 and i-2 (eqs. 14-15).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from bus.protocol import Mode

Policy = Literal["dift", "fift"]
Discretisation = Literal["exact", "literal"]


#: Table 1 of the paper: cut-off frequency w_K per mode (h_d = 1 s for all).
TABLE1_W = {Mode.CACC1: 0.8, Mode.CACC2: 0.8, Mode.CACC3: 0.9, Mode.ACC: 1.45}


@dataclass(frozen=True)
class ControllerParams:
    """Parameters shared by every follower (homogeneous platoon)."""

    w: dict[Mode, float] = field(default_factory=lambda: dict(TABLE1_W))
    h_d: float = 1.0  # desired time headway, s (eq. 4)
    L: float = 5.0  # standstill distance between positions, m (eq. 4)
    T: float = 0.1  # step, s
    vehicle_length: float = 5.0  # radar measures the bumper gap = x_{i-1} - x_i - length
    policy: Policy = "dift"
    discretisation: Discretisation = "exact"

    def __post_init__(self) -> None:
        if set(self.w) != set(Mode):
            raise ValueError(f"w must give a value for every mode, got {sorted(m.name for m in self.w)}")
        for name in ("h_d", "T"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if any(not v > 0 for v in self.w.values()):
            raise ValueError("every w must be > 0")
        if self.policy not in ("dift", "fift"):
            raise ValueError(f"policy must be 'dift' or 'fift', not {self.policy!r}")
        if self.discretisation not in ("exact", "literal"):
            raise ValueError(f"discretisation must be 'exact' or 'literal', not {self.discretisation!r}")


@dataclass(frozen=True, slots=True)
class Output:
    u: float  # acceleration command, m/s^2
    mode: Mode
    alpha: int
    beta: int
    e: float  # spacing error used, m (eq. 5)


class Controller:
    """CACC-DIFT (or the FIFT baseline) for follower ``vehicle`` (1-based).

    Vehicle 1 has only the leader ahead, so beta is always 0 and it switches
    between CACC2 and ACC (section V.A).
    """

    def __init__(self, params: ControllerParams, vehicle: int) -> None:
        if vehicle < 1:
            raise ValueError("vehicle must be >= 1 (0 is the leader)")
        self.p = params
        self.vehicle = vehicle
        self._w = tuple(params.w[m] for m in Mode)  # indexed by mode value (Enum hashing is slow)
        self._k_ff = params.T / params.h_d
        self._e_offset = params.vehicle_length - params.L
        self._exact = params.discretisation == "exact"
        self.u_ff1 = 0.0  # feedforward filter state for i-1 (eq. 20)
        self.u_ff2 = 0.0  # feedforward filter state for i-2 (eq. 21)
        self.u_prev = 0.0  # u_i(k-1), used by the literal eq. (19)

    def select(self, have_pred1: bool, have_pred2: bool) -> tuple[int, int, Mode]:
        """alpha, beta and the mode for the links that delivered (DIFT or FIFT policy)."""
        has_two = self.vehicle >= 2
        a = 1 if have_pred1 else 0
        b = 1 if (have_pred2 and has_two) else 0
        if self.p.policy == "fift":
            expected_up = a == 1 and (b == 1 or not has_two)
            if not expected_up:
                a = b = 0
        return a, b, Mode.from_links(a, b)

    def step(
        self,
        gap: float,
        range_rate: float,
        v: float,
        a_pred1: float | None,
        a_pred2: float | None,
    ) -> Output:
        """One control step.

        gap: radar range to vehicle i-1 (bumper to bumper), m; range_rate = v_{i-1} - v_i, m/s;
        v: own speed, m/s; a_pred1/a_pred2: acceleration received by V2V from i-1 / i-2
        this step (``None`` if no valid, fresh frame arrived).
        """
        h_d = self.p.h_d
        alpha, beta, mode = self.select(a_pred1 is not None, a_pred2 is not None)
        w = self._w[mode]
        # Feedforward filters F = 1/(1 + h_d s), forward Euler (eqs. 10, 20-21);
        # without a link the input is 0 and the state decays.  The inputs are alpha a_{i-1} and beta a_{i-2}
        # with alpha, beta in {0, 1}, and 1 only for an acceleration received (select): a, else 0.
        k_ff = self._k_ff
        self.u_ff1 += k_ff * ((a_pred1 if alpha and a_pred1 is not None else 0.0) - self.u_ff1)
        self.u_ff2 += k_ff * ((a_pred2 if beta and a_pred2 is not None else 0.0) - self.u_ff2)
        u_ff = self.u_ff1 + self.u_ff2
        # Spacing error e = x_{i-1} - x_i - L - h_d v_i (eqs. 5, 18).
        e = gap + self._e_offset - h_d * v
        if self._exact:
            # eq. (16) with de/dt = dv - h_d u_i(k) solved for u_i(k).
            u = (w * w * e + w * range_rate + u_ff) / (1.0 + w * h_d)
        else:
            # eqs. (17)-(19) as printed: de(k) = dv - h_d u_i(k-1).
            u = w * w * e + w * (range_rate - h_d * self.u_prev) + u_ff
        self.u_prev = u
        return Output(u=u, mode=mode, alpha=alpha, beta=beta, e=e)

    def applied(self, u: float) -> None:
        """Tell the controller the command actually sent (after saturation/quantisation),
        so the literal eq. (19) uses u_i(k-1) as the vehicle received it."""
        self.u_prev = u
