"""String-stability and discrete-stability analysis of the CACC-DIFT controller and of Ploeg et al.'s
CACC (``ecu-sim analyze``; docs/controllers.md says where the analysis does not generalise).

For CACC-DIFT, two independent questions, both checked numerically and against hand algebra:

1. **Head-to-tail string stability under the paper's relaxation** (Gong et al. 2019, section IV.B).
   With G = 1/s^2, H = 1 + h s, K = w (w + s), F = 1/H (h = h_d, w = w_K) and upstream ratios
   X_{i-1}/X_0 = X_{i-2}/X_0 = 1 ("marginally string stable"), the transfer functions are

   - CACC1, eqs. (29)/(30):  SS = (GK + G (F1 + F2) s^2)/(1 + GKH) = (2 + GKH) / (H (1 + GKH))
   - CACC2, eqs. (36)/(37):  SS = (GK + G F s^2)/(1 + GKH) = 1/H
   - CACC3, eq. (39):        same as CACC2 under the relaxation
   - ACC,   eq. (40):        SS = GK / (1 + GKH)

   As rational functions of s, with c = 1 + w h:

       1 + GKH = D(s)/s^2,   D(s)  = c s^2 + w c s + w^2
       ACC:    SS = (w s + w^2) / D(s)
       CACC1:  SS = N1(s) / (H(s) D(s)),  N1(s) = (2 + w h) s^2 + w c s + w^2 = D(s) + s^2
       CACC2/3: SS = 1 / (1 + h s)

   **Only the product p = w h matters.**  Put s = sigma / h and multiply numerator and denominator
   by h^2 (h^3 for CACC1): every coefficient becomes a function of p alone, e.g.
   h^2 D(sigma/h) = (1 + p) sigma^2 + p (1 + p) sigma + p^2.  So |SS(j omega)| at (w, h) equals
   |SS(j omega h)| at (p, 1): the sup depends on p only, and the frequency of the peak scales as 1/h.
   The boundary scan therefore runs on p with h = 1.

   **ACC by hand.**  With x = omega^2 > 0, |SS|^2 <= 1 reads
       w^4 + w^2 x  <=  (w^2 - c x)^2 + w^2 c^2 x
       <=>  0 <= c^2 x^2 + w^2 (c^2 - 2 c - 1) x,     c^2 - 2c - 1 = p^2 - 2
       <=>  x >= w^2 (2 - p^2) / (1 + p)^2                       (this is exactly the paper's (41))
   It must hold for every x > 0, i.e. as x -> 0+:  p^2 >= 2,  p >= sqrt(2)  (paper's (42)/(43)).
   Below the boundary the excess is small and *quadratic* in the distance:
   max_x |SS|^2 - 1 ~= (2 - p^2)^2 / (4 (1 + p)^2), at x ~= w^2 (2 - p^2) / (2 (1 + p)^2).
   The paper's ACC derivation checks out.

   **CACC1 by hand.**  |SS|^2 <= 1  <=>  |N1|^2 <= |D|^2 |H|^2.  With N1 = D + s^2,
       |N1|^2 - |D|^2 = (w^2 - (c + 1) x)^2 - (w^2 - c x)^2 = (2c + 1) x^2 - 2 w^2 x,
   and |H|^2 = 1 + h^2 x, so (dividing by x > 0) the condition is
       (2c + 1) x - 2 w^2  <=  h^2 ((w^2 - c x)^2 + w^2 c^2 x).
   In y = (omega h)^2 (multiply by h^2) this is the quadratic
       Q(y) = c^2 y^2 + b y + p^4 + 2 p^2 >= 0  for all y > 0,   b = p^4 - p^2 - 2p - 3.
   Q has a positive leading and constant term, so it is >= 0 on y > 0 iff b >= 0 or its
   discriminant is <= 0:  b + 2 (1 + p) p sqrt(p^2 + 2) >= 0.  The left side is increasing in p
   and crosses zero at p* = 0.817796 (a root of the degree-8 polynomial
   (p^4 - p^2 - 2p - 3)^2 - 4 p^2 (1 + p)^2 (p^2 + 2) with b < 0).
   So CACC1 is string stable (in this relaxed sense) iff w h >= 0.8178, *not* the paper's
   w h >= (sqrt(5) - 1)/2 = 0.618 of eq. (34).

   **Where the paper goes wrong (CACC1).**  The right side of (31) is printed |1 + h_d w_K s|; the
   H of (7) is 1 + h_d s (a typo).  Eq. (32) is what one gets from (31) by writing
   N1/D = 1 + s^2/D and H = 1 + h s and then dropping the "1 +" on both sides:
   |s^2/D| <= |h s|  <=>  omega^2/|D|^2 <= h^2.  But |1 + a| <= |1 + b| is not equivalent to
   |a| <= |b| (neither necessary nor sufficient), so (32) does not follow from (31).  The step
   (32) -> (33) (dropping a positive term from the denominator) is a valid sufficient condition
   for (32), and (33) -> (34) is correct algebra; the error is (31) -> (32).  Numerically, at
   w h = 0.618 sup|SS| = 1.1545 (at omega h = 0.74), and Table 1's CACC1 (w h = 0.8) has
   sup|SS| = 1.0118 at omega h = 0.85: not string stable by the paper's own test.

   (Caveat, not pursued here: the relaxation sets the upstream transfer functions to 1 including
   their phase; it is a heuristic, not a bound over all |X_{i-1}/X_0| <= 1.)

2. **Discrete closed loop** (T = 0.1 s) of one follower behind a predecessor at constant speed,
   no V2V input (a_pred = 0), in deviations from the equilibrium (gap = L - length + h v_p,
   v = v_p, u = 0).  State s(k) = (d_gap, d_v, u(k-1), u_ff(k-1)); the controller forms
   e = d_gap - h d_v, dv = -d_v, u_ff(k) = a u_ff(k-1) with a = 1 - T/h, and
       exact:    u(k) = (w^2 e + w dv + u_ff(k)) / (1 + w h)
       literal:  u(k) = w^2 e + w (dv - h u(k-1)) + u_ff(k)           (eq. 19 as printed)
   then the plant d_gap' = d_gap - T d_v - T^2/2 u, d_v' = d_v + T u.  Characteristic polynomial
   of the feedback loop (d_gap, d_v, u_prev), by z-transform of the loop:
       exact:    (1 + w h)(z - 1)^2 + w T (1 + w h)(z - 1) + w^2 T^2 (z + 1)/2   (times z)
       literal:  (z + w h)(z - 1)^2 + z (w T (1 + w h)(z - 1) + w^2 T^2 (z + 1)/2)
   The literal loop has a real root near -w h (exactly -w h as T -> 0); it crosses z = -1 when
   2 T h w^2 + (4 h + 2 T) w - 4 = 0, i.e. w h = 0.913 at h = 1 s, T = 0.1 s.  The filter state
   adds the eigenvalue a = 1 - T/h (0.9 at T = 0.1 s, h = 1 s) to the 4-state matrix.

3. **Ploeg et al. (2011)**, ``controller: {type: ploeg}`` (:mod:`ecu.ploeg`): H U_i = K E_i + D U_{i-1}
   with H = 1 + h s, K = kp + kd s, E_i = X_{i-1} - H X_i (e = x_{i-1} - x_i - L - h v_i in
   deviations) and X = G U for both vehicles, G = 1/s^2.  Then H X_i/G = K X_{i-1} - K H X_i +
   D X_{i-1}/G, so

       Gamma(s) = X_i / X_{i-1} = (G K + D) / (H (1 + G K)) = (K + D s^2) / (H (s^2 + K))

   (Ploeg et al.'s form with the project's G).  D = 1 (ideal link): Gamma = 1/H, |Gamma| < 1 for
   every omega > 0 and h > 0.  D = e^{-theta s}: a V2V delay on u_{i-1} alone.  D = 0 (no BSM, the
   project's degraded law u_{i-1} = 0): Gamma = K / (H (s^2 + K)), and with x = omega^2,
   |Gamma|^2 <= 1 reads kp^2 + kd^2 x <= (1 + h^2 x)((kp - x)^2 + kd^2 x), i.e.
       0 <= x (h^2 kp^2 - 2 kp) + x^2 (1 + h^2 (kd^2 - 2 kp)) + h^2 x^3,
   which as x -> 0+ needs h^2 >= 2/kp, and is then sufficient when kd^2 >= 2 kp:  h >= sqrt(2/kp)
   (3.162 s for kp = 0.2).

   **Sampled, as implemented** (forward Euler, ecu.ploeg): u(k) = u(k-1) + (T/h)(-u(k-1) + kp e(k)
   + kd (dv(k) - h a(k)) + u_{i-1}(k-1)), a(k) = u(k-1); plant x' = x + T v + T^2/2 u, so
   X = G_d U with G_d(z) = T^2 (z + 1) / (2 (z - 1)^2), V = T U / (z - 1), for both vehicles.
   With c = 1 - T/h - T kd, multiplying by (h/T) z (z - 1)^2:

       Gamma(z) = [kp T^2 z (z+1)/2 + kd T z (z-1) + (z-1)^2]
                  / [(h/T)(z - c)(z-1)^2 + kp T^2 z (z+1)/2 + (kp h + kd) T z (z-1)]

   (without the BSM the (z-1)^2 of the numerator is gone).  Gamma(1) = 1; as T -> 0 with
   z = 1 + sT it tends to the continuous form with D = 1: the BSM's u_{i-1}(k-1) and the ego's
   a(k) = u(k-1) are both backward differences of the sampled speeds at step k, equally old.  The
   denominator is h/T times the characteristic polynomial of the follower's loop, state
   (d_gap, d_v, u(k-1)): the hand-built matrix, the one identified from ecu.ploeg.Ploeg and this
   polynomial are checked against each other, and |Gamma(e^{j omega T})| against a sinusoid run
   through the real controller and plant (tests/test_controller_plugins.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cache

import numpy as np

from ecu.controller import Controller, ControllerParams, Discretisation, Mode
from ecu.ploeg import Ploeg, PloegParams
from ecu.plugin import V2V, Inputs

#: String stable means sup|SS| <= 1 + STRING_TOL.  |SS| is computed to ~1e-15; a looser 1e-9
#: would move the ACC boundary down by ~8e-5 because there the excess is quadratic in the
#: distance from the boundary (module docstring).
STRING_TOL = 1e-12

#: Frequency grid, rad/s (log-spaced); the omega -> 0 limit (SS(0) = 1 for every mode) is added.
OMEGA_GRID = np.logspace(-4.0, 3.0, 4000)

#: Scan of the product p = w h_d for the boundary search.
PRODUCT_GRID = np.logspace(-3.0, 2.0, 151)

#: The paper's regions: (34) CACC1 w h_d >= (sqrt 5 - 1)/2; CACC2/CACC3 h_d > 0 (all products);
#: (43) ACC w h_d >= sqrt 2.  0.0 stands for "all w h_d > 0".
PAPER_BOUNDARY: dict[Mode, float] = {
    Mode.CACC1: (math.sqrt(5.0) - 1.0) / 2.0,
    Mode.CACC2: 0.0,
    Mode.CACC3: 0.0,
    Mode.ACC: math.sqrt(2.0),
}

PAPER_EQ = {Mode.CACC1: "(34)", Mode.CACC2: "(37)", Mode.CACC3: "(39)", Mode.ACC: "(43)"}

_BOUNDARY_MATCH = 1e-4  # |numeric - paper| allowed for "agrees"


# --------------------------------------------------------------------------- string stability


def ss_polynomials(mode: Mode, w: float, h_d: float) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of SS(s) for ``mode`` (coefficients, highest power first)."""
    c = 1.0 + w * h_d
    D = np.array([c, w * c, w * w])
    H = np.array([h_d, 1.0])
    if mode is Mode.ACC:
        return np.array([w, w * w]), D
    if mode is Mode.CACC1:
        return np.array([2.0 + w * h_d, w * c, w * w]), np.polymul(H, D)
    if mode in (Mode.CACC2, Mode.CACC3):
        return np.array([1.0]), H
    raise ValueError(f"unknown mode {mode!r}")


def ss_magnitude(mode: Mode, w: float, h_d: float, omega: np.ndarray | float) -> np.ndarray:
    """|SS(j omega)|."""
    num, den = ss_polynomials(mode, w, h_d)
    s = 1j * np.asarray(omega, dtype=float)
    return np.abs(np.polyval(num, s) / np.polyval(den, s))


def sup_ss(mode: Mode, w: float, h_d: float, omega: np.ndarray | None = None) -> tuple[float, float]:
    """(sup_omega |SS(j omega)|, omega where attained); omega = 0.0 means the limit omega -> 0."""
    grid = OMEGA_GRID if omega is None else np.asarray(omega, dtype=float)
    return sup_gain(lambda om: ss_magnitude(mode, w, h_d, om), grid, float(ss_magnitude(mode, w, h_d, 0.0)))


def sup_gain(mag: Callable[[np.ndarray], np.ndarray], grid: np.ndarray, dc: float) -> tuple[float, float]:
    """(sup of ``mag`` over ``grid`` and the limit ``dc`` at omega -> 0, omega where attained; 0.0
    for the limit).

    Dense grid, then three rounds of local refinement (log-spaced, between the neighbours) around
    every local maximum of the grid: near a boundary the peak that matters can sit below a
    higher grid value elsewhere until it is resolved."""
    m0 = mag(grid)
    n = len(grid)
    padded = np.concatenate(([-np.inf], m0, [-np.inf]))
    peaks = np.nonzero((padded[1:-1] >= padded[:-2]) & (padded[1:-1] >= padded[2:]))[0]
    i = int(np.argmax(m0))
    best, at = float(m0[i]), float(grid[i])
    for p in peaks.tolist():
        lo, hi = grid[max(p - 1, 0)], grid[min(p + 1, n - 1)]
        for _ in range(3):
            if not hi > lo:
                break
            local = np.geomspace(lo, hi, 101)
            m = mag(local)
            j = int(np.argmax(m))
            if m[j] > best:
                best, at = float(m[j]), float(local[j])
            lo, hi = local[max(j - 1, 0)], local[min(j + 1, 100)]
    if dc >= best:
        return dc, 0.0
    return best, at


def is_string_stable(mode: Mode, w: float, h_d: float, tol: float = STRING_TOL) -> bool:
    return sup_ss(mode, w, h_d)[0] <= 1.0 + tol


@cache
def stability_boundary(mode: Mode, tol: float = STRING_TOL) -> float:
    """Smallest product p = w h_d above which sup|SS| <= 1 + tol (the sup depends on p only).

    Scans PRODUCT_GRID (h_d = 1, w = p), then bisects between the largest unstable grid point
    and the next one.  Returns 0.0 if every scanned product is stable ("all w h_d > 0") and
    math.inf if the largest is not ("none")."""
    stable = np.array([is_string_stable(mode, p, 1.0, tol) for p in PRODUCT_GRID])
    if stable.all():
        return 0.0
    k = int(np.nonzero(~stable)[0][-1])
    if k == len(PRODUCT_GRID) - 1:
        return math.inf
    lo, hi = float(PRODUCT_GRID[k]), float(PRODUCT_GRID[k + 1])
    while hi - lo > 1e-10 * hi:
        mid = 0.5 * (lo + hi)
        if is_string_stable(mode, mid, 1.0, tol):
            hi = mid
        else:
            lo = mid
    return hi


def analytic_boundary(mode: Mode) -> float:
    """The boundary from the hand algebra of the module docstring (independent of the grid)."""
    if mode in (Mode.CACC2, Mode.CACC3):
        return 0.0
    if mode is Mode.ACC:
        return math.sqrt(2.0)

    def f(p: float) -> float:  # b + 2 (1 + p) p sqrt(p^2 + 2), increasing in p
        return p**4 - p**2 - 2 * p - 3 + 2 * p * (1 + p) * math.sqrt(p * p + 2)

    lo, hi = 0.0, 2.0  # f(0) = -3 < 0, f(2) > 0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    return hi


def boundary_text(p: float) -> str:
    if p == 0.0:
        return "all w h_d > 0"
    if math.isinf(p):
        return "none"
    return f"w h_d >= {p:.5f}"


# --------------------------------------------------------------------------- discrete loop


def state_matrix(w: float, h_d: float, T: float, discretisation: Discretisation = "exact") -> np.ndarray:
    """Hand-built A of s(k+1) = A s(k), s = (d_gap, d_v, u(k-1), u_ff(k-1)) (module docstring)."""
    a = 1.0 - T / h_d
    if discretisation == "exact":
        den = 1.0 + w * h_d
        ku = np.array([w * w, -(w * w * h_d + w), 0.0, a]) / den
    elif discretisation == "literal":
        ku = np.array([w * w, -(w * w * h_d + w), -w * h_d, a])
    else:
        raise ValueError(f"discretisation must be 'exact' or 'literal', not {discretisation!r}")
    A = np.zeros((4, 4))
    A[0] = np.array([1.0, -T, 0.0, 0.0]) - 0.5 * T * T * ku
    A[1] = np.array([0.0, 1.0, 0.0, 0.0]) + T * ku
    A[2] = ku
    A[3, 3] = a
    return A


def identify_state_matrix(
    mode: Mode, w: float, h_d: float, T: float, discretisation: Discretisation = "exact",
    v_pred: float = 20.0,
) -> np.ndarray:
    """A identified column by column from the real :class:`ecu.controller.Controller` plus the
    plant x' = x + T v + T^2/2 u, v' = v + T u, predecessor at constant speed ``v_pred`` sending
    a_pred = 0 on the links ``mode`` uses (the loop is affine; the offset is subtracted)."""
    params = ControllerParams(w={m: w for m in Mode}, h_d=h_d, T=T, discretisation=discretisation)
    gap0 = params.L - params.vehicle_length + h_d * v_pred

    def step(s: np.ndarray) -> np.ndarray:
        ctrl = Controller(params, vehicle=2)
        ctrl.u_prev, ctrl.u_ff1 = float(s[2]), float(s[3])
        gap, v = gap0 + s[0], v_pred + s[1]
        out = ctrl.step(gap, v_pred - v, v,
                        0.0 if mode.alpha else None, 0.0 if mode.beta else None)
        if out.mode is not mode:
            raise AssertionError(f"controller chose {out.mode.name}, expected {mode.name}")
        ctrl.applied(out.u)
        gap_next = gap + T * (v_pred - v) - 0.5 * T * T * out.u
        v_next = v + T * out.u
        return np.array([gap_next - gap0, v_next - v_pred, ctrl.u_prev, ctrl.u_ff1])

    base = step(np.zeros(4))
    return np.column_stack([step(np.eye(4)[j]) - base for j in range(4)])


def spectral_radius(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def loop_radius(w: float, h_d: float, T: float, discretisation: Discretisation, with_filter: bool = False) -> float:
    """Spectral radius of the feedback loop (gap, v, u_prev), or of the 4-state matrix with the
    feedforward filter state (adds the eigenvalue 1 - T/h_d)."""
    A = state_matrix(w, h_d, T, discretisation)
    return spectral_radius(A if with_filter else A[:3, :3])


def literal_critical_w(h_d: float, T: float) -> float:
    """Smallest w at which the literal eq. (19) loop becomes unstable (rho >= 1)."""
    ws = np.geomspace(1e-3, 100.0, 400) / h_d
    unstable = np.array([loop_radius(w, h_d, T, "literal") >= 1.0 for w in ws])
    if not unstable.any():
        return math.inf
    k = int(np.argmax(unstable))
    if k == 0:
        return float(ws[0])
    lo, hi = float(ws[k - 1]), float(ws[k])
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if loop_radius(mid, h_d, T, "literal") >= 1.0 else (mid, hi)
    return hi


# --------------------------------------------------------------------------- report


@dataclass(frozen=True)
class ModeAnalysis:
    mode: Mode
    w: float
    wh: float  # w * h_d
    sup_ss: float  # sup_omega |SS(j omega)|
    omega_max: float  # rad/s where attained; 0.0 = limit omega -> 0
    string_stable: bool  # sup_ss <= 1 + STRING_TOL
    boundary: float  # numeric; 0.0 = all w h_d > 0, inf = none
    analytic_boundary: float  # hand algebra
    paper_boundary: float
    agrees_with_paper: bool
    rho_exact: float  # feedback loop (gap, v, u_prev)
    rho_literal: float
    rho_exact_ff: float  # 4-state matrix including the feedforward filter state
    rho_literal_ff: float
    matrix_matches_controller: bool  # hand-built A == A identified from ecu.controller


@dataclass(frozen=True)
class AnalysisResult:
    h_d: float
    T: float
    rows: tuple[ModeAnalysis, ...]
    filter_pole: float  # 1 - T/h_d
    literal_critical_w: float
    findings: tuple[str, ...]

    def row(self, mode: Mode) -> ModeAnalysis:
        return next(r for r in self.rows if r.mode is mode)


def _same_boundary(a: float, b: float) -> bool:
    if math.isinf(a) or math.isinf(b) or a == 0.0 or b == 0.0:
        return a == b
    return abs(a - b) <= _BOUNDARY_MATCH


def analyze(w: Mapping[Mode, float], h_d: float, T: float) -> AnalysisResult:
    rows = []
    boundaries = {m: stability_boundary(m) for m in Mode}
    for mode in Mode:
        wm = float(w[mode])
        sup, at = sup_ss(mode, wm, h_d)
        discretisations: tuple[Discretisation, ...] = ("exact", "literal")
        A = {d: state_matrix(wm, h_d, T, d) for d in discretisations}
        match = all(np.allclose(identify_state_matrix(mode, wm, h_d, T, d), A[d], rtol=1e-9, atol=1e-9)
                    for d in A)
        rows.append(ModeAnalysis(
            mode=mode, w=wm, wh=wm * h_d, sup_ss=sup, omega_max=at,
            string_stable=sup <= 1.0 + STRING_TOL,
            boundary=boundaries[mode], analytic_boundary=analytic_boundary(mode),
            paper_boundary=PAPER_BOUNDARY[mode],
            agrees_with_paper=_same_boundary(boundaries[mode], PAPER_BOUNDARY[mode]),
            rho_exact=spectral_radius(A["exact"][:3, :3]), rho_literal=spectral_radius(A["literal"][:3, :3]),
            rho_exact_ff=spectral_radius(A["exact"]), rho_literal_ff=spectral_radius(A["literal"]),
            matrix_matches_controller=match,
        ))
    w_crit = literal_critical_w(h_d, T)
    filter_pole = 1.0 - T / h_d
    findings = _findings(rows, h_d, T, filter_pole, w_crit)
    return AnalysisResult(h_d=h_d, T=T, rows=tuple(rows), filter_pole=filter_pole,
                          literal_critical_w=w_crit, findings=tuple(findings))


def _findings(rows: list[ModeAnalysis], h_d: float, T: float, filter_pole: float, w_crit: float) -> list[str]:
    out = []
    for r in rows:
        name, eq = r.mode.name, PAPER_EQ[r.mode]
        if not _same_boundary(r.boundary, r.analytic_boundary):
            out.append(f"{name}: the numeric boundary ({boundary_text(r.boundary)}) does not match the hand "
                       f"algebra ({boundary_text(r.analytic_boundary)}); check the grid.")
        if not r.agrees_with_paper:
            p = r.paper_boundary
            text = (f"{name}: the numeric string-stable region is {boundary_text(r.boundary)}, but the paper's "
                    f"{eq} gives {boundary_text(p)}.")
            if 0.0 < p < r.boundary:
                s, at = sup_ss(r.mode, p, 1.0)
                text += (f" Inside the paper's region, at w h_d = {p:.4f}, sup|SS| = {s:.4f} "
                         f"(at omega h_d = {at:.3f}).")
            if r.mode is Mode.CACC1:
                text += (" The error is the step from (31) to (32): (32) is |s^2/D| <= |h_d s|, obtained from "
                         "|1 + s^2/D| <= |1 + h_d s| by dropping the '1 +' on both sides, which is not an "
                         "equivalence; the correct condition is quadratic in (omega h_d)^2 (module docstring). "
                         "(31) also misprints H as 1 + h_d w_K s.")
            out.append(text)
        elif r.mode is Mode.ACC:
            out.append(f"ACC: the numeric boundary {boundary_text(r.boundary)} agrees with the paper's (43) "
                       "w h_d >= sqrt(2); the derivation (40)-(42) checks out.")
        if not r.string_stable:
            inside = r.wh >= r.paper_boundary
            out.append(f"{name} as configured (w = {r.w:g}, w h_d = {r.wh:g}) is NOT string stable: "
                       f"sup|SS| = {r.sup_ss:.5f} at omega = {r.omega_max:.4g} rad/s"
                       + (f", although it lies inside the paper's region {eq}." if inside else "."))
        if not r.matrix_matches_controller:
            out.append(f"{name}: the state matrix identified from ecu.controller differs from the hand-built one.")
    stable = [r.mode.name for r in rows if r.string_stable]
    if stable:
        out.append("String stable as configured (sup|SS| <= 1): " + ", ".join(stable) + ".")
    for disc, attr in (("exact", "rho_exact"), ("literal eq. (19)", "rho_literal")):
        bad = [f"{r.mode.name} (rho = {getattr(r, attr):.4f})" for r in rows if getattr(r, attr) > 1.0]
        if bad:
            out.append(f"The {disc} discretisation is UNSTABLE at T = {T:g} s for: " + ", ".join(bad) + ".")
        else:
            worst = max(getattr(r, attr) for r in rows)
            out.append(f"The {disc} discretisation is stable at T = {T:g} s for every mode (max rho = {worst:.4f}).")
    if math.isfinite(w_crit):
        out.append(f"The literal eq. (19) loop is unstable for w > {w_crit:.4f} (w h_d > {w_crit * h_d:.4f}) at "
                   f"h_d = {h_d:g} s, T = {T:g} s: a real root near -w h_d leaves the unit circle at z = -1.")
    ff = ", ".join(f"{r.mode.name} {r.rho_exact_ff:.4f}/{r.rho_literal_ff:.4f}" for r in rows)
    out.append(f"With the feedforward filter state included the matrix gains the eigenvalue 1 - T/h_d = "
               f"{filter_pole:.4f}; spectral radius exact/literal: {ff}.")
    if all(r.matrix_matches_controller for r in rows):
        out.append("The hand-built state matrices match those identified from ecu.controller.Controller "
                   "(both discretisations, every mode).")
    return out


def format_report(result: AnalysisResult) -> str:
    head = ("mode", "w", "w*h_d", "sup|SS|", "argmax w", "SS stable", "boundary (numeric)",
            "boundary (paper)", "agrees", "rho exact", "rho literal")
    lines = []
    for r in result.rows:
        lines.append((
            r.mode.name, f"{r.w:g}", f"{r.wh:g}", f"{r.sup_ss:.6f}",
            "0 (limit)" if r.omega_max == 0.0 else f"{r.omega_max:.4g}",
            "yes" if r.string_stable else "NO",
            boundary_text(r.boundary), boundary_text(r.paper_boundary) + f" {PAPER_EQ[r.mode]}",
            "yes" if r.agrees_with_paper else "NO",
            f"{r.rho_exact:.4f}", f"{r.rho_literal:.4f}" + (" UNSTABLE" if r.rho_literal > 1 else ""),
        ))
    widths = [max(len(x[i]) for x in [head, *lines]) for i in range(len(head))]
    fmt = "  ".join(f"{{:<{n}}}" for n in widths)
    out = ["String stability (head-to-tail, paper's relaxation; only w*h_d matters) and discrete stability",
           f"h_d = {result.h_d:g} s, T = {result.T:g} s; argmax w in rad/s; rho = spectral radius of the "
           "(gap, v, u_prev) loop",
           "", fmt.format(*head), fmt.format(*("-" * n for n in widths))]
    out += [fmt.format(*x).rstrip() for x in lines]
    out += ["", "Findings:"]
    out += [f"- {f}" for f in result.findings]
    return "\n".join(out)


# --------------------------------------------------------------------------- Ploeg et al. (2011)
#
# Ploeg's controller (ecu.ploeg), h u' = -u + kp e + kd e' + u_{i-1}, on the project's plant
# G = 1/s^2 (plant.dynamics: no actuator lag).  Module docstring, part 3.


def ploeg_gamma(kp: float, kd: float, h: float, omega: np.ndarray | float, theta: float = 0.0,
                link: bool = True) -> np.ndarray:
    """|Gamma(j omega)| = |X_i / X_{i-1}| of the continuous model: (K + D s^2) / (H (s^2 + K)),
    K = kp + kd s, H = 1 + h s, D = e^{-theta s} (``link``) or 0 (no BSM: u_{i-1} = 0)."""
    s = 1j * np.asarray(omega, dtype=float)
    K = kp + kd * s
    D = np.exp(-theta * s) if link else 0.0
    return np.abs((K + D * s * s) / ((1.0 + h * s) * (s * s + K)))


def ploeg_polynomials(kp: float, kd: float, h: float, T: float, link: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator in z of the sampled Gamma(z) = X_i(z) / X_{i-1}(z) of the
    implementation (highest power first); the denominator is the follower's characteristic
    polynomial times h/T."""
    c = 1.0 - T / h - T * kd
    zz1 = np.array([1.0, 1.0, 0.0]) * (kp * T * T / 2)  # kp T^2 z (z + 1) / 2
    num = np.polyadd(zz1, np.array([kd * T, -kd * T, 0.0]))  # + kd T z (z - 1)
    if link:
        num = np.polyadd(num, np.array([1.0, -2.0, 1.0]))  # + (z - 1)^2: the BSM's u_{i-1}(k-1)
    den = np.polymul([h / T, -c * h / T], [1.0, -2.0, 1.0])  # (h/T)(z - c)(z - 1)^2
    den = np.polyadd(den, np.polyadd(zz1, np.array([1.0, -1.0, 0.0]) * ((kp * h + kd) * T)))
    return num, den


def ploeg_gamma_sampled(kp: float, kd: float, h: float, T: float, omega: np.ndarray | float,
                        link: bool = True) -> np.ndarray:
    """|Gamma(e^{j omega T})| of the implementation (0 < omega <= pi/T)."""
    num, den = ploeg_polynomials(kp, kd, h, T, link)
    z = np.exp(1j * np.asarray(omega, dtype=float) * T)
    return np.abs(np.polyval(num, z) / np.polyval(den, z))


def ploeg_sup(kp: float, kd: float, h: float, T: float, model: str, link: bool = True) -> tuple[float, float]:
    """(sup |Gamma|, omega where attained; 0.0 = the limit omega -> 0, where Gamma = 1) of
    ``model``: "ideal" (continuous, theta = 0), "delay" (continuous, theta = T) or "sampled"."""
    if model == "sampled":
        grid = np.logspace(-4.0, math.log10(math.pi / T), 4000)
        return sup_gain(lambda om: ploeg_gamma_sampled(kp, kd, h, T, om, link), grid, 1.0)
    theta = {"ideal": 0.0, "delay": T}[model]
    return sup_gain(lambda om: ploeg_gamma(kp, kd, h, om, theta, link), OMEGA_GRID, 1.0)


def ploeg_min_headway(kp: float, kd: float, T: float, model: str, link: bool = True,
                      tol: float = STRING_TOL) -> float:
    """Smallest h (s) from which sup |Gamma| <= 1 + tol, by a scan of h up to 100 s and bisection
    (0.0: every scanned h, i.e. h > T for "sampled", which needs T < h; inf: none)."""
    lo_h = T * (1.0 + 1e-9) if model == "sampled" else 1e-3
    hs = np.geomspace(lo_h, 100.0, 121)

    def stable(h: float) -> bool:
        return ploeg_sup(kp, kd, h, T, model, link)[0] <= 1.0 + tol

    ok = np.array([stable(float(h)) for h in hs])
    if ok.all():
        return 0.0
    k = int(np.nonzero(~ok)[0][-1])
    if k == len(hs) - 1:
        return math.inf
    lo, hi = float(hs[k]), float(hs[k + 1])
    while hi - lo > 1e-9 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if stable(mid) else (mid, hi)
    return hi


def ploeg_state_matrix(kp: float, kd: float, h: float, T: float) -> np.ndarray:
    """Hand-built A of s(k+1) = A s(k), s = (d_gap, d_v, u(k-1)), behind a predecessor at constant
    speed (u_{i-1} = 0, with or without its BSM): u(k) = (T/h) kp d_gap - (T/h)(kp h + kd) d_v
    + (1 - T/h - T kd) u(k-1), then the plant."""
    ku = np.array([T / h * kp, -T / h * (kp * h + kd), 1.0 - T / h - T * kd])
    A = np.zeros((3, 3))
    A[0] = np.array([1.0, -T, 0.0]) - 0.5 * T * T * ku
    A[1] = np.array([0.0, 1.0, 0.0]) + T * ku
    A[2] = ku
    return A


def identify_ploeg_matrix(kp: float, kd: float, h: float, T: float, v_pred: float = 20.0) -> np.ndarray:
    """A identified column by column from the real :class:`ecu.ploeg.Ploeg` and the plant, the
    ECU's inputs built as :mod:`ecu.logic` builds them (a = u(k-1), the BSM of i-1 with 0)."""
    p = PloegParams(kp=kp, kd=kd, h=h)
    gap0 = h * v_pred  # d = gap at L = vehicle length

    def step(s: np.ndarray) -> np.ndarray:
        ctrl = Ploeg(p, 2, T)
        ctrl.u = float(s[2])
        gap, v = gap0 + s[0], v_pred + s[1]
        u = ctrl.step(Inputs(0, gap, v_pred - v, v, float(s[2]), 0.0, gap, {1: V2V(0.0, 0.0, T)})).u
        return np.array([gap + T * (v_pred - v) - 0.5 * T * T * u - gap0, v + T * u - v_pred, u])

    base = step(np.zeros(3))
    return np.column_stack([step(np.eye(3)[j]) - base for j in range(3)])


@dataclass(frozen=True)
class PloegRow:
    model: str  # ideal, delay, sampled
    link: bool  # the BSM of i-1 delivered (CACC2) or not (ACC: u_{i-1} = 0)
    sup: float
    omega_max: float  # 0.0 = the limit omega -> 0
    string_stable: bool
    min_headway: float  # 0.0 = every h (> T for sampled), inf = none


@dataclass(frozen=True)
class PloegAnalysis:
    kp: float
    kd: float
    h: float
    T: float
    rows: tuple[PloegRow, ...]
    rho: float  # spectral radius of the sampled follower loop
    filter_pole: float  # 1 - T/h
    matrix_matches_controller: bool
    findings: tuple[str, ...]

    def row(self, model: str, link: bool = True) -> PloegRow:
        return next(r for r in self.rows if r.model == model and r.link == link)


PLOEG_MODELS = (("ideal", True), ("delay", True), ("sampled", True), ("ideal", False), ("sampled", False))
_PLOEG_NAME = {
    ("ideal", True): "CACC2, continuous, ideal link (theta = 0)",
    ("delay", True): "CACC2, continuous, V2V delay theta = T",
    ("sampled", True): "CACC2, sampled, as implemented",
    ("ideal", False): "ACC (no BSM: u_{i-1} = 0), continuous",
    ("sampled", False): "ACC (no BSM: u_{i-1} = 0), sampled",
}


def ploeg_acc_boundary(kp: float, kd: float) -> float:
    """The degraded law's smallest string-stable h by hand (module docstring): sqrt(2 / kp) when
    kd^2 >= 2 kp; nan otherwise (then only the numeric boundary)."""
    return math.sqrt(2.0 / kp) if kd * kd >= 2.0 * kp else math.nan


def analyze_ploeg(kp: float, kd: float, h: float, T: float) -> PloegAnalysis:
    rows = []
    for model, link in PLOEG_MODELS:
        sup, at = ploeg_sup(kp, kd, h, T, model, link)
        rows.append(PloegRow(model, link, sup, at, sup <= 1.0 + STRING_TOL, ploeg_min_headway(kp, kd, T, model, link)))
    A = ploeg_state_matrix(kp, kd, h, T)
    match = bool(np.allclose(identify_ploeg_matrix(kp, kd, h, T), A, rtol=1e-9, atol=1e-9))
    result = PloegAnalysis(kp=kp, kd=kd, h=h, T=T, rows=tuple(rows), rho=spectral_radius(A), filter_pole=1.0 - T / h,
                           matrix_matches_controller=match, findings=())
    return PloegAnalysis(**{**result.__dict__, "findings": tuple(_ploeg_findings(result))})


def _headway_text(h: float, model: str) -> str:
    if h == 0.0:
        return "every h > T" if model == "sampled" else "every h > 0"
    if math.isinf(h):
        return "none up to 100 s"
    return f"h >= {h:.5f} s"


def _ploeg_findings(r: PloegAnalysis) -> list[str]:
    out = []
    delay, sampled, acc = r.row("delay"), r.row("sampled"), r.row("sampled", False)
    out.append("With an ideal link Gamma = 1/H = 1/(1 + h s): string stable for every h > 0, whatever kp, kd "
               "(Ploeg et al.'s design).")
    out.append(f"A V2V delay theta = T = {r.T:g} s on u_{{i-1}} alone (continuous model) needs "
               f"{_headway_text(delay.min_headway, 'delay')}; at h = {r.h:g} s sup|Gamma| = {delay.sup:.6f}"
               + ("." if delay.string_stable else f" at omega = {delay.omega_max:.4g} rad/s: NOT string stable."))
    out.append(f"As implemented (lockstep, T = {r.T:g} s) the BSM's u_{{i-1}}(k-1) is exactly as old as the ego "
               f"acceleration a_i(k) = u_i(k-1) (PLANT_Ego.Accel): both are backward differences of the sampled "
               f"speeds at step k, so the one-step age is no delay relative to the other inputs; the sampled loop "
               f"needs {_headway_text(sampled.min_headway, 'sampled')}, and at h = {r.h:g} s sup|Gamma| = "
               f"{sampled.sup:.6f}" + (" (string stable)." if sampled.string_stable else ": NOT string stable."))
    hand = ploeg_acc_boundary(r.kp, r.kd)
    text = (f"Without the BSM (u_{{i-1}} = 0, the project's degraded law) string stability needs "
            f"{_headway_text(acc.min_headway, 'sampled')} sampled, "
            f"{_headway_text(r.row('ideal', False).min_headway, 'ideal')} continuous")
    if math.isfinite(hand):
        text += f" (by hand: h >= sqrt(2/kp) = {hand:.5f} s, as kd^2 >= 2 kp)"
    out.append(text + f"; at h = {r.h:g} s sup|Gamma| = {acc.sup:.4f}"
               + ("." if acc.string_stable else ": a lost link amplifies disturbances down the string."))
    state = "stable" if r.rho < 1.0 else "UNSTABLE"
    out.append(f"The sampled follower loop (gap, v, u) is {state}: spectral radius {r.rho:.4f}; the filter's own "
               f"pole 1 - T/h = {r.filter_pole:.4f}.")
    if r.matrix_matches_controller:
        out.append("The hand-built state matrix matches the one identified from ecu.ploeg.Ploeg.")
    else:
        out.append("The state matrix identified from ecu.ploeg.Ploeg differs from the hand-built one.")
    out.append("Not covered: saturation (accel limits), quantisation, the fail-safe's FAULT braking and "
               "transfer ramps, and switching between CACC2 and ACC as frames come and go (as for CACC-DIFT, "
               "each mode is analysed as if it held).")
    return out


def format_ploeg_report(r: PloegAnalysis) -> str:
    head = ("model", "sup|Gamma|", "argmax w", "stable", "smallest string-stable h")
    lines = []
    for row in r.rows:
        lines.append((_PLOEG_NAME[(row.model, row.link)], f"{row.sup:.6f}",
                      "0 (limit)" if row.omega_max == 0.0 else f"{row.omega_max:.4g}",
                      "yes" if row.string_stable else "NO", _headway_text(row.min_headway, row.model)))
    widths = [max(len(x[i]) for x in [head, *lines]) for i in range(len(head))]
    fmt = "  ".join(f"{{:<{n}}}" for n in widths)
    out = ["String stability |Gamma(j omega)| = |X_i/X_{i-1}| <= 1 of Ploeg et al. (2011), one-vehicle look-ahead,",
           f"on the plant G = 1/s^2: kp = {r.kp:g}, kd = {r.kd:g}, h = {r.h:g} s, T = {r.T:g} s; argmax w in rad/s",
           "", fmt.format(*head), fmt.format(*("-" * n for n in widths))]
    out += [fmt.format(*x).rstrip() for x in lines]
    out += ["", "Findings:"]
    out += [f"- {f}" for f in r.findings]
    return "\n".join(out)
