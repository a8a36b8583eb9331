"""Controller plug-ins (ecu.plugin, ecusim.controllers) and Ploeg et al.'s CACC (ecu.ploeg), against
hand-computed values and a second method; a test-local plug-in (tests/plugin_probe.py) in the twin,
the frame engine and `ecu-sim up`.

Ploeg with kp = 0.2, kd = 0.7, h = 0.5 s at T = 0.1 s: T/h = 0.2, the filter u(k) = 0.8 u(k-1) + 0.2 (...).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import plugin_probe
import pytest
import yaml

from bus.protocol import FAULT, Mode
from ecu.logic import EcuLogic, FailSafeParams
from ecu.ploeg import Ploeg, PloegParams
from ecu.plugin import V2V, Inputs, PluginSpec
from ecusim import analysis as an
from ecusim import controllers
from ecusim.cli import main
from ecusim.engine import run_frames
from ecusim.scenario import ScenarioError, dump_scenario, load_scenario, parse_scenario
from ecusim.twin import run_twin
from plant.dynamics import integrate

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
P = PloegParams()  # kp = 0.2, kd = 0.7, h = 0.5
T = 0.1


def inputs(d=10.0, rate=0.0, v=20.0, a=0.0, pred=None, k=0):
    """Inputs with d = gap (L = vehicle length); ``pred``: the acceleration in i-1's BSM, or None."""
    return Inputs(k, d, rate, v, a, 0.0, d, {} if pred is None else {1: V2V(pred, 0.0, T)})


# ---- Ploeg by hand --------------------------------------------------------------------------------


def test_defaults_are_plexes():
    assert (P.kp, P.kd, P.h) == (0.2, 0.7, 0.5)


def test_steady_state_at_constant_speed_stays_zero():
    # d = h v = 10 m at 20 m/s: e = 0; range rate 0, a = 0, the predecessor's BSM says 0
    c = Ploeg(P, 2, T)
    for k in range(200):
        out = c.step(inputs(pred=0.0, k=k))
        assert out.u == 0.0 and out.e == 0.0 and out.mode is Mode.CACC2


def test_step_of_the_predecessors_acceleration():
    # e = de = 0 held, u_{i-1} = 1 from step 0: u(k) = 0.8 u(k-1) + 0.2, so u(k) = 1 - 0.8^(k+1)
    c = Ploeg(P, 2, T)
    us = [c.step(inputs(pred=1.0)).u for _ in range(200)]
    assert us[0] == pytest.approx(0.2, abs=1e-15)
    assert us[1] == pytest.approx(0.36, abs=1e-15)
    assert us[2] == pytest.approx(0.488, abs=1e-15)
    assert us[-1] == pytest.approx(1.0, abs=1e-15)  # the DC gain: u -> u_{i-1}


def test_one_step_by_hand():
    # e = 12 - 0.5 * 20 = 2; de = 0.5 - 0.5 * 0.4 = 0.3; u = 0.2 (0.2 * 2 + 0.7 * 0.3 + 1) = 0.322
    out = Ploeg(P, 2, T).step(inputs(d=12.0, rate=0.5, a=0.4, pred=1.0))
    assert out.e == pytest.approx(2.0, abs=1e-15) and out.u == pytest.approx(0.322, abs=1e-15)


def test_missing_frame_degrades_to_feedback_and_state_follows_what_was_sent():
    c = Ploeg(P, 2, T)
    out = c.step(inputs(d=12.0, pred=None))  # e = 2, u_{i-1} taken as 0: u = 0.2 * 0.4 = 0.08
    assert out.mode is Mode.ACC and out.u == pytest.approx(0.08, abs=1e-15)
    c.applied(0.5)  # e.g. the transfer ramp sent 0.5: u(k) = 0.8 * 0.5 + 0.2 * 0.4 = 0.48
    assert c.step(inputs(d=12.0)).u == pytest.approx(0.48, abs=1e-15)
    c.reset()
    assert c.step(inputs()).u == 0.0


def test_closed_loop_step_response_reaches_the_headway_policy():
    # Predecessor and follower at 20 m/s, zero error; from t = 0 the predecessor accelerates at
    # 1 m/s^2 (its BSM carries it one step later). Steady state of the loop: u = 1, so a = 1 and
    # de = dv - h a = 0 needs dv = h = 0.5 m/s, and then u = u + (T/h)(-1 + kp e + 1) needs e = 0.
    c = Ploeg(P, 2, T)
    xp, vp, x, v, u, up_prev = 0.0, 20.0, -(5.0 + 0.5 * 20.0), 20.0, 0.0, None
    for k in range(900):
        gap = xp - x - 5.0
        out = c.step(inputs(d=gap, rate=vp - v, v=v, a=u, pred=up_prev, k=k))
        u = out.u
        xp, vp = integrate(xp, vp, 1.0, T)
        x, v = integrate(x, v, u, T)
        up_prev = 1.0
    assert u == pytest.approx(1.0, abs=1e-6)
    assert out.e == pytest.approx(0.0, abs=1e-6)
    assert vp - v == pytest.approx(0.5, abs=1e-6)


def test_constructor_refuses_a_step_not_shorter_than_h():
    with pytest.raises(ValueError, match="longer than the step"):
        Ploeg(PloegParams(h=0.1), 1, 0.1)


# ---- the analysis: hand forms, a second method ----------------------------------------------------

OM = np.array([1e-3, 0.05, 0.3, 0.48, 1.0, 3.0, 10.0])


def test_ideal_link_gamma_is_one_over_h():
    np.testing.assert_allclose(an.ploeg_gamma(0.2, 0.7, 0.5, OM), 1 / np.sqrt(1 + (0.5 * OM) ** 2), rtol=1e-13)


def test_degraded_gamma_closed_form_and_boundary():
    kp, kd, h, x = 0.2, 0.7, 0.5, OM**2
    mag2 = (kp**2 + kd**2 * x) / ((1 + h**2 * x) * ((kp - x) ** 2 + kd**2 * x))
    np.testing.assert_allclose(an.ploeg_gamma(kp, kd, h, OM, link=False) ** 2, mag2, rtol=1e-12)
    # h >= sqrt(2/kp) (kd^2 = 0.49 >= 2 kp = 0.4)
    assert an.ploeg_min_headway(kp, kd, T, "ideal", link=False) == pytest.approx(math.sqrt(10.0), rel=1e-6)


def test_sampled_polynomial_is_the_loops_characteristic_polynomial():
    num, den = an.ploeg_polynomials(0.2, 0.7, 0.5, T)
    A = an.ploeg_state_matrix(0.2, 0.7, 0.5, T)
    np.testing.assert_allclose(np.poly(A), den / den[0], atol=1e-12)
    np.testing.assert_allclose(an.identify_ploeg_matrix(0.2, 0.7, 0.5, T), A, atol=1e-12)
    assert np.polyval(num, 1.0) == pytest.approx(np.polyval(den, 1.0))  # Gamma(1) = 1
    # for a small T the poles z = e^{sT} of the continuous loop's: s = -1/h and s^2 + kd s + kp = 0
    # (forward Euler is first order: log(z)/T = s + O(T))
    s = np.concatenate(([-2.0], np.roots([1.0, 0.7, 0.2])))
    z = np.linalg.eigvals(an.ploeg_state_matrix(0.2, 0.7, 0.5, 0.001))
    np.testing.assert_allclose(np.sort_complex(np.log(z) / 0.001), np.sort_complex(s), rtol=5e-3)


@pytest.mark.parametrize("link", [True, False])
@pytest.mark.parametrize("period_steps", [20, 100, 400])
def test_sampled_gamma_matches_a_sinusoid_through_controller_and_plant(link, period_steps):
    # u_{i-1}(k) = sin(omega k T) through the real Ploeg and plant.dynamics; after the transient
    # (|poles| <= 0.967 per step), the ratio of the followers' first harmonics over whole periods
    om = 2 * math.pi / (period_steps * T)
    c = Ploeg(P, 2, T)
    xp, vp, x, v, u, up_prev = 0.0, 20.0, -15.0, 20.0, 0.0, 0.0
    n0, n = 2000, 4 * max(period_steps, 100)
    acc = complex(0.0)
    ref = complex(0.0)
    for k in range(n0 + n):
        up = math.sin(om * k * T)
        u = c.step(inputs(d=xp - x - 5.0, rate=vp - v, v=v, a=u, pred=up_prev if link else None, k=k)).u
        xp, vp = integrate(xp, vp, up, T)
        x, v = integrate(x, v, u, T)
        up_prev = up
        if k >= n0:
            acc += u * complex(math.cos(om * k * T), -math.sin(om * k * T))
            ref += up * complex(math.cos(om * k * T), -math.sin(om * k * T))
    measured = abs(acc) / abs(ref)
    assert measured == pytest.approx(float(an.ploeg_gamma_sampled(0.2, 0.7, 0.5, T, om, link)), rel=1e-7)


def test_analysis_of_the_defaults():
    r = an.analyze_ploeg(0.2, 0.7, 0.5, T)
    assert r.matrix_matches_controller and r.rho < 1.0 and r.filter_pole == pytest.approx(0.8)
    assert r.row("ideal").string_stable and r.row("sampled").string_stable
    assert not r.row("delay").string_stable  # a pure V2V delay of T needs h >= 0.538 s
    assert 0.5 < r.row("delay").min_headway < 0.6
    assert not r.row("sampled", False).string_stable  # without the BSM: h >= sqrt(10) s


def test_analyze_command(capsys, tmp_path):
    assert main(["analyze", str(ROOT / "scenarios" / "ngsim-ploeg.yaml")]) == 0
    text = capsys.readouterr().out
    assert "Ploeg et al. (2011)" in text and "CACC2, sampled, as implemented" in text
    path = _scenario(tmp_path, {"type": "plugin_probe:Probe"})
    assert main(["analyze", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no analysis for controller type plugin_probe:Probe" in err


# ---- loading: names, errors, entry points -----------------------------------------------------------


def _doc(controller, **top):
    data = yaml.safe_load((ROOT / "scenarios" / "ngsim.yaml").read_text())
    data["leader"]["profile"] = str(ROOT / "scenarios" / "data" / "ngsim_i80_leader.csv")
    data["dbc"] = str(ROOT / "dbc" / "platoon.dbc")
    data["duration"] = 20.0
    data["controller"] = controller
    data.update(top)
    return data


def _scenario(tmp_path, controller, **top):
    path = tmp_path / "sc.yaml"
    path.write_text(yaml.safe_dump(_doc(controller, **top)))
    return path


@pytest.mark.parametrize("controller,message", [
    ({"type": "no_such_module_xyz:C"}, "controller.type: no_such_module_xyz:C: cannot import module"),
    ({"type": "plugin_probe:Nothing"}, "controller.type: plugin_probe:Nothing: module 'plugin_probe' has no"),
    ({"type": "plugin_probe:dataclasses"}, "controller.type: plugin_probe:dataclasses: is a module, not a class"),
    ({"type": "plugin_probe:ProbeParams"}, "does not implement the LongitudinalController protocol"),
    ({"type": "os:path"}, "'os' is a standard-library module, not a controller plug-in"),
    ({"type": "no-such-name"}, "controller.type: unknown controller 'no-such-name'"),
    ({"type": "ploeg", "params": {"kp": 0}}, "controller.params: kp: Input should be greater than 0"),
    ({"type": "ploeg", "params": {"kq": 1}}, "controller.params: kq: unknown key"),
    ({"type": "ploeg", "params": {"h": 0.1}}, "controller: ploeg cannot be built with T = 0.1 s: h = 0.1 s"),
    ({"type": "ploeg", "policy": "fift"}, "controller: policy: only for type cacc-dift, not ploeg"),
    ({"type": "ploeg", "h_d": 2.0}, "controller: h_d: ploeg has a time headway of its own"),
    ({"params": {"kp": 1}}, "controller.params: cacc-dift takes its parameters as the keys"),
    ({"type": "plugin_probe:Probe", "params": {"q": 1}}, "controller.params: TypeError: ProbeParams.__init__() got an"),
])
def test_loading_errors_are_one_line(controller, message):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(_doc(controller), ROOT)
    text = str(info.value)
    assert len(text.splitlines()) == 1 and message in text, text


def test_dumped_scenario_loads_again():
    # a run folder's scenario.yaml lists every key, the CACC-DIFT ones at their defaults too
    sc = load_scenario(ROOT / "scenarios" / "ngsim-ploeg.yaml")
    again = parse_scenario(yaml.safe_load(dump_scenario(sc)), ROOT)
    assert again == sc and again.controller.headway == 0.5 and again.controller.label == "PLOEG"


def test_entry_point_resolves(tmp_path, monkeypatch):
    dist = tmp_path / "probe_controllers-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: probe-controllers\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[ecusim.controllers]\nprobe-ep = plugin_probe:Probe\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    sc = parse_scenario(_doc({"type": "probe-ep", "params": {"k2": 0.0}}, duration=2.0), ROOT)
    assert controllers.load("probe-ep").__name__ == "Probe"
    assert run_twin(sc).mode.shape == (20, 10)


# ---- a test-local plug-in through the fail-safe, the twin, the frame engine and `up` ----------------


def test_plugin_is_reset_on_fault_and_told_what_was_sent():
    spec = controllers.spec("plugin_probe:Probe", {}, T, 0.0)
    assert isinstance(spec, PluginSpec)
    ecu = EcuLogic(spec, FailSafeParams(sensor_timeout_s=0.2), 2)
    probe = ecu.ctrl.ctrl
    assert isinstance(probe, plugin_probe.Probe)
    ego = (0.0, 10.0, 0.0)
    # step 0: no BSM yet; step 1: both delivered (the probe gives no mode: the links that came)
    assert ecu.step(0, (10.0, 0.0, 1), ego, None, None).mode == Mode.ACC
    assert ecu.step(1, (10.0, 0.0, 1), ego, 0.0, 0.0, {1: V2V(0.0, 5.0, T), 2: V2V(0.0, 20.0, T)}).mode == Mode.CACC1
    # radar lost: held for 2 steps (0.2 s), then FAULT, entered once
    modes = [ecu.step(k, None, ego, None, None).mode for k in range(2, 6)]
    assert modes == [Mode.ACC, Mode.ACC, FAULT, FAULT] and probe.resets == 1
    assert len(probe.sent) == 6 and probe.sent[-1] == ecu.u_sent  # applied() after every step, FAULT too


def test_dift_as_a_plugin_equals_the_builtin(tmp_path):
    # the plug-in path adds nothing: CACC-DIFT behind it gives the built-in's trajectory, bit for bit
    builtin = run_twin(parse_scenario(_doc({}), ROOT))
    plugged = run_twin(parse_scenario(_doc({"type": "plugin_probe:DiftPlugin"}), ROOT))
    for f in ("x", "v", "a", "mode", "alpha", "beta"):
        assert np.array_equal(getattr(builtin, f), getattr(plugged, f)), f


def test_plugin_twin_equals_frame_engine_through_faults():
    # an outage, a restart and a radar dropout: the twin hands frames (positions too) between
    # its fast path and the frame engine
    sc = parse_scenario(_doc({"type": "plugin_probe:Probe"}, faults=[
        {"kind": "v2v_blackout", "start": 3.0, "duration": 1.0},
        {"kind": "ecu_restart", "vehicle": 4, "start": 6.0, "duration": 1.0},
        {"kind": "radar_dropout", "vehicle": 6, "start": 9.0, "duration": 1.0}]), ROOT)
    a, b = run_twin(sc), run_frames(sc)
    for f in ("x", "v", "a", "mode", "alpha", "beta"):
        assert np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True), f
    assert a.events == b.events


def test_plugin_up_equals_twin(tmp_path, no_orphans):
    path = _scenario(tmp_path, {"type": "plugin_probe:Probe", "params": {"k2": 0.05}})
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), str(ROOT), os.environ.get("PYTHONPATH", "")])}

    def cli(*args):
        proc = subprocess.run([sys.executable, "-m", "ecusim.cli", *args, str(path), "--out", str(tmp_path / args[0]),
                               "--no-figures"], capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
        assert proc.returncode == 0, proc.stderr
        return (tmp_path / args[0] / "trajectory.csv").read_bytes()

    assert cli("up", "--port", "0", "--quiet") == cli("twin")
