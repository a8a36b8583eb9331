"""The defences against the attacks (issue 14, items 4-6), on the twin (the frame engine for every
step an attack acts on), asserted from the rules of the SecOC profile (docs/security.md):

* the plant applies the first *authenticated* command of a step; a command that no SEC_AccelCmd
  authenticates by the end of its step is rejected: one ``mac_reject`` per frame, and the command
  monitor treats it as missing (here the real, authenticated one of the step is applied);
* the freshness value is the step, and in lockstep a receiver accepts exactly the expected step
  and only a value newer than the last it accepted: a replay of a genuine pair fails;
* an ECU keeps, of each hop, the frame its SEC_Rx authenticates (pairing), so a forged forward
  that comes after the real one is rejected, not used;
* an insider signs its lie: authentication cannot stop ``falsify``.

The attack-free reference is the twin without the attack; with authentication it equals the twin
without authentication (tests/test_secoc_engines.py proves it over the whole NGSIM run; checked
here again for the short run)."""

from __future__ import annotations

import json
from pathlib import Path

import can
import numpy as np
import pytest
import yaml
from test_up import _scenario, _up

from bus import secoc
from bus.codec import Codec
from ecusim import params, testing
from ecusim.metrics import trajectory_csv
from ecusim.result import RunResult
from ecusim.scenario import Scenario
from ecusim.twin import Twin, run_twin

ROOT = Path(__file__).resolve().parents[1]
NGSIM = ROOT / "scenarios" / "ngsim.yaml"
ON = {"enabled": True}
PERFECT = {"loss": {"model": "perfect"}}
K0, N = 60, 40  # every attack acts on steps 60 .. 99 (6 s to 10 s) of a 20 s run
WINDOW = range(K0, K0 + N)
ARRAYS = ("x", "v", "a", "u", "mode", "alpha", "beta")
#: what an attack adds to the events of a run whose defence works: its window and the rejections
ATTACK_EVENTS = ("fault_start", "fault_end", "mac_reject")


def _sc(faults: list[dict] | tuple = (), security: dict | None = ON, **changes) -> Scenario:
    extra = {} if security is None else {"security": security}
    return testing.scenario(NGSIM, duration=20.0, faults=list(faults), **extra, **changes)


def _attack(**fields) -> dict:
    return {**fields, "at_step": K0, "steps": N}


Spied = list[tuple[int, list[can.Message]]]


def _run(sc: Scenario, monkeypatch: pytest.MonkeyPatch | None = None) -> tuple[RunResult, Twin, Spied]:
    """The twin's run; with ``monkeypatch``, also what its attacker injected after each SIM_Sync
    (step, frames)."""
    twin = Twin(sc)
    spied: Spied = []
    att = twin.attacker
    if att is not None and monkeypatch is not None:
        see, sync_id = att.see, twin.codec.message("SIM_Sync").frame_id

        def spy(frame: can.Message) -> list[can.Message]:
            out = see(frame)
            if frame.arbitration_id == sync_id and out:
                spied.append((twin.codec.decode(frame).signals["Step"], out))
            return out

        monkeypatch.setattr(att, "see", spy)
    twin.step_to(twin.steps)
    return twin.result(), twin, spied


def _others(events: list[dict]) -> list[dict]:
    return [e for e in events if e["event"] not in ATTACK_EVENTS]


def _mac_rejects(r: RunResult) -> list[tuple[int, int, int]]:
    return [(e["step"], e["vehicle"], e["frames"]) for e in r.events if e["event"] == "mac_reject"]


@pytest.fixture(scope="module")
def clean() -> RunResult:
    """No attack, authentication on: equal to the run without it."""
    r = _run(_sc())[0]
    assert trajectory_csv(r) == trajectory_csv(run_twin(_sc(security=None)))
    return r


@pytest.fixture(scope="module")
def clean_perfect() -> RunResult:
    return _run(_sc(channel=PERFECT))[0]


@pytest.mark.parametrize("forgery", [
    {"offset": {"AccelCmd": 3.0}},  # with a forged SEC_AccelCmd_3 (a seeded random MAC)
    {"values": {"AccelCmd": 3.0}, "sec_frame": False},  # without any authenticator
], ids=["offset-forged-mac", "values-no-sec-frame"])
def test_a_command_spoof_is_rejected_and_the_real_command_applied(clean, forgery):
    spoof = _attack(kind="spoof", message="ECU_AccelCmd_3", **forgery)
    # without the defence it acts: the forgery comes right after SIM_Sync(k), before ECU 3's real
    # command, and is applied; the first one is the real command of step K0-1 + 3 (or 3.0)
    bare, _, _ = _run(_sc([spoof], security=None))
    forged = forgery["values"]["AccelCmd"] if "values" in forgery else clean.u[K0 - 1, 3] + 3.0
    assert bare.u[K0, 3] == pytest.approx(forged, abs=5e-4) and bare.u[K0, 3] != clean.u[K0, 3]
    # with it: the applied sequence and the whole trajectory are the attack-free ones
    r, twin, _ = _run(_sc([spoof]))
    assert np.array_equal(r.a[:, 3], clean.a[:, 3]) and np.array_equal(r.u[:, 3], clean.u[:, 3])
    assert trajectory_csv(r) == trajectory_csv(clean)
    # one mac_reject per forged command, at the end of its step; the real one is no conflict
    assert _mac_rejects(r) == [(k, 3, 1) for k in WINDOW]
    assert r.counters["mac_rejected_commands"] == N and r.counters["command_conflicts"] == 0
    assert r.counters["mac_rejected_v2v"] == {}
    assert twin.attacker is not None and twin.attacker.counts == {0: N * (1 if "sec_frame" in forgery else 2)}
    assert _others(r.events) == clean.events


def test_a_replay_of_16_steps_is_refused_by_its_freshness(clean, monkeypatch):
    """The replayed pair is genuine (ECU 3 signed it, 16 steps earlier): its MAC is right for its
    own freshness value, so only the freshness check rejects it."""
    r, twin, spied = _run(_sc([_attack(kind="replay", message="ECU_AccelCmd_3", steps_back=16)]), monkeypatch)
    assert trajectory_csv(r) == trajectory_csv(clean)
    assert _mac_rejects(r) == [(k, 3, 1) for k in WINDOW]
    assert r.counters["mac_rejected_commands"] == N and r.counters["command_conflicts"] == 0
    assert twin.attacker is not None and twin.attacker.counts == {0: 2 * N}
    assert _others(r.events) == clean.events
    codec = twin.codec
    key = params.security(twin.sc).keys["ecu3"]
    data_id = codec.e2e_data_id("ECU_AccelCmd_3")
    assert data_id is not None
    assert [k for k, _ in spied] == list(WINDOW)
    for k, (cmd, sec) in spied:
        assert [codec.decode(f).name for f in (cmd, sec)] == ["ECU_AccelCmd_3", "SEC_AccelCmd_3"]
        # ECU 3's command of step k - 16 (with the defence ECU 3 sent what it sends without attack)
        assert codec.decode(cmd).signals["AccelCmd"] == clean.u[k - 16, 3]
        assert codec.decode(cmd).counter == k % 16 and codec.decode(cmd).e2e_ok  # E2E cannot tell
        payload, pdu = bytes(cmd.data), bytes(sec.data)
        assert pdu[1] | pdu[2] << 8 == (k - 16) & 0xFFFF
        verifier = secoc.Verifier(secoc.Authenticator(key, data_id))
        assert verifier.check(payload, pdu, k - 16)  # authentic at its own step ...
        assert not verifier.check(payload, pdu, k)  # ... stale at step k


def test_a_v2v_forward_spoof_is_rejected_and_the_real_frame_kept(clean):
    """Spoofed V2V_Rx_2_3 frames come right after each real one (the channel forwards only the
    links it delivers) with a forged SEC_Rx_2_3; ECU 3 keeps the real frame its SEC_Rx_2_3
    authenticates and rejects the forgery at the next step."""
    spoof = _attack(kind="spoof", message="V2V_Rx_2_3", offset={"Accel": -3.0})
    link = clean.links.index((2, 3))
    delivered = clean.delivered[K0:K0 + N, link]
    assert 0 < delivered.sum() < N  # the NGSIM channel's seeded loss: some steps have no forward
    first = K0 + int(np.argmax(delivered))
    # without the defence the forgery is the newest frame of hop 1: ECU 3 feeds forward
    # Accel - 3 at the next step, and brakes harder
    bare, _, _ = _run(_sc([spoof], security=None))
    for name in ARRAYS:
        assert np.array_equal(getattr(bare, name)[:first + 1], getattr(clean, name)[:first + 1]), name
    assert bare.u[first + 1, 3] < clean.u[first + 1, 3]
    r, twin, _ = _run(_sc([spoof]))
    assert trajectory_csv(r) == trajectory_csv(clean)  # alpha of ECU 3 included: the link stays up
    assert r.counters["mac_rejected_v2v"] == {"ecu3": int(delivered.sum())}
    assert r.counters["mac_rejected_commands"] == 0
    assert twin.attacker is not None and twin.attacker.counts == {0: 2 * int(delivered.sum())}
    # each forgery of step k is reported by ECU 3 at step k + 1, when it ends waiting for its SEC_Rx
    rejected = [(e["step"], e["vehicle"], e["frames"]) for e in r.events if e["event"] == "v2v_rejected"]
    assert rejected == [(k + 1, 3, 1) for k in WINDOW if delivered[k - K0]]
    assert [e for e in _others(r.events) if e["event"] != "v2v_rejected"] == clean.events


def test_a_falsified_bsm_is_signed_by_the_insider_and_still_acts(clean_perfect):
    """ECU 2 reports Accel + 2 in its BSMs of the window and signs them: they verify, ECU 3 (hop 1)
    and ECU 4 (hop 2) use them from the next step; nothing is rejected, no link goes down."""
    clean = clean_perfect
    r, twin, _ = _run(_sc([_attack(kind="falsify", message="V2V_BSM_2", offset={"Accel": 2.0})], channel=PERFECT))
    for name in ARRAYS:  # the BSM of step K0 is used at K0 + 1: equal up to K0, and state K0 + 1
        assert np.array_equal(getattr(r, name)[:K0 + 1], getattr(clean, name)[:K0 + 1]), name
    assert np.array_equal(r.x[K0 + 1], clean.x[K0 + 1])
    assert r.u[K0 + 1, 3] > clean.u[K0 + 1, 3]  # its predecessor seems to accelerate more
    assert r.u[K0 + 1, 4] != clean.u[K0 + 1, 4]
    assert np.array_equal(r.u[K0 + 1, :3], clean.u[K0 + 1, :3])  # ahead of the victims: unchanged
    assert not np.array_equal(r.x, clean.x)
    assert np.array_equal(r.alpha, clean.alpha) and np.array_equal(r.beta, clean.beta)
    assert r.counters["mac_rejected_v2v"] == {} and r.counters["mac_rejected_commands"] == 0
    assert not [e for e in r.events if e["event"] in ("mac_reject", "v2v_rejected")]
    assert twin.attacker is not None and twin.attacker.counts == {0: N}


def test_up_lockstep_with_authentication_rejects_the_hubs_forgeries_as_the_twin(tmp_path, no_orphans):
    """The hub's attacker over real processes, authentication on: trajectory.csv equals the twin's
    and the attack-free run's byte for byte; the same rejections as the twin's."""
    faults = [
        {"kind": "spoof", "message": "ECU_AccelCmd_3", "offset": {"AccelCmd": 3.0}, "start": 5.0, "duration": 3.0},
        {"kind": "spoof", "message": "V2V_Rx_2_3", "offset": {"Accel": -3.0}, "start": 10.0, "duration": 3.0},
        {"kind": "replay", "message": "ECU_AccelCmd_4", "steps_back": 16, "start": 14.0, "duration": 2.0}]
    path = _scenario(tmp_path, duration=20.0, faults=faults, security=ON)
    proc = _up(path, tmp_path / "up")
    assert proc.returncode == 0, proc.stderr
    got = (tmp_path / "up" / "trajectory.csv").read_text()
    sc = testing.scenario(path)
    codec = Codec.load(sc.dbc)
    twin = run_twin(sc, codec)
    assert got == trajectory_csv(twin) == trajectory_csv(run_twin(testing.scenario(path, faults=[]), codec))
    up = json.loads((tmp_path / "up" / "summary.json").read_text())
    # 30 forged and 20 replayed commands, each rejected; a forged forward per delivered 2 -> 3 link
    link = twin.links.index((2, 3))
    forwards = int(twin.delivered[100:130, link].sum())
    assert up["security"]["mac_rejected_commands"] == 50
    assert up["security"]["mac_rejected_v2v"] == {"ecu3": forwards}
    assert [a["injected"] for a in up["attack"]] == [60, 2 * forwards, 40]
    events = [e for e in map(json.loads, (tmp_path / "up" / "events.jsonl").read_text().splitlines())
              if e["event"] == "mac_reject"]
    assert events == [e for e in twin.events if e["event"] == "mac_reject"]
    assert [(e["step"], e["vehicle"]) for e in events] == [(k, 3) for k in range(50, 80)] + [
        (k, 4) for k in range(140, 160)]


# ---- the ready scenarios -------------------------------------------------------------------


ATTACK_FILES = {  # file -> (the attack kinds it lists, its security:, its bus medium)
    "attack-spoof": (["spoof"], None, None), "attack-spoof-secoc": (["spoof"], {"enabled": True}, None),
    "attack-replay": (["replay"], None, None), "attack-replay-secoc": (["replay"], {"enabled": True}, None),
    "attack-falsify": (["falsify"], None, None),
    "attack-falsify-detect": (["falsify"], {"misbehaviour": {"enabled": True}}, None),
    "attack-dos": (["dos_flood"], None, "can"),
}


def test_the_attack_scenarios_are_the_ngsim_run_with_their_attack_and_defence():
    base = yaml.safe_load(NGSIM.read_text())
    for name, (kinds, security, medium) in ATTACK_FILES.items():
        data = yaml.safe_load((ROOT / "scenarios" / f"{name}.yaml").read_text())
        assert data.pop("name") == name and [f["kind"] for f in data.pop("faults")] == kinds, name
        assert data.pop("security", None) == security, name
        assert data.pop("bus") == {**base["bus"], **({"medium": medium} if medium else {})}, name
        assert data == {k: v for k, v in base.items() if k not in ("name", "bus")}, name
    # each with-and-without pair lists the same attack
    for name in ("attack-spoof", "attack-replay", "attack-falsify"):
        pair = [yaml.safe_load((ROOT / "scenarios" / f"{n}.yaml").read_text())["faults"]
                for n in (name, name + ("-detect" if "falsify" in name else "-secoc"))]
        assert pair[0] == pair[1], name


@pytest.fixture(scope="module")
def ngsim_run() -> RunResult:
    return run_twin(testing.scenario(NGSIM))


@pytest.mark.parametrize("name", ["attack-spoof-secoc", "attack-replay-secoc"])
def test_the_defended_command_attacks_leave_the_ngsim_run_as_it_is(ngsim_run, name):
    """Every forged or replayed command is rejected and the real one applied: the 240 s run is
    the NGSIM run byte for byte (its own seed, so the same channel)."""
    r = run_twin(testing.scenario(ROOT / "scenarios" / f"{name}.yaml"))
    assert trajectory_csv(r) == trajectory_csv(ngsim_run)
    k0, k1 = next((e["k0"], e["k1"]) for e in r.events if e["event"] == "fault_start")
    assert _mac_rejects(r) == [(k, 3, 1) for k in range(k0, k1)]
