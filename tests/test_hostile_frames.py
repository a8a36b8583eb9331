"""Hostile frames: no frame ends a run or crashes a node.

Any ID, any DLC, any payload handed to any node's frame core: no exception, and a frame whose
length is not the DBC's for its ID is refused and counted (summary.json ``refused_frames``),
so it changes nothing else. Over the real processes and the real hub, malformed frames sent
by an outside client during a lockstep run leave the run complete and equal to the twin.
"""

import json
import socket
from pathlib import Path

import can
import yaml
from conftest import up_while
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus.channel import ChannelCore
from bus.codec import Codec
from bus.factory import BusSpec, open_bus
from ecu.node import EcuCore
from ecusim import params, testing
from ecusim.engine import FrameEngine
from ecusim.metrics import trajectory_csv
from ecusim.twin import run_twin
from plant.node import PlantStepper

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"
SC = testing.scenario(NGSIM, duration=2.0, platoon={"followers": 3})
CODEC = Codec.load(SC.dbc)


def _cores() -> tuple[EcuCore, ChannelCore, PlantStepper]:
    ecu = EcuCore(CODEC, params.controller_params(SC), 2)
    chan = ChannelCore(CODEC, params.channel(SC), SC.platoon.followers)
    plant = PlantStepper(CODEC, params.plant_params(SC))
    return ecu, chan, plant


_ECU, _CHAN, _PLANT = _cores()
IDS = sorted(set(_ECU.listen) | set(_CHAN.listen) | set(_PLANT.listen))

#: a frame with one of the nodes' IDs (or any 11-bit ID), any DLC 0-8, any bytes, any flags
FRAMES = st.builds(
    lambda fid, data, ext, remote: can.Message(arbitration_id=fid, data=data, dlc=len(data), is_extended_id=ext,
                                               is_remote_frame=remote),
    st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF)), st.binary(max_size=8),
    st.booleans(), st.booleans())


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(FRAMES, min_size=1, max_size=30))
def test_no_frame_raises_in_any_core(batch):
    ecu, chan, plant = _cores()
    plant.begin()
    for f in batch:
        ecu.handle(f)
        chan.handle(f)
        plant.handle(f)
    assert set(ecu.refused) | set(chan.refused) | set(plant.refused) <= {"length", "value", "step", "end", "duplicate"}


def _short(frame_id: int, length: int) -> can.Message:
    return can.Message(arbitration_id=frame_id, data=bytes(range(length)), is_extended_id=False)


def test_wrong_length_frames_are_refused_and_change_nothing():
    """Before every step, every node is handed a frame of each ID it reads, one byte short (or
    one long for a 0..7-byte message): the run equals the clean one, and each is counted once."""
    sc = testing.scenario(NGSIM, duration=3.0, platoon={"followers": 3})
    codec = Codec.load(sc.dbc)
    engine = FrameEngine(sc, codec)
    bad = {}
    for fid in {*engine.stepper.listen, *(i for node in engine.nodes for i in node.listen)}:
        length = next(m.length for m in codec.db.messages if m.frame_id == fid)
        bad[fid] = _short(fid, length - 1 if length > 1 else length + 1)
    while not engine.done:
        for f in bad.values():  # a foreign client's frames reach every node that reads the ID
            if f.arbitration_id in engine.plant_reads:
                engine.stepper.handle(f)
            for j in engine.readers.get(f.arbitration_id, ()):
                engine.nodes[j].handle(f)
        engine.step()
    dirty = engine.result()
    clean = run_twin(sc, codec)
    assert trajectory_csv(dirty) == trajectory_csv(clean)
    assert (dirty.delivered == clean.delivered).all() and dirty.events[1:] == clean.events
    steps = engine.steps
    assert engine.stepper.refused == {"length": steps * len(set(engine.stepper.listen))}
    for node in engine.nodes:
        assert node.refused == {"length": steps * len(set(node.listen))}, node


def test_status_with_a_mode_the_dbc_does_not_have_is_refused():
    _, _, plant = _cores()
    plant.begin()
    f = CODEC.encode("ECU_Status_2", {"Mode": 5, "Alpha": 1, "Beta": 1, "SpacingError": 0.0, "RejectedFrames": 0,
                                      "Step": 0, "RadarHold": 0, "EgoHold": 0, "Transfer": 0, "Distrust": 0}, counter=0)
    plant.handle(f)
    assert plant.refused == {"value": 1} and plant.status_seen == 0
    assert [e["event"] for e in plant.events] == ["frame_refused"]


def test_malformed_frames_from_outside_do_not_end_a_lockstep_run(ecu_sim):
    """A 1-byte PLANT_Radar_1, a 1-byte ECU_AccelCmd_3 and an 8-byte SIM_Sync from an outside
    client while the run is paused: the run completes, equals the twin, counts them."""
    run = ecu_sim(NGSIM, duration=3.0, platoon={"followers": 3})
    run.step_to(1.0)
    bus = open_bus(run.bus)
    try:
        for f in (_short(0x201, 1), _short(0x103, 1), _short(0x010, 8)):
            bus.send(f)
    finally:
        bus.shutdown()
    out = run.finish()
    assert out.summary["complete"] is True
    twin = testing.start(NGSIM, engine="twin", duration=3.0, platoon={"followers": 3}).finish()
    assert (out.folder / "trajectory.csv").read_text() == trajectory_csv(twin.result)
    refused = json.loads((out.folder / "summary.json").read_text())["refused_frames"]
    assert refused["ecu1"] == {"length": 2}  # its radar and the SIM_Sync
    assert refused["ecu2"] == refused["ecu3"] == {"length": 1}  # the SIM_Sync
    assert refused["channel"] == {"length": 1}
    assert refused["plant"] == {"length": 1}  # the command


# ---- the step protocol: foreign SIM_Sync and command frames ---------------------------------

def _sync(k: int) -> can.Message:
    return CODEC.encode("SIM_Sync", {"Step": k})


def test_an_ecu_takes_only_the_next_step_and_the_end_after_the_last():
    ecu = EcuCore(CODEC, params.controller_params(SC), 1, steps=20)
    assert len(ecu.handle(_sync(0))) == 3  # the first SIM_Sync it sees is taken: BSM, command, status
    assert ecu.handle(_sync(0)) == [] and ecu.handle(_sync(5)) == []  # a repeat, a jump ahead
    assert ecu.handle(_sync(0xFFFFFFFF)) == [] and not ecu.ended  # an end before step 19
    assert ecu.refused == {"step": 2, "end": 1}
    assert len(ecu.handle(_sync(1))) == 3  # the real next step still works
    for k in range(2, 20):
        ecu.handle(_sync(k))
    ecu.handle(_sync(0xFFFFFFFF))
    assert ecu.ended and ecu.refused == {"step": 2, "end": 1}


def test_after_a_cut_connection_an_ecu_takes_the_step_the_bus_is_at():
    ecu = EcuCore(CODEC, params.controller_params(SC), 1)
    ecu.handle(_sync(0))
    ecu.bus_off()
    assert len(ecu.handle(_sync(7))) == 3 and ecu.refused == {}


def test_the_channel_takes_only_the_next_step_and_the_end_after_the_last():
    chan = ChannelCore(CODEC, params.channel(SC), SC.platoon.followers, steps=3)
    chan.handle(_sync(0))
    assert chan.handle(_sync(2)) == [] and chan.handle(_sync(0xFFFFFFFF)) == []
    assert chan.refused == {"step": 1, "end": 1} and chan.k == 0 and not chan.ended
    out = chan.handle(_sync(1))  # decides step 0 with what came (nothing), opens step 1
    assert [CODEC.decode(f).name for f in out] == ["CHAN_Done"] and chan.k == 1


def _as_error_frame(f: can.Message, extended: bool) -> can.Message:
    """The same ID and bytes flagged as a CAN error frame (python-can's socketcand client says
    extended, its socketcan interface standard: the kernel sets no CAN_EFF_FLAG on one)."""
    return can.Message(arbitration_id=f.arbitration_id, data=f.data, dlc=f.dlc, is_extended_id=extended,
                       is_error_frame=True, timestamp=f.timestamp)


def test_every_core_ignores_error_frames_even_with_its_own_ids():
    """An error frame is no data frame, whatever its arbitration_id: every core drops it before
    looking at its ID (a real frame of each ID it reads, flagged as an error frame, changes nothing)."""
    ecu, chan, plant = _cores()
    plant.begin()
    cmd = CODEC.encode("ECU_AccelCmd_2", {"AccelCmd": -5.0}, counter=0)
    real = {m.frame_id: CODEC.encode(m.name, {s.name: 0 for s in m.signals if s.name not in ("Counter", "CRC")},
                                     counter=0) if m.name != "SIM_Sync" else _sync(0)
            for m in CODEC.db.messages if m.frame_id in IDS and m.name != "ECU_AccelCmd_2"}
    real[cmd.arbitration_id] = cmd
    for f in real.values():
        for extended in (False, True):
            e = _as_error_frame(f, extended)
            assert ecu.handle(e) == [] and chan.handle(e) == [] and plant.handle(e) is None
    assert ecu.refused == chan.refused == plant.refused == {} and plant.events == []
    assert plant.u[1] != -5.0 and chan.k is None
    # the real frames still do what they do: nothing was taken by the error frames
    assert len(ecu.handle(_sync(0))) == 3
    chan.handle(_sync(0))
    assert chan.k == 0
    plant.handle(cmd)
    assert plant.u[1] == -5.0 and plant.conflicts == 0


def test_a_second_command_for_a_step_is_a_conflict_not_applied():
    _, _, plant = _cores()
    plant.begin()
    cmd = CODEC.encode("ECU_AccelCmd_2", {"AccelCmd": -5.0}, counter=0)
    real = CODEC.encode("ECU_AccelCmd_2", {"AccelCmd": 0.25}, counter=0)
    plant.handle(cmd)
    plant.handle(real)
    assert plant.u[1] == -5.0 and plant.conflicts == 1
    assert [(e["event"], e["applied"], e["ignored"]) for e in plant.events] == [("command_conflict", -5.0, 0.25)]


def test_foreign_step_frames_do_not_end_or_desynchronise_a_lockstep_run(ecu_sim):
    """While the run is paused at step 10, an outside client sends an end-of-run SIM_Sync, a
    SIM_Sync 5 steps ahead and a valid ECU_AccelCmd_3 for step 10 (right CRC and counter): the run
    completes; the two SIM_Syncs are refused by every node; the forged command, first in, is
    applied and the real one is reported as a conflict (visible, as authentication is not here)."""
    run = ecu_sim(NGSIM, duration=3.0, platoon={"followers": 3})
    run.step_to(step=10)
    codec = Codec.load(run.sc.dbc)
    bus = open_bus(run.bus)
    try:
        for f in (codec.encode("SIM_Sync", {"Step": 0xFFFFFFFF}), codec.encode("SIM_Sync", {"Step": 15}),
                  codec.encode("ECU_AccelCmd_3", {"AccelCmd": -1.5}, counter=10)):
            bus.send(f)
    finally:
        bus.shutdown()
    out = run.finish()
    s = json.loads((out.folder / "summary.json").read_text())
    assert s["complete"] is True and len(out.trajectory(1)["t"]) == 30
    for node in ("ecu1", "ecu2", "ecu3", "channel"):
        assert s["refused_frames"][node] == {"step": 1, "end": 1}, node
    conflicts = out.events("command_conflict")
    assert [(e["step"], e["vehicle"], e["applied"]) for e in conflicts] == [(10, 3, -1.5)]
    assert s["command_conflicts"] == 1


def _sync_at(k: int, stamp: float) -> can.Message:
    f = _sync(k)
    f.timestamp = stamp
    return f


def test_in_real_time_a_step_may_be_skipped_but_not_jumped_far_ahead():
    from bus.timing import Realtime

    ecu = EcuCore(CODEC, params.controller_params(SC), 1, Realtime(period_s=0.1), steps=1000)
    assert ecu.handle(_sync_at(0, 10.0))
    assert ecu.handle(_sync_at(100_000, 10.05)) == []  # far beyond the run and the clock
    assert ecu.handle(_sync_at(500, 10.05)) == []  # within the run, but 50 s ahead of the clock
    assert ecu.refused == {"step": 2}
    assert ecu.handle(_sync_at(1, 10.1))  # the plant's next tick
    assert ecu.handle(_sync_at(4, 10.2))  # fell behind: 1 tick of clock + 2.5 -> up to step 4
    assert ecu.handle(_sync_at(4, 10.2)) == [] and ecu.refused == {"step": 3}  # a repeat


def test_a_second_sensor_frame_in_a_step_is_counted_and_the_last_one_counts():
    ecu = EcuCore(CODEC, params.controller_params(SC), 1)
    forged = CODEC.encode("PLANT_Radar_1", {"Range": 1.0, "RangeRate": -5.0, "Valid": 1})
    real = CODEC.encode("PLANT_Radar_1", {"Range": 16.63, "RangeRate": 0.0, "Valid": 1})
    ecu.handle(forged)
    ecu.handle(real)
    assert ecu.refused == {"duplicate": 1} and ecu.radar == {"Range": 16.63, "RangeRate": 0.0, "Valid": 1}


def test_a_far_ahead_sync_does_not_stop_a_real_time_run(tmp_path, no_orphans):
    """Real time at speedup 1 (3 s): an outside client sends SIM_Sync(100000) and SIM_Sync(29)
    + end-of-run after 1 s. Every node refuses them; the run completes with no deadline misses."""
    data = yaml.safe_load(NGSIM.read_text())
    data.update(duration=3.0, timing={"mode": "realtime", "speedup": 1.0}, platoon={"followers": 3},
                dbc=str(ROOT / "dbc" / "platoon.dbc"))
    data["leader"]["profile"] = str(ROOT / "scenarios" / "data" / "ngsim_i80_leader.csv")
    (tmp_path / "rt.yaml").write_text(yaml.safe_dump(data))
    out = tmp_path / "rt"
    with socket.socket() as probe:  # a free port for the run's hub (the client must know it)
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]

    def forge() -> None:
        bus = open_bus(BusSpec(options={"port": port}))
        try:
            for k in (100_000, 29, 0xFFFFFFFF):
                bus.send(CODEC.encode("SIM_Sync", {"Step": k}))
        finally:
            bus.shutdown()

    up = up_while(tmp_path / "rt.yaml", out, forge, port=port, settle_s=1.0, timeout=30)
    stderr = up.stderr
    assert up.returncode == 0, stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is True and s["timing"]["deadline_misses"] == 0
    for node in ("ecu1", "ecu2", "ecu3", "channel"):
        assert s["refused_frames"][node] == {"step": 2, "end": 1}, (node, s["refused_frames"])
