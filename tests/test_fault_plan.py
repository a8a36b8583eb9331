"""The fault plan (ecusim.faults.FaultPlan) and the ``faults:`` schema of ecusim.scenario.

Scenarios are the shipped ngsim.yaml (dt = 0.1 s, 9 followers, seed 1, lockstep) with keys changed.
"""

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from bus import loss
from bus.codec import Codec
from ecusim.faults import FaultPlan
from ecusim.scenario import ScenarioError, parse_fault, parse_scenario

SCENARIOS = Path("/work/main/scenarios")
BASE = yaml.safe_load((SCENARIOS / "ngsim.yaml").read_text())
CODEC = Codec.load("/work/main/dbc/platoon.dbc")


def scenario(faults, followers=None, seed=None, timing=None):
    data = copy.deepcopy(BASE)
    data["faults"] = faults
    if followers is not None:
        data["platoon"]["followers"] = followers
    if seed is not None:
        data["seed"] = seed
    if timing is not None:
        data["timing"] = {"mode": timing}
    return parse_scenario(data, SCENARIOS)


def plan(faults, **kw):
    return FaultPlan(scenario(faults, **kw))


def bit_diff(a: bytes, b: bytes) -> int:
    return sum(bin(x ^ y).count("1") for x, y in zip(a, b))


# ------------------------------------------------------------------------------------ windows


def test_windows_from_seconds_and_steps():
    hang = parse_fault({"kind": "ecu_hang", "vehicle": 2, "start": 1.0, "duration": 0.5})
    assert hang.window(0.1) == (10, 15)
    assert hang.window(0.05) == (20, 30)
    # durations that are whole numbers of steps but not exactly so in binary (0.3 / 0.1 = 2.9999...)
    assert parse_fault({"kind": "ecu_hang", "vehicle": 2, "start": 1.0, "duration": 0.3}).window(0.1) == (10, 13)
    assert parse_fault({"kind": "ecu_hang", "vehicle": 2, "start": 0.7, "duration": 0.7}).window(0.1) == (7, 14)
    assert parse_fault({"kind": "ecu_hang", "vehicle": 2, "at_step": 7, "steps": 3}).window(0.1) == (7, 10)
    assert parse_fault({"kind": "ecu_hang", "vehicle": 2, "at_step": 7, "duration": 0.5}).window(0.1) == (7, 12)
    assert parse_fault({"kind": "ecu_crash", "vehicle": 2, "start": 2.0}).window(0.1) == (20, None)
    assert parse_fault({"kind": "v2v_blackout", "at_step": 3}).window(0.1) == (3, None)  # no duration: to the end
    p = plan([{"kind": "ecu_hang", "vehicle": 2, "start": 1.0, "duration": 0.5}])
    (a,) = p.faults
    assert (a.k0, a.k1) == (10, 15)
    assert [k for k in range(30) if a.on(k)] == list(range(10, 15))


# ---------------------------------------------------------------------------------- ECU states


def test_crash_is_permanent():
    p = plan([{"kind": "ecu_crash", "vehicle": 4, "start": 6.0}])
    assert p.ecu_state(4, 59) == "up"
    assert p.ecu_state(4, 60) == "off" and p.ecu_state(4, 10**6) == "off"
    assert p.ecu_silent(4, 60) and not p.ecu_silent(4, 59)
    assert all(p.ecu_state(i, 100) == "up" for i in range(1, 10) if i != 4)
    assert not any(p.ecu_restarts(4, k) for k in range(0, 2000))


def test_restart_is_off_during_downtime():
    p = plan([{"kind": "ecu_restart", "vehicle": 2, "start": 12.0, "duration": 3.0}])  # steps [120, 150)
    assert p.ecu_state(2, 119) == "up"
    assert all(p.ecu_state(2, k) == "off" for k in range(120, 150))
    assert p.ecu_state(2, 150) == "up"
    assert [k for k in range(300) if p.ecu_restarts(2, k)] == [150]
    assert not p.ecu_restarts(3, 150)


def test_hang_and_bus_off():
    p = plan([{"kind": "ecu_hang", "vehicle": 6, "start": 9.0, "duration": 2.0},  # [90, 110)
              {"kind": "node_bus_off", "node": "ecu3", "at_step": 5, "steps": 4},  # [5, 9)
              {"kind": "node_bus_off", "node": "channel", "at_step": 20, "steps": 2}])  # [20, 22)
    assert [p.ecu_state(6, k) for k in (89, 90, 109, 110)] == ["up", "hung", "hung", "up"]
    assert p.ecu_silent(6, 90)
    assert [p.ecu_state(3, k) for k in (4, 5, 8, 9)] == ["up", "off", "off", "up"]
    assert [k for k in range(40) if p.channel_off(k)] == [20, 21]
    assert all(p.ecu_state(i, 21) == "up" for i in range(1, 10))  # the channel's bus-off is no ECU's
    assert not p.channel_off(6)  # an ECU's bus-off is not the channel's


def test_process_faults_on_one_process_must_not_overlap():
    # the supervisor acts on each edge: a crash inside a hang, a restart after a crash, two
    # babblers at once would leave the process in neither state, so they are refused
    for faults in ([{"kind": "ecu_hang", "vehicle": 2, "at_step": 0, "steps": 50},
                    {"kind": "ecu_crash", "vehicle": 2, "at_step": 10}],
                   [{"kind": "ecu_crash", "vehicle": 2, "at_step": 10},
                    {"kind": "ecu_restart", "vehicle": 2, "at_step": 40, "steps": 5}],
                   [{"kind": "node_bus_off", "node": "ecu2", "at_step": 5, "steps": 10},
                    {"kind": "ecu_hang", "vehicle": 2, "at_step": 14, "steps": 3}],
                   [{"kind": "babbling_node", "at_step": 5, "steps": 10},
                    {"kind": "babbling_node", "at_step": 9, "steps": 10, "frame_id": 1}]):
        with pytest.raises(ScenarioError, match=r"faults.1: overlaps faults.0 on (ecu2|babbler)"):
            plan(faults)
    # one after the other, and on different processes, is fine
    p = plan([{"kind": "ecu_hang", "vehicle": 2, "at_step": 0, "steps": 10},
              {"kind": "ecu_restart", "vehicle": 2, "at_step": 10, "steps": 5},
              {"kind": "ecu_crash", "vehicle": 3, "at_step": 3}])
    assert [p.ecu_state(2, k) for k in (9, 10, 14, 15)] == ["hung", "off", "off", "up"]
    # an injected fault is checked against the plan too
    with pytest.raises(ScenarioError, match="overlaps"):
        p.add({"kind": "ecu_hang", "vehicle": 3, "steps": 2}, now=20)


# -------------------------------------------------------------------------------------- frames


def frame(k=3):
    return CODEC.encode("ECU_AccelCmd_3", {"AccelCmd": 0.5}, counter=k)


def test_drop_and_untouched_frames():
    p = plan([{"kind": "frame_drop", "message": "ECU_AccelCmd_3", "start": 1.0, "duration": 0.5}])
    f = frame()
    assert [k for k in range(30) if p.dropped("ECU_AccelCmd_3", k)] == list(range(10, 15))
    assert p.tx("ECU_AccelCmd_3", 12, f) is None
    assert p.tx("ECU_AccelCmd_3", 9, f) is f and p.tx("ECU_AccelCmd_3", 15, f) is f
    assert p.tx("ECU_AccelCmd_4", 12, f) is f  # another message
    assert not p.dropped("ECU_AccelCmd_4", 12)
    assert plan([]).tx("ECU_AccelCmd_3", 12, f) is f


def test_corrupt_bits_are_limited_to_what_the_crc_detects():
    # CRC-8 0x2F detects every error of up to 3 bits in a classic frame; 4 could pass as valid
    with pytest.raises(ScenarioError, match="bits"):
        plan([{"kind": "frame_corrupt", "message": "ECU_AccelCmd_3", "at_step": 0, "bits": 4}])


@pytest.mark.parametrize("bits", [1, 2, 3])
def test_corrupt_flips_exactly_bits(bits):
    p = plan([{"kind": "frame_corrupt", "message": "ECU_AccelCmd_3", "at_step": 0, "bits": bits}])
    assert p.corruption("ECU_AccelCmd_3", 0) is p.faults[0]
    assert p.corruption("ECU_AccelCmd_4", 0) is None
    for k in range(50):
        f = frame(k)
        before = bytes(f.data)
        g = p.tx("ECU_AccelCmd_3", k, f)
        assert g is not None and g.arbitration_id == f.arbitration_id
        assert len(g.data) == len(f.data)
        assert bit_diff(bytes(g.data), before) == bits, k
        assert bytes(f.data) == before  # the original frame is not modified


@pytest.mark.parametrize("seed", [0, 1, 7, 12345])
@pytest.mark.parametrize("bits", [1, 2, 3])
def test_corruption_is_detected_by_e2e(seed, bits):
    # CRC-8/AUTOSAR (0x2F) over the 4-byte frame has Hamming distance 4 at this length, so every
    # 1-, 2- or 3-bit error must be detected (more bits could, with ~1/256 chance, go undetected).
    p = plan([{"kind": "frame_corrupt", "message": "ECU_AccelCmd_3", "at_step": 0, "bits": bits}], seed=seed)
    for k in range(50):
        f = frame(k)
        assert CODEC.decode(f).e2e_ok is True
        assert CODEC.decode(p.tx("ECU_AccelCmd_3", k, f)).e2e_ok is False, (seed, k)


def _flips(p, steps=50, message="ECU_AccelCmd_3"):
    return [bytes(p.tx(message, k, frame(0)).data) for k in range(steps)]


def test_corruption_is_deterministic_and_per_fault():
    f3 = {"kind": "frame_corrupt", "message": "ECU_AccelCmd_3", "at_step": 0, "bits": 2}
    a, b = _flips(plan([f3], seed=5)), _flips(plan([f3], seed=5))
    assert a == b  # same seed, same bits
    c = _flips(plan([f3], seed=6))
    assert sum(x != y for x, y in zip(a, c)) > 40  # another seed: other bits (2 of 32: ~1/496 alike)
    # a fault added after it does not change its bits
    extra = plan([f3, {"kind": "radar_noise", "vehicle": 1, "at_step": 0}], seed=5)
    assert _flips(extra) == a
    # the same message under fault index 1 instead of 0 gets other bits
    f4 = {"kind": "frame_corrupt", "message": "ECU_AccelCmd_4", "at_step": 0, "bits": 2}
    moved = plan([f4, f3], seed=5)
    assert sum(x != y for x, y in zip(a, _flips(moved))) > 40


# -------------------------------------------------------------------------------------- channel


def test_bsm_expected():
    p = plan([{"kind": "ecu_crash", "vehicle": 4, "at_step": 60},
              {"kind": "ecu_hang", "vehicle": 6, "at_step": 90, "steps": 20},
              {"kind": "frame_drop", "message": "V2V_BSM_0", "at_step": 10, "steps": 5},
              {"kind": "frame_drop", "message": "V2V_BSM_2", "at_step": 10, "steps": 5}])
    assert p.bsm_expected(4, 59) and not p.bsm_expected(4, 60) and not p.bsm_expected(4, 500)
    assert p.bsm_expected(6, 89) and not p.bsm_expected(6, 90) and p.bsm_expected(6, 110)
    assert [k for k in range(20) if not p.bsm_expected(0, k)] == list(range(10, 15))  # the leader's
    assert [k for k in range(20) if not p.bsm_expected(2, k)] == list(range(10, 15))
    assert all(p.bsm_expected(j, 12) for j in (1, 3, 5, 7, 8, 9))


def test_link_mask_link_down_and_blackout():
    links = loss.platoon_links(9)
    p = plan([{"kind": "link_down", "src": 2, "dst": 3, "start": 1.0, "duration": 0.5},  # [10, 15)
              {"kind": "v2v_blackout", "at_step": 30, "steps": 2}])
    assert p.link_mask(9) is None and p.link_mask(15) is None and p.link_mask(20) is None
    m = p.link_mask(12)
    assert m.dtype == bool and m.shape == (len(links),)
    assert [links[i] for i in np.flatnonzero(m)] == [(2, 3)]
    assert p.link_mask(30).all() and p.link_mask(31).all()
    assert p.link_mask(32) is None
    both = plan([{"kind": "link_down", "src": 0, "dst": 2, "at_step": 0},
                 {"kind": "link_down", "src": 7, "dst": 9, "at_step": 0}])
    assert {links[i] for i in np.flatnonzero(both.link_mask(5))} == {(0, 2), (7, 9)}


def test_burst_loss_statistics():
    # Gilbert-Elliott, loss_bad = 1, loss_good = 0: the long-run loss fraction is the bad state's
    # stationary probability p_gb / (p_gb + p_bg) = 0.3 / 0.5 = 0.6, and loss runs last 1/p_bg = 5
    # steps on average.  Tolerance: per link the chain's lag-1 correlation is 1 - p_gb - p_bg = 0.5,
    # so Var(mean over n steps) ~ pi (1 - pi) (1 + 0.5) / (1 - 0.5) / n = 0.72 / n.  With 3 followers
    # (5 independent links) x 4000 steps, n = 20000 and sigma = 0.006; 0.03 is 5 sigma (and the start
    # in the good state biases the mean by only ~1.2 / 4000 per link).  Run lengths: ~2400 runs of a
    # geometric length with sd sqrt(0.8)/0.2 = 4.5 -> sigma of the mean ~0.09; tolerance 0.5.
    n = 4000
    p = plan([{"kind": "burst_loss", "at_step": 10, "steps": n, "p_good_to_bad": 0.3, "p_bad_to_good": 0.2}],
             followers=3)
    assert p.link_mask(9) is None
    lost = np.array([p.link_mask(k) for k in range(10, 10 + n)])
    assert p.link_mask(10 + n) is None
    assert lost.shape == (n, 5)
    assert lost.mean() == pytest.approx(0.6, abs=0.03)
    for col in lost.T:  # every link gets its share
        assert col.mean() == pytest.approx(0.6, abs=0.06)
    runs = []
    for col in lost.T:
        length = 0
        for x in col:
            if x:
                length += 1
            elif length:
                runs.append(length)
                length = 0
    assert np.mean(runs) == pytest.approx(5.0, abs=0.5)


def test_burst_loss_on_one_link_and_repeatable():
    f = {"kind": "burst_loss", "at_step": 0, "steps": 2000, "p_good_to_bad": 0.1, "p_bad_to_good": 0.4,
         "src": 1, "dst": 2}
    links = loss.platoon_links(3)
    one = plan([f], followers=3)
    masks = [one.link_mask(k) for k in range(2000)]
    lost = np.array(masks)
    j = links.index((1, 2))
    assert not np.delete(lost, j, axis=1).any()  # only 1 -> 2
    # 0.1 / 0.5 = 0.2; sigma ~ sqrt(0.2 * 0.8 * 1.5 / 0.5 / 2000) = 0.015; tolerance 0.06
    assert lost[:, j].mean() == pytest.approx(0.2, abs=0.06)
    other = plan([f], followers=3)
    assert all((other.link_mask(k) == masks[k]).all() for k in range(2000))  # same scenario, same bursts


# --------------------------------------------------------------------------------------- radar


def test_radar_dropout():
    p = plan([{"kind": "radar_dropout", "vehicle": 2, "start": 1.0, "duration": 1.0}])  # [10, 20)
    assert p.radar(2, 15, 30.0, 0.5) == (0.0, 0.0, 0)
    assert p.radar(2, 9, 30.0, 0.5) == (30.0, 0.5, 1)
    assert p.radar(2, 20, 30.0, 0.5) == (30.0, 0.5, 1)
    assert p.radar(1, 15, 30.0, 0.5) == (30.0, 0.5, 1)


def _noise(p, vehicle, n, gap=50.0, rate=0.3):
    out = np.array([p.radar(vehicle, k, gap, rate) for k in range(n)])
    return out[:, 0] - gap, out[:, 1] - rate, out[:, 2]


def test_radar_noise_statistics_and_determinism():
    # 2000 samples: the mean's sigma is s / sqrt(2000) = 0.022 s (tolerance 0.12 s, > 5 sigma); the
    # sample std's relative sigma is ~1 / sqrt(2 * 2000) = 1.6 % (tolerance 10 %).  The gap of 50 m
    # is 100 sigma from the clamp at 0, so the clamp does not bias it.
    n = 2000
    faults = [{"kind": "radar_noise", "vehicle": 1, "at_step": 0, "sigma_range": 0.5, "sigma_rate": 0.1},
              {"kind": "radar_noise", "vehicle": 2, "at_step": 0, "sigma_range": 0.5, "sigma_rate": 0.1}]
    p = plan(faults)
    dg, dr, valid = _noise(p, 1, n)
    assert (valid == 1).all()
    assert dg.mean() == pytest.approx(0.0, abs=0.12 * 0.5)
    assert dr.mean() == pytest.approx(0.0, abs=0.12 * 0.1)
    assert dg.std() == pytest.approx(0.5, rel=0.1)
    assert dr.std() == pytest.approx(0.1, rel=0.1)
    assert abs(np.corrcoef(dg, dr)[0, 1]) < 0.1  # range and rate noise are independent
    # identical for two plans of the same scenario
    dg2, dr2, _ = _noise(plan(faults), 1, n)
    assert (dg2 == dg).all() and (dr2 == dr).all()
    # fault index 1 (vehicle 2) is an independent stream: correlation ~ N(0, 1/sqrt(2000) = 0.022)
    dg_other, _, _ = _noise(p, 2, n)
    assert abs(np.corrcoef(dg, dg_other)[0, 1]) < 0.1
    # a different seed gives different noise
    dg_seed, _, _ = _noise(plan(faults, seed=2), 1, 50)
    assert not np.allclose(dg_seed, dg[:50])
    # vehicles without a radar fault are untouched
    assert p.radar(3, 5, 50.0, 0.3) == (50.0, 0.3, 1)


# --------------------------------------------------------------------------------------- edges


def test_edges_and_process_edges():
    p = plan([{"kind": "ecu_crash", "vehicle": 4, "start": 6.0},  # 0: 60 ->
              {"kind": "ecu_hang", "vehicle": 6, "start": 9.0, "duration": 2.0},  # 1: [90, 110)
              {"kind": "link_down", "src": 1, "dst": 2, "at_step": 10, "steps": 5},  # 2: [10, 15)
              {"kind": "ecu_restart", "vehicle": 2, "start": 12.0, "duration": 3.0},  # 3: [120, 150)
              {"kind": "node_bus_off", "node": "ecu1", "at_step": 200, "steps": 10},  # 4: [200, 210)
              {"kind": "frame_drop", "message": "ECU_AccelCmd_1", "at_step": 90, "steps": 20}])  # 5: [90, 110)

    def edges(k):
        return sorted((a.index, phase) for a, phase in p.edges(k))

    assert edges(10) == [(2, "start")]
    assert edges(15) == [(2, "end")]
    assert edges(60) == [(0, "start")]
    assert edges(90) == [(1, "start"), (5, "start")]
    assert edges(110) == [(1, "end"), (5, "end")]
    assert edges(150) == [(3, "end")]
    assert edges(11) == [] and edges(0) == []
    # only the process faults (crash, hang, restart, bus-off, babbling) pause the lockstep run
    assert p.process_edges() == {60, 90, 110, 120, 150, 200, 210}


# ----------------------------------------------------------------------------------------- add


def test_add_defaults_start_to_now():
    p = plan([])
    assert not p
    a = p.add({"kind": "ecu_hang", "vehicle": 2, "duration": 1.0}, now=30)
    assert (a.index, a.k0, a.k1) == (0, 30, 40)
    assert p and p.ecu_state(2, 30) == "hung" and p.ecu_state(2, 40) == "up"
    b = p.add({"kind": "ecu_crash", "vehicle": 3, "start": 5.0}, now=30)  # a later start is kept
    assert (b.index, b.k0, b.k1) == (1, 50, None)
    c = p.add({"kind": "link_down", "src": 0, "dst": 1, "at_step": 30}, now=30)  # start == now is fine
    assert c.k0 == 30


@pytest.mark.parametrize("fault", [{"kind": "ecu_crash", "vehicle": 3, "start": 1.0},  # step 10 < 30
                                   {"kind": "ecu_crash", "vehicle": 3, "at_step": 29}])
def test_add_rejects_a_start_in_the_past(fault):
    p = plan([])
    with pytest.raises(ScenarioError) as exc:
        p.add(fault, now=30)
    assert "\n" not in str(exc.value)
    assert not p.faults  # nothing half-added


@pytest.mark.parametrize("fault, key", [
    ({"kind": "ecu_crash", "vehicle": 12}, "vehicle"),
    ({"kind": "link_down", "src": 1, "dst": 4}, "1 -> 4"),
    ({"kind": "v2v_delay", "delay": 0.2}, "v2v_delay"),
    ({"kind": "ecu_crash", "vehicle": 2, "colour": "red"}, "colour"),
    ({"kind": "ecu_hang", "vehicle": 2}, "duration"),
])
def test_add_rejects_bad_faults(fault, key):
    p = plan([])
    with pytest.raises(ScenarioError) as exc:
        p.add(fault, now=5)
    msg = str(exc.value)
    assert "\n" not in msg and key in msg


# -------------------------------------------------------------------------------------- schema

SCHEMA_ERRORS = [
    ({"kind": "ecu_crash", "vehicle": 2, "start": 1.0, "duration": 1.0}, "faults.0", "duration"),
    ({"kind": "ecu_crash", "vehicle": 2, "at_step": 1, "steps": 4}, "faults.0", "duration"),
    ({"kind": "ecu_hang", "vehicle": 2, "start": 1.0}, "faults.0", "duration"),
    ({"kind": "ecu_restart", "vehicle": 2, "start": 1.0}, "faults.0", "duration"),
    ({"kind": "babbling_node", "start": 1.0}, "faults.0", "duration"),
    ({"kind": "ecu_crash", "vehicle": 12, "start": 1.0}, "faults.0.vehicle", "12"),
    ({"kind": "radar_dropout", "vehicle": 10, "start": 1.0}, "faults.0.vehicle", "10"),
    ({"kind": "link_down", "src": 1, "dst": 4, "start": 1.0}, "faults.0", "1 -> 4"),
    ({"kind": "link_down", "src": 3, "dst": 2, "start": 1.0}, "faults.0", "3 -> 2"),
    ({"kind": "link_down", "src": 8, "dst": 10, "start": 1.0}, "faults.0.dst", "10"),
    ({"kind": "burst_loss", "src": 2, "dst": 5, "start": 1.0, "duration": 1.0}, "faults.0", "2 -> 5"),
    ({"kind": "frame_corrupt", "message": "PLANT_Radar_2", "start": 1.0}, "faults.0.message", "PLANT_Radar_2"),
    ({"kind": "frame_corrupt", "message": "PLANT_Ego_1", "start": 1.0}, "faults.0.message", "PLANT_Ego_1"),
    ({"kind": "frame_drop", "message": "ECU_AccelCmd_10", "start": 1.0}, "faults.0.message", "ECU_AccelCmd_10"),
    ({"kind": "frame_drop", "message": "ECU_AccelCmd_0", "start": 1.0}, "faults.0.message", "ECU_AccelCmd_0"),
    ({"kind": "frame_drop", "message": "SIM_Sync", "start": 1.0}, "faults.0.message", "SIM_Sync"),
    ({"kind": "v2v_delay", "delay": 0.2, "start": 1.0}, "faults.0", "realtime"),
    ({"kind": "node_bus_off", "node": "plant", "start": 1.0, "duration": 1.0}, "faults.0.node", "plant"),
    ({"kind": "node_bus_off", "node": "ecu10", "start": 1.0, "duration": 1.0}, "faults.0.node", "ecu10"),
    ({"kind": "ecu_crash", "vehicle": 2}, "faults.0", "start"),
    ({"kind": "ecu_crash", "vehicle": 2, "start": 1.0, "at_step": 10}, "faults.0", "at_step"),
    ({"kind": "radar_noise", "vehicle": 2, "start": 1.0, "sigma": 3.0}, "faults.0.sigma", "unknown key"),
    ({"kind": "frame_corrupt", "message": "ECU_AccelCmd_1", "start": 1.0, "bits": 0}, "faults.0.bits", ""),
    ({"kind": "teleport", "start": 1.0}, "faults.0", "teleport"),
]


@pytest.mark.parametrize("fault, where, word", SCHEMA_ERRORS)
def test_schema_errors_are_one_line_naming_the_key(fault, where, word):
    with pytest.raises(ScenarioError) as exc:
        scenario([fault])
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"<scenario>: {where}:"), msg
    assert word in msg, msg


def test_schema_error_names_the_fault_index():
    with pytest.raises(ScenarioError) as exc:
        scenario([{"kind": "ecu_crash", "vehicle": 2, "start": 1.0}, {"kind": "ecu_hang", "vehicle": 2, "start": 1.0}])
    assert str(exc.value).startswith("<scenario>: faults.1:")


def test_valid_faults_are_accepted():
    sc = scenario([{"kind": "frame_corrupt", "message": "V2V_BSM_0", "start": 1.0},
                   {"kind": "frame_drop", "message": "PLANT_Radar_2", "start": 1.0},  # drop: no CRC needed
                   {"kind": "link_down", "src": 7, "dst": 9, "start": 1.0},
                   {"kind": "node_bus_off", "node": "channel", "start": 1.0, "duration": 1.0},
                   {"kind": "node_bus_off", "node": "ecu9", "start": 1.0, "duration": 1.0}])
    assert len(sc.faults) == 5
    rt = scenario([{"kind": "v2v_delay", "delay": 0.2, "start": 1.0}], timing="realtime")
    assert FaultPlan(rt).v2v_delay(10) == 0.2 and FaultPlan(rt).v2v_delay(9) == 0.0
