"""The node cores (plant, channel, ECUs) wired frame by frame in one process.

Frames are routed in one total order to every other node, as the hub does; the
run must equal the in-process twin bit for bit. (The same check over real
processes and the real hub is in the integration tests.)
"""

from collections import deque
from pathlib import Path

import pytest

from bus.channel import ChannelCore
from bus.codec import Codec
from ecu.node import EcuCore
from ecusim import build
from ecusim.metrics import trajectory_csv
from ecusim.scenario import load_scenario
from ecusim.twin import run_twin
from plant.node import PlantStepper

ROOT = Path(__file__).resolve().parents[1]


def run_frames(sc, codec):
    plant = PlantStepper(codec, sc)
    chan = ChannelCore(codec, build.channel(sc), sc.platoon.followers)
    ecus = [EcuCore(codec, sc.controller_params(), i) for i in range(1, sc.platoon.followers + 1)]
    nodes = [chan, *ecus]
    frames_seen = 0
    while not plant.done:
        queue = deque((plant, f) for f in plant.begin())
        while queue:
            sender, frame = queue.popleft()
            frames_seen += 1
            if sender is not plant:
                plant.handle(frame)
            for node in nodes:
                if node is not sender:
                    queue.extend((node, f) for f in node.handle(frame))
        assert plant.complete, plant.missing()
        plant.finish()
    return plant.result(), frames_seen


@pytest.mark.parametrize("scenario,update", [
    ("ngsim.yaml", {}),
    ("ngsim-fift.yaml", {}),
    ("ngsim.yaml", {"controller": {"discretisation": "literal"}}),
])
def test_frame_level_run_equals_twin(scenario, update):
    sc = load_scenario(ROOT / "scenarios" / scenario)
    sc = sc.model_copy(update={"duration": 30.0})
    if update:
        sc = sc.model_copy(update={"controller": sc.controller.model_copy(update=update["controller"])})
    codec = Codec.load(sc.dbc)
    twin = run_twin(sc, codec)
    frames, n = run_frames(sc, codec)
    assert trajectory_csv(frames) == trajectory_csv(twin)
    assert (frames.delivered == twin.delivered).all()
    assert frames.events == twin.events
    # per step: 2N sensor frames + leader BSM + sync, 3N ECU frames, deliveries + CHAN_Done
    N = sc.platoon.followers
    assert n == 300 * (2 * N + 2 + 3 * N + 1) + int(twin.delivered.sum())
