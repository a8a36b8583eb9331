"""Plant core: ideal dynamics, sensors, and the NGSIM leader replay."""

import hashlib
from pathlib import Path

import numpy as np
import pytest

from plant.core import PlantCore
from plant.dynamics import integrate
from plant.leader import LeaderProfile, ProfileError
from plant.node import PlantStepper
from plant.sensors import radar

ROOT = Path(__file__).resolve().parents[1]

DATA = Path(__file__).resolve().parents[1] / "scenarios" / "data"


def test_integrate_constant_acceleration():
    # x = x0 + v0 t + a t^2 / 2 exactly for piecewise-constant a (eqs. 1-2)
    x, v = 0.0, 10.0
    for _ in range(10):
        x, v = integrate(x, v, 2.0, 0.1)
    assert x == pytest.approx(10.0 * 1.0 + 0.5 * 2.0 * 1.0 ** 2, abs=1e-12)
    assert v == pytest.approx(12.0, abs=1e-12)


def test_radar_is_bumper_gap_and_relative_speed():
    assert radar(100.0, 12.0, 80.0, 10.0, 5.0) == (15.0, 2.0)


def test_data_file_is_the_documented_one():
    csv = DATA / "ngsim_i80_leader.csv"
    readme = (DATA / "README.md").read_text()
    digest = hashlib.sha256(csv.read_bytes()).hexdigest()
    assert digest in readme  # the provenance travels with the data and names this exact file


def test_ngsim_profile_matches_its_provenance():
    p = LeaderProfile.load(DATA / "ngsim_i80_leader.csv")
    # README: 2401 samples at 0.1 s, 240 s, speeds 4.11..11.63 m/s, 2082.5 m covered
    assert len(p.v) == 2401 and p.dt == 0.1 and p.duration == pytest.approx(240.0)
    assert p.v[0] == pytest.approx(11.63) and p.v.min() == pytest.approx(4.11, abs=0.005) and p.v.max() == pytest.approx(11.63)
    assert p.x[-1] == pytest.approx(2082.5, abs=0.1)


def test_leader_replay_reproduces_profile():
    # Integrating u0(k) = (v[k+1] - v[k]) / dt with the ideal dynamics reproduces the
    # recorded speeds and the trapezoidal positions of the file (rounded there to 1 mm).
    p = LeaderProfile.load(DATA / "ngsim_i80_leader.csv")
    plant = PlantCore([0.0], [p.v[0]], p.commands(), p.dt, 5.0)
    xs, vs = [0.0], [p.v[0]]
    for _ in range(len(p.v) - 1):
        plant.advance([])
        xs.append(plant.x[0])
        vs.append(plant.v[0])
    assert np.max(np.abs(np.array(vs) - p.v)) < 1e-9
    assert np.max(np.abs(np.array(xs) - p.x)) < 0.01


def test_plant_advances_followers_with_their_commands():
    plant = PlantCore([0.0, -20.0], [10.0, 10.0], [0.0, 0.0], 0.1, 5.0)
    assert plant.radar(1) == (15.0, 0.0)
    plant.advance([1.0])
    assert plant.x == pytest.approx([1.0, -20.0 + 1.0 + 0.005])
    assert plant.v == pytest.approx([10.0, 10.1])
    assert plant.k == 1


@pytest.mark.parametrize("text,msg", [
    ("a,b\n1,2\n", "needs columns t_s, x_m, v_mps"),
    ("t_s,x_m,v_mps\n0,0,1\n0.1,0,x\n", "non-numeric"),
    ("t_s,x_m,v_mps\n0,0,1\n0.1,0,1\n0.3,0,1\n", "fixed step"),
    ("t_s,x_m,v_mps\n0,0,1\n", "at least 2 samples"),
    ("t_s,x_m,v_mps\n0,0,1\n0.1,0,-1\n", "finite and in 0..70"),
])
def test_bad_profiles(tmp_path, text, msg):
    f = tmp_path / "p.csv"
    f.write_text(text)
    with pytest.raises(ProfileError, match=msg):
        LeaderProfile.load(f)
    with pytest.raises(ProfileError, match="cannot read"):
        LeaderProfile.load(tmp_path / "none.csv")


# ---- actuator limits and standstill (issue: hostile input, item 3) --------------------------

def test_a_braking_vehicle_stops_at_standstill_instead_of_rolling_back():
    from plant.dynamics import integrate_forward

    # v = 1 m/s, u = -4 m/s^2, T = 0.5 s: stops after 0.25 s, having covered v^2 / (2|u|) = 0.125 m
    assert integrate_forward(10.0, 1.0, -4.0, 0.5) == (10.125, 0.0)
    assert integrate_forward(10.0, 0.0, -2.0, 0.1) == (10.0, 0.0)  # at standstill it stays
    # while it does not reach standstill it is eqs. 1-2 exactly: 10 + 0.1 * 1 - 0.005 * 4
    assert integrate_forward(10.0, 1.0, -4.0, 0.1) == (10.0 + 0.1 - 0.02, 1.0 - 0.4)


def test_commands_are_clamped_to_the_actuator_limits():
    from bus.codec import Codec
    from ecusim import params, testing

    sc = testing.scenario(ROOT / "scenarios" / "ngsim.yaml", duration=1.0, platoon={"followers": 2})
    p = params.plant_params(sc)
    assert (p.accel_min, p.accel_max) == (-9.0, 3.0)
    st = PlantStepper(Codec.load(sc.dbc), p)
    st.begin()
    st.take_command(1, 20.0, True, 0)  # far above +3
    st.take_command(2, -30.0, True, 0)  # far below -9
    st.status_seen, st.chan_done = 2, True
    st.finish()
    assert st.record.A[0, 1:].tolist() == [3.0, -9.0]
    assert st.recording().u[0, 1:].tolist() == [20.0, -30.0]  # what was commanded stays visible
    assert [(e["vehicle"], e["command"], e["applied"]) for e in st.events if e["event"] == "accel_limited"] == \
        [(1, 20.0, 3.0), (2, -30.0, -9.0)]
