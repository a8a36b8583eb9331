"""ecusim.analysis against independent hand calculations (closed forms written out here)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ecu.controller import TABLE1_W, Controller, ControllerParams, Mode
from ecusim import analysis as an

OMEGAS = np.array([1e-3, 0.05, 0.3, 0.742, 1.0, 2.5, 10.0, 300.0])


# ----------------------------------------------------------------- closed forms of |SS(jw)|^2


def acc_mag2(w, h, om):
    c = 1 + w * h
    x = om**2
    return w**2 * (w**2 + x) / ((w**2 - c * x) ** 2 + w**2 * c**2 * x)


def cacc1_mag2(w, h, om):
    c = 1 + w * h
    x = om**2
    num = (w**2 - (2 + w * h) * x) ** 2 + w**2 * c**2 * x
    den = (1 + h**2 * x) * ((w**2 - c * x) ** 2 + w**2 * c**2 * x)
    return num / den


@pytest.mark.parametrize("mode", [Mode.CACC2, Mode.CACC3])
def test_cacc2_cacc3_is_first_order_lag(mode):
    h = 1.3
    mag = an.ss_magnitude(mode, 0.7, h, OMEGAS)
    np.testing.assert_allclose(mag, 1 / np.sqrt(1 + (OMEGAS * h) ** 2), rtol=1e-13)
    assert np.all(mag < 1)
    assert an.sup_ss(mode, 0.7, h) == (1.0, 0.0)  # sup = 1 in the limit omega -> 0


@pytest.mark.parametrize("w,h", [(1.45, 1.0), (0.5, 2.0), (2.0, 0.4)])
def test_acc_closed_form(w, h):
    np.testing.assert_allclose(an.ss_magnitude(Mode.ACC, w, h, OMEGAS) ** 2, acc_mag2(w, h, OMEGAS), rtol=1e-12)


@pytest.mark.parametrize("w,h", [(0.8, 1.0), (0.5, 2.0), (2.0, 0.4)])
def test_cacc1_closed_form(w, h):
    np.testing.assert_allclose(an.ss_magnitude(Mode.CACC1, w, h, OMEGAS) ** 2, cacc1_mag2(w, h, OMEGAS), rtol=1e-12)


@pytest.mark.parametrize("mode,mag2", [(Mode.CACC1, cacc1_mag2), (Mode.ACC, acc_mag2)])
@pytest.mark.parametrize("wh", [0.3, 0.618, 0.8, 1.2])
def test_sup_matches_brute_force(mode, mag2, wh):
    om = np.linspace(1e-6, 5.0, 400_001)
    brute = max(1.0, float(np.sqrt(mag2(wh, 1.0, om)).max()))
    sup, at = an.sup_ss(mode, wh, 1.0)
    assert sup == pytest.approx(brute, abs=1e-9)
    unstable = wh < {Mode.CACC1: 0.8178, Mode.ACC: math.sqrt(2)}[mode]
    assert (sup > 1.0) == unstable
    assert (at > 0) == unstable  # stable: sup = 1 only in the limit omega -> 0
    assert math.sqrt(mag2(wh, 1.0, at)) == pytest.approx(sup, abs=1e-12)


@pytest.mark.parametrize("mode", list(Mode))
def test_sup_depends_on_product_only(mode):
    for p, h in [(0.5, 2.0), (1.0, 0.5), (0.8, 3.0)]:
        s_ref, at_ref = an.sup_ss(mode, p, 1.0)
        s, at = an.sup_ss(mode, p / h, h)
        assert s == pytest.approx(s_ref, abs=1e-9)
        assert at * h == pytest.approx(at_ref, rel=1e-4, abs=1e-12)


# ----------------------------------------------------------------- boundaries


def cacc1_boundary_by_roots():
    """|SS|^2 <= 1  <=>  c^2 y^2 + b y + p^4 + 2 p^2 >= 0 on y > 0, b = p^4 - p^2 - 2p - 3:
    the boundary is where b < 0 and the discriminant b^2 - 4 c^2 (p^4 + 2 p^2) vanishes."""
    b = np.array([1.0, 0, -1, -2, -3])
    four_c2_p2_p2plus2 = 4 * np.polymul(np.polymul([1.0, 2, 1], [1.0, 0, 0]), [1.0, 0, 2])
    poly = np.polysub(np.polymul(b, b), four_c2_p2_p2plus2)
    roots = [r.real for r in np.roots(poly) if abs(r.imag) < 1e-12 and r.real > 0]
    roots = [r for r in roots if np.polyval(b, r) < 0]
    assert len(roots) == 1
    return roots[0]


def test_cacc1_boundary_is_not_the_papers():
    p_star = cacc1_boundary_by_roots()
    assert p_star == pytest.approx(0.817796, abs=1e-6)
    assert an.stability_boundary(Mode.CACC1) == pytest.approx(p_star, abs=1e-8)
    assert an.analytic_boundary(Mode.CACC1) == pytest.approx(p_star, abs=1e-12)
    # just above / below by the closed form on a dense grid
    om = np.linspace(1e-4, 3, 300_001)
    assert cacc1_mag2(p_star * 1.001, 1.0, om).max() <= 1.0
    assert cacc1_mag2(p_star * 0.999, 1.0, om).max() > 1.0
    # the paper's (34) boundary (sqrt 5 - 1)/2 is not string stable
    assert cacc1_mag2((math.sqrt(5) - 1) / 2, 1.0, om).max() > 1.3


def test_acc_boundary_is_sqrt2():
    # excess below the boundary is quadratic, (2 - p^2)^2 / (8 c^2) <= tol -> bias ~ 2.4e-6
    assert an.stability_boundary(Mode.ACC) == pytest.approx(math.sqrt(2), abs=1e-5)
    om = np.linspace(1e-5, 3, 300_001)
    assert acc_mag2(math.sqrt(2), 1.0, om).max() <= 1.0
    assert acc_mag2(1.40, 1.0, om).max() > 1.0


@pytest.mark.parametrize("mode", [Mode.CACC2, Mode.CACC3])
def test_cacc2_cacc3_always_stable(mode):
    assert an.stability_boundary(mode) == 0.0
    assert an.boundary_text(0.0) == "all w h_d > 0"


# ----------------------------------------------------------------- discrete loop


def char_poly(w, h, T, disc):
    """Characteristic polynomial of the (gap, v, u_prev) loop, by z-transform (see module docstring)."""
    z1_sq = np.array([1.0, -2, 1])  # (z - 1)^2
    fb = np.polyadd(w * T * (1 + w * h) * np.array([1.0, -1]), w * w * T * T / 2 * np.array([1.0, 1]))
    if disc == "exact":
        return np.polyadd((1 + w * h) * z1_sq, fb)
    return np.polyadd(np.polymul([1.0, w * h], z1_sq), np.polymul([1.0, 0], fb))


@pytest.mark.parametrize("mode", list(Mode))
@pytest.mark.parametrize("disc", ["exact", "literal"])
def test_radius_equals_hand_characteristic_polynomial(mode, disc):
    w = TABLE1_W[mode]
    rho = an.loop_radius(w, 1.0, 0.1, disc)
    assert rho == pytest.approx(np.abs(np.roots(char_poly(w, 1.0, 0.1, disc))).max(), rel=1e-10)


def test_literal_acc_diverges_as_design_says():
    rho = an.loop_radius(1.45, 1.0, 0.1, "literal")
    assert rho == pytest.approx(1.67, abs=0.01)  # DESIGN.md section 5
    assert rho > 1


def test_exact_stable_for_table1():
    for mode in Mode:
        assert an.loop_radius(TABLE1_W[mode], 1.0, 0.1, "exact") < 1
        assert an.loop_radius(TABLE1_W[mode], 1.0, 0.1, "exact", with_filter=True) < 1


def test_filter_pole_in_full_matrix():
    A = an.state_matrix(0.8, 2.0, 0.1, "exact")
    eig = np.linalg.eigvals(A)
    assert np.min(np.abs(eig - (1 - 0.1 / 2.0))) < 1e-12
    assert np.min(np.abs(eig)) < 1e-12  # u_prev does not feed back in the exact form


def test_literal_critical_w_is_root_crossing_minus_one():
    for h, T in [(1.0, 0.1), (1.5, 0.05)]:
        # P_lit(-1) = 0  <=>  2 T h w^2 + (4 h + 2 T) w - 4 = 0
        w_c = max(np.roots([2 * T * h, 4 * h + 2 * T, -4]).real)
        assert an.literal_critical_w(h, T) == pytest.approx(w_c, rel=1e-9)
    assert an.literal_critical_w(1.0, 0.1) * 1.0 == pytest.approx(0.9128, abs=1e-4)


@pytest.mark.parametrize("mode", list(Mode))
@pytest.mark.parametrize("disc", ["exact", "literal"])
@pytest.mark.parametrize("w,h,T", [(None, 1.0, 0.1), (1.2, 1.5, 0.05)])
def test_identified_matrix_equals_hand_built(mode, disc, w, h, T):
    w = TABLE1_W[mode] if w is None else w
    A_id = an.identify_state_matrix(mode, w, h, T, disc)
    np.testing.assert_allclose(A_id, an.state_matrix(w, h, T, disc), rtol=1e-9, atol=1e-10)


def test_controller_trajectory_follows_matrix_power():
    """Run the controller and plant 60 steps from a perturbation; compare with A^k s0."""
    h, T, vp, n = 1.0, 0.1, 25.0, 60
    params = ControllerParams(h_d=h, T=T, discretisation="literal")
    ctrl = Controller(params, vehicle=1)
    gap0 = params.L - params.vehicle_length + h * vp
    gap, v = gap0 + 1.0, vp - 0.2
    for _ in range(n):
        out = ctrl.step(gap, vp - v, v, None, None)
        ctrl.applied(out.u)
        gap, v = gap + T * (vp - v) - T * T / 2 * out.u, v + T * out.u
    s = np.linalg.matrix_power(an.state_matrix(1.45, h, T, "literal"), n) @ np.array([1.0, -0.2, 0.0, 0.0])
    np.testing.assert_allclose([gap - gap0, v - vp, ctrl.u_prev], s[:3], rtol=1e-8)
    assert abs(gap - gap0) > 1e6  # diverged


# ----------------------------------------------------------------- analyze / report


@pytest.fixture(scope="module")
def table1():
    return an.analyze(TABLE1_W, 1.0, 0.1)


def test_analyze_table1_rows(table1):
    r = {row.mode: row for row in table1.rows}
    assert [row.mode for row in table1.rows] == list(Mode)
    assert not r[Mode.CACC1].string_stable and not r[Mode.CACC1].agrees_with_paper
    assert r[Mode.CACC1].sup_ss == pytest.approx(math.sqrt(cacc1_mag2(0.8, 1.0, r[Mode.CACC1].omega_max)), abs=1e-12)
    assert r[Mode.CACC1].sup_ss > 1.01
    for m in (Mode.CACC2, Mode.CACC3, Mode.ACC):
        assert r[m].string_stable and r[m].agrees_with_paper and r[m].sup_ss == 1.0
    assert r[Mode.ACC].rho_literal == pytest.approx(1.67, abs=0.01)
    assert all(row.rho_exact < 1 for row in table1.rows)
    assert [m for m in Mode if r[m].rho_literal > 1] == [Mode.ACC]
    assert all(row.matrix_matches_controller for row in table1.rows)
    assert table1.filter_pole == pytest.approx(0.9)


def test_report_text(table1):
    text = an.format_report(table1)
    assert "Findings:" in text
    assert "CACC1 as configured" in text and "NOT string stable" in text
    assert "(34)" in text and "0.81780" in text
    assert "UNSTABLE" in text and "ACC (rho = 1.6741)" in text
    for mode in Mode:
        assert mode.name in text
