"""The pure CACC-DIFT controller against hand-computed values (Table 1, h_d = 1 s, L = 5 m, T = 0.1 s).

With vehicle_length = L = 5 m the spacing error is e = gap - h_d v.
"""

import math

import pytest

from ecu.controller import Controller, ControllerParams, Mode
from plant.dynamics import integrate

P = ControllerParams()  # Table 1, exact discretisation, DIFT
LITERAL = ControllerParams(discretisation="literal")
FIFT = ControllerParams(policy="fift")


def test_mode_table():
    assert Mode.from_links(1, 1) is Mode.CACC1
    assert Mode.from_links(1, 0) is Mode.CACC2
    assert Mode.from_links(0, 1) is Mode.CACC3
    assert Mode.from_links(0, 0) is Mode.ACC
    assert [(m.alpha, m.beta) for m in Mode] == [(1, 1), (1, 0), (0, 1), (0, 0)]


def test_acc_exact():
    # e = 12 - 10 = 2; u = (1.45^2 * 2 + 1.45 * 0.5) / (1 + 1.45) = 4.93 / 2.45
    out = Controller(P, 2).step(gap=12.0, range_rate=0.5, v=10.0, a_pred1=None, a_pred2=None)
    assert out.mode is Mode.ACC and (out.alpha, out.beta) == (0, 0)
    assert out.e == pytest.approx(2.0)
    assert out.u == pytest.approx(4.93 / 2.45, abs=1e-12)


def test_cacc1_exact():
    # filters: u_ff1 = 0.1 * 1.0 = 0.1, u_ff2 = 0.1 * -0.5 = -0.05; e = 0, dv = 0
    # u = 0.05 / (1 + 0.8)
    out = Controller(P, 3).step(10.0, 0.0, 10.0, a_pred1=1.0, a_pred2=-0.5)
    assert out.mode is Mode.CACC1 and (out.alpha, out.beta) == (1, 1)
    assert out.u == pytest.approx(0.05 / 1.8, abs=1e-12)


def test_cacc2_exact():
    # u_ff1 = 0.2; e = 11 - 10 = 1; u = (0.64 * 1 + 0.8 * -0.2 + 0.2) / 1.8 = 0.68 / 1.8
    out = Controller(P, 2).step(11.0, -0.2, 10.0, a_pred1=2.0, a_pred2=None)
    assert out.mode is Mode.CACC2
    assert out.u == pytest.approx(0.68 / 1.8, abs=1e-12)


def test_cacc3_exact():
    # w = 0.9 for CACC3; u_ff2 = 0.1; u = 0.1 / 1.9
    out = Controller(P, 4).step(10.0, 0.0, 10.0, a_pred1=None, a_pred2=1.0)
    assert out.mode is Mode.CACC3 and (out.alpha, out.beta) == (0, 1)
    assert out.u == pytest.approx(0.1 / 1.9, abs=1e-12)


def test_literal_eq19_uses_previous_command():
    c = Controller(LITERAL, 2)
    # step 1: u(k-1) = 0 -> u = 1.45^2 * 2 + 1.45 * 0.5 = 4.93
    u1 = c.step(12.0, 0.5, 10.0, None, None).u
    assert u1 == pytest.approx(4.93, abs=1e-12)
    # step 2, same inputs: u = 4.205 + 1.45 * (0.5 - 1.0 * 4.93) = -2.2185
    u2 = c.step(12.0, 0.5, 10.0, None, None).u
    assert u2 == pytest.approx(-2.2185, abs=1e-12)


def test_applied_feeds_literal_recursion():
    c = Controller(LITERAL, 2)
    c.step(12.0, 0.5, 10.0, None, None)
    c.applied(1.0)  # e.g. the vehicle received a saturated command
    # u = 4.205 + 1.45 * (0.5 - 1.0) = 3.48
    assert c.step(12.0, 0.5, 10.0, None, None).u == pytest.approx(3.48, abs=1e-12)


def test_switch_sequence_keeps_filter_state():
    c = Controller(P, 3)
    seq = []
    # CACC1 with both at 1 m/s^2: ff1 = ff2 = 0.1 -> u = 0.2 / 1.8
    seq.append(c.step(10.0, 0.0, 10.0, 1.0, 1.0))
    # i-1 lost: CACC3; ff1 = 0.1 + 0.1 (-0.1) = 0.09, ff2 = 0.1 + 0.1 (-0.1 + 1) = 0.19 -> u = 0.28 / 1.9
    seq.append(c.step(10.0, 0.0, 10.0, None, 1.0))
    # both lost: ACC; filters decay: ff1 = 0.081, ff2 = 0.171 -> u = 0.252 / 2.45
    seq.append(c.step(10.0, 0.0, 10.0, None, None))
    # both back with a = 0: CACC1; ff1 = 0.0729, ff2 = 0.1539 -> u = 0.2268 / 1.8
    seq.append(c.step(10.0, 0.0, 10.0, 0.0, 0.0))
    assert [o.mode for o in seq] == [Mode.CACC1, Mode.CACC3, Mode.ACC, Mode.CACC1]
    expected = [0.2 / 1.8, 0.28 / 1.9, 0.252 / 2.45, 0.2268 / 1.8]
    for o, u in zip(seq, expected):
        assert o.u == pytest.approx(u, abs=1e-12)


def test_vehicle1_has_two_modes_only():
    c = Controller(P, 1)
    assert c.step(10.0, 0.0, 10.0, 1.0, 5.0).mode is Mode.CACC2  # a_pred2 ignored: no vehicle -1
    assert c.step(10.0, 0.0, 10.0, None, 5.0).mode is Mode.ACC
    modes = {c.step(10.0, 0.0, 10.0, a1, a2).mode for a1 in (None, 0.0) for a2 in (None, 0.0)}
    assert modes == {Mode.CACC2, Mode.ACC}


def test_fift_degrades_to_acc_on_any_loss():
    c = Controller(FIFT, 3)
    assert c.step(10.0, 0.0, 10.0, 1.0, 1.0).mode is Mode.CACC1
    out = c.step(10.0, 0.0, 10.0, 1.0, None)
    assert out.mode is Mode.ACC and (out.alpha, out.beta) == (0, 0)
    # filters got no input: ff1 = 0.1 * 0.9 = 0.09, ff2 = 0.09 -> u = 0.18 / 2.45
    assert out.u == pytest.approx(0.18 / 2.45, abs=1e-12)
    c1 = Controller(FIFT, 1)
    assert c1.step(10.0, 0.0, 10.0, 1.0, None).mode is Mode.CACC2
    assert c1.step(10.0, 0.0, 10.0, None, None).mode is Mode.ACC


def _follow_constant_speed(params, mode, e0=1.0, seconds=30.0):
    """One follower behind a predecessor at constant speed 10 m/s, starting with spacing error e0.

    For CACC modes the predecessors broadcast a = 0 on the links the mode uses.
    Returns the spacing-error history.
    """
    c = Controller(params, 3)
    T, v_p = params.T, 10.0
    x_p, x, v = 0.0, -(params.L + params.h_d * 10.0 + e0), 10.0
    a1 = 0.0 if mode.alpha else None
    a2 = 0.0 if mode.beta else None
    errors = []
    for _ in range(int(seconds / T)):
        gap = x_p - x - params.vehicle_length
        out = c.step(gap, v_p - v, v, a1, a2)
        assert out.mode is mode
        errors.append(out.e)
        if not math.isfinite(out.u) or abs(out.e) > 1e6:
            break
        x, v = integrate(x, v, out.u, T)
        x_p += T * v_p
    return errors


@pytest.mark.parametrize("mode", list(Mode))
def test_exact_discretisation_is_stable_in_every_mode(mode):
    errors = _follow_constant_speed(P, mode)
    assert abs(errors[0]) == pytest.approx(1.0)
    assert abs(errors[-1]) < 1e-3
    assert max(abs(e) for e in errors) <= 1.0 + 1e-9


def test_literal_acc_diverges():
    # w h_d = 1.45 > 1: the literal eq. (19) recursion u(k) = ... - w h_d u(k-1) amplifies.
    errors = _follow_constant_speed(LITERAL, Mode.ACC, seconds=20.0)
    assert max(abs(e) for e in errors) > 1e3


def test_literal_cacc1_converges():
    # w h_d = 0.8 < 1: the literal recursion is stable for CACC1 (and CACC2/CACC3 with 0.8/0.9).
    for mode in (Mode.CACC1, Mode.CACC2, Mode.CACC3):
        errors = _follow_constant_speed(LITERAL, mode, seconds=60.0)
        assert abs(errors[-1]) < 1e-2


def test_params_validation():
    with pytest.raises(ValueError, match="h_d"):
        ControllerParams(h_d=0.0)
    with pytest.raises(ValueError, match="policy"):
        ControllerParams(policy="mpc")
    with pytest.raises(ValueError):
        Controller(P, 0)
