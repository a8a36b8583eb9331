"""``channel.loss: {model: trace, path: FILE}``: a recorded loss pattern replayed exactly."""

import textwrap
from pathlib import Path

import pytest

from bus.protocol import Mode
from ecusim.scenario import ScenarioError, load_scenario
from ecusim.twin import run_twin

ROOT = Path(__file__).resolve().parents[1]


def _scenario(tmp_path: Path, trace: str, extra: str = "") -> Path:
    (tmp_path / "trace.csv").write_text(trace)
    path = tmp_path / "trace.yaml"
    path.write_text(textwrap.dedent(f"""\
        name: trace
        dt: 0.1
        duration: 3.0
        platoon: {{followers: 3}}
        leader: {{profile: {ROOT / "scenarios" / "data" / "ngsim_i80_leader.csv"}}}
        dbc: {ROOT / "dbc" / "platoon.dbc"}
        channel:
          loss: {{model: trace, path: trace.csv{extra}}}
        """))
    return path


def test_trace_drops_exactly_the_listed_links(tmp_path):
    # link 1 -> 2 lost at steps 10 and 11, link 0 -> 2 at step 11: follower 2 is CACC3 at 11
    # (it has only the i-2 frame of step 10), ACC at 12 (nothing of step 11), CACC1 again at 13
    sc = load_scenario(_scenario(tmp_path, "step,src,dst,delivered\n10,1,2,0\n11,1,2,0\n11,0,2,0\n"))
    r = run_twin(sc)
    links = r.links
    lost = {(k, links[j]) for k, j in zip(*(~r.delivered).nonzero(), strict=True)}
    assert lost == {(10, (1, 2)), (11, (1, 2)), (11, (0, 2))}
    assert [Mode(m).name for m in r.mode[10:14, 2]] == ["CACC1", "CACC3", "ACC", "CACC1"]
    assert (r.mode[:, 3] == Mode.CACC1).sum() == len(r.t) - 1  # vehicle 3 is untouched (ACC only at step 0)


def test_trace_default_false_drops_everything_not_listed(tmp_path):
    sc = load_scenario(_scenario(tmp_path, "step,src,dst,delivered\n5,0,1,1\n", ", default: false"))
    r = run_twin(sc)
    assert int(r.delivered.sum()) == 1 and bool(r.delivered[5, 0])


def test_trace_file_errors_are_one_line(tmp_path):
    with pytest.raises(ScenarioError, match=r"channel\.loss\.path: file not found"):
        path = _scenario(tmp_path, "step,src,dst,delivered\n")
        path.write_text(path.read_text().replace("trace.csv", "nope.csv"))
        load_scenario(path)
    sc = load_scenario(_scenario(tmp_path, "step,src,dst,delivered\n1,2,3\n"))
    with pytest.raises(ScenarioError, match=r"channel\.loss\.path: .*trace\.csv"):
        run_twin(sc)
