"""The misbehaviour detector (ecu/misbehaviour.py) on a platoon pair integrated by hand (eqs. 1-2),
its frames quantised as the DBC carries them (0.01 m, 0.01 m/s, 0.001 m/s^2)."""

import numpy as np
import pytest

from ecu.misbehaviour import DetectorParams, MisbehaviourDetector

T, LENGTH = 0.1, 5.0


def q(x, step):
    return round(x / step) * step


def pair(steps, seed=0):
    """Predecessor and follower states (x, v) and accelerations over ``steps`` steps: random
    accelerations held per step, the follower 20 m behind, both well above standstill."""
    rng = np.random.default_rng(seed)
    a1 = rng.uniform(-2.0, 1.5, steps)
    a2 = rng.uniform(-2.0, 1.5, steps)
    x1, v1, x2, v2 = [30.0], [20.0], [5.0], [20.0]
    for k in range(steps - 1):
        x1.append(x1[-1] + T * v1[-1] + 0.5 * T * T * a1[k])
        v1.append(v1[-1] + T * a1[k])
        x2.append(x2[-1] + T * v2[-1] + 0.5 * T * T * a2[k])
        v2.append(v2[-1] + T * a2[k])
    return np.array(x1), np.array(v1), a1, np.array(x2), np.array(v2), a2


def run(steps=400, accel_lie=None, position_lie=None, lost=(), params=DetectorParams()):
    """The detector's verdicts for steps 1..steps-1; ``accel_lie`` / ``position_lie``:
    (first step, last step, offset) of a falsified BSM (the BSM of step k-1 is received at k)."""
    x1, v1, a1, x2, v2, a2 = pair(steps)
    det = MisbehaviourDetector(params)
    out = {}
    for k in range(steps):
        radar = (q(x1[k] - x2[k] - LENGTH, 0.01), q(v1[k] - v2[k], 0.01))
        bsm = None
        if k > 0 and k not in lost:
            pos, acc = q(x1[k - 1], 0.01), q(a1[k - 1], 0.001)
            if accel_lie and accel_lie[0] <= k - 1 <= accel_lie[1]:
                acc += accel_lie[2]
            if position_lie and position_lie[0] <= k - 1 <= position_lie[1]:
                pos += position_lie[2]
            bsm = (pos, acc)
        out[k] = det.observe(k, radar, q(x2[k], 0.01), q(a2[k - 1], 0.001) if k else 0.0, bsm)
    return out


def test_an_honest_predecessor_is_never_distrusted():
    v = run(2000, lost=set(range(300, 2000, 7)))  # lost BSMs break the window's telescoping
    assert all(x.trusted for x in v.values())
    ra = [x.r_a for x in v.values() if x.r_a is not None]
    rx = [x.r_x for x in v.values() if x.r_x is not None]
    # quantisation only: positions and ranges to 0.01 m (|r_x| <= 1.5 x 0.01 m); a window mean of
    # range-rate differences of 0.01 m/s over 10 steps of 0.1 s, lost steps breaking the sum
    assert max(map(abs, rx)) <= 0.015 + 1e-9
    assert max(map(abs, ra)) < 0.1


def test_a_false_acceleration_is_distrusted_at_the_third_false_bsm():
    # +2 m/s^2 from the BSM of step 100 (received at 101): the window mean of 10 residuals passes
    # 0.5 m/s^2 with 3 false ones (0.6 +- quantisation), not with 2 (0.4)
    v = run(accel_lie=(100, 199, 2.0))
    first = min(k for k, x in v.items() if not x.trusted)
    assert first == 103 and v[first].changed
    # trusted again once the window holds at most 2 false residuals (the BSM of step 199 is the
    # last false one, received at 200: at 208 only those of 198, 199 remain) and 20 consistent steps
    back = min(k for k, x in v.items() if k > first and x.trusted)
    assert back == 208 + 20 - 1 and v[back].changed


def test_a_false_position_is_distrusted_at_once():
    v = run(position_lie=(50, 60, 1.5))
    assert min(k for k, x in v.items() if not x.trusted) == 51


@pytest.mark.parametrize("lie", [0.3, -0.3])
def test_a_small_lie_below_the_tolerance_is_not_flagged(lie):
    # 0.3 m/s^2 is below the 0.5 m/s^2 tolerance: the detector trades small lies for no false alarm
    assert all(x.trusted for x in run(accel_lie=(100, 300, lie)).values())


def test_parameters_are_checked():
    with pytest.raises(ValueError):
        DetectorParams(window=0)
    with pytest.raises(ValueError):
        DetectorParams(accel_tol_mps2=0)
