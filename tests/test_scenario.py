"""Scenario loading: the shipped scenarios are valid; every kind of bad scenario gives one clear line, exit 2."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from ecu.controller import Mode
from ecusim import params
from ecusim.scenario import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"


def test_ngsim_scenarios_load():
    dift = load_scenario(NGSIM)
    fift = load_scenario(ROOT / "scenarios" / "ngsim-fift.yaml")
    assert dift.controller.policy == "dift" and fift.controller.policy == "fift"
    for sc in (dift, fift):
        assert sc.platoon.followers == 9 and sc.dt == 0.1 and sc.duration == 240.0
        p = params.controller_params(sc)
        assert p.w == {Mode.CACC1: 0.8, Mode.CACC2: 0.8, Mode.CACC3: 0.9, Mode.ACC: 1.45}
        assert p.h_d == 1.0 and p.L == 5.0
        assert sc.leader.profile.is_file() and sc.dbc.is_file()


def _write(tmp_path, data, name="bad.yaml"):
    base = yaml.safe_load(NGSIM.read_text())
    base["leader"]["profile"] = str(ROOT / "scenarios" / "data" / "ngsim_i80_leader.csv")
    base["dbc"] = str(ROOT / "dbc" / "platoon.dbc")
    for dotted, value in data.items():
        node = base
        *parents, last = dotted.split(".")
        for p in parents:
            node = node[p]
        if value is _DELETE:
            del node[last]
        else:
            node[last] = value
    path = tmp_path / name
    path.write_text(yaml.safe_dump(base))
    return path


_DELETE = object()

BAD = [
    ({"platoon.colour": "red"}, "platoon.colour: unknown key"),
    ({"controller.h_d": "fast"}, "controller.h_d: Input should be a valid number"),
    ({"controller.h_d": -1.0}, "controller.h_d: Input should be greater than or equal to 0.1"),
    ({"platoon.followers": 100}, "platoon.followers: Input should be less than or equal to 63"),
    ({"controller.policy": "mpc"}, "controller.policy: Input should be 'dift' or 'fift'"),
    ({"channel.loss": {"model": "bernoulli", "loss_1hop": 1.5}}, "channel.loss.loss_1hop: Input should be less than or equal to 1"),
    ({"channel.loss": {"model": "teleport"}}, "channel.loss: Input tag 'teleport'"),
    ({"channel.outages": [{"start": 1.0, "duration": 2.0, "src": 3, "dst": 7}]}, "channel.outages.0: no V2V link 3 -> 7"),
    ({"leader.profile": "nowhere.csv"}, "leader.profile: file not found"),
]


@pytest.mark.parametrize("change,expected", BAD, ids=[e for _, e in BAD])
def test_bad_scenario_names_the_key(tmp_path, change, expected):
    path = _write(tmp_path, change)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(str(path))
    assert expected in msg


def test_not_yaml_and_not_a_mapping(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("platoon: [1, 2\n")
    with pytest.raises(ScenarioError, match="not valid YAML at line"):
        load_scenario(p)
    p.write_text("- just\n- a list\n")
    with pytest.raises(ScenarioError, match="must be a mapping"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="cannot read scenario"):
        load_scenario(tmp_path / "missing.yaml")


def test_cli_bad_scenario_one_line_exit_2(tmp_path):
    path = _write(tmp_path, {"controller.w.ACC": 0})
    proc = subprocess.run([sys.executable, "-m", "ecusim.cli", "twin", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "controller.w.ACC: Input should be greater than or equal to 0.01" in lines[0]


def test_cli_duration_longer_than_profile(tmp_path):
    path = _write(tmp_path, {"duration": 1000.0})
    proc = subprocess.run([sys.executable, "-m", "ecusim.cli", "twin", str(path), "--out", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"ecu-sim: error: {path}: duration: 1000.0 s is longer than the leader profile (240.0 s)"]
    assert not (tmp_path / "run").exists()


def test_cli_too_many_followers_for_dbc(tmp_path):
    path = _write(tmp_path, {"platoon.followers": 40})
    proc = subprocess.run([sys.executable, "-m", "ecusim.cli", "twin", str(path)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "platoon.followers: 40 followers" in proc.stderr and "Traceback" not in proc.stderr
