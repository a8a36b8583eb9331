"""Turn a validated :class:`Scenario` into the pure core objects.

The twin and the node processes build their controllers, channel and initial
state here, so both start from exactly the same objects.
"""

from __future__ import annotations

from dataclasses import dataclass

from bus import loss
from ecu.controller import Controller
from ecusim.scenario import (
    BernoulliLoss,
    DistanceLoss,
    GilbertElliottLoss,
    PerfectLoss,
    Scenario,
    ScenarioError,
)
from plant.leader import LeaderProfile, ProfileError


def loss_model(sc: Scenario) -> loss.LossModel:
    cfg = sc.channel.loss
    if isinstance(cfg, PerfectLoss):
        return loss.Perfect()
    if isinstance(cfg, BernoulliLoss):
        return loss.Bernoulli(cfg.loss_1hop, cfg.loss_2hop)
    if isinstance(cfg, DistanceLoss):
        return loss.DistancePDR(cfg.range_m, cfg.m, cfg.interference, cfg.interference_range_m)
    if isinstance(cfg, GilbertElliottLoss):
        return loss.GilbertElliott(cfg.p_good_to_bad, cfg.p_bad_to_good, cfg.loss_good, cfg.loss_bad)
    raise AssertionError(f"unhandled loss model {cfg!r}")


def step_of(sc: Scenario, t: float) -> int:
    return int(round(t / sc.dt))


def outages(sc: Scenario) -> list[loss.Outage]:
    return [
        loss.Outage(step_of(sc, o.start), step_of(sc, o.start + o.duration), o.src, o.dst)
        for o in sc.channel.outages
    ]


def channel(sc: Scenario) -> loss.Channel:
    links = loss.platoon_links(sc.platoon.followers)
    return loss.Channel(links, loss_model(sc), seed=sc.seed, outages=outages(sc))


def controllers(sc: Scenario) -> list[Controller]:
    """Controllers for followers 1..N (index 0 of the list is follower 1)."""
    params = sc.controller_params()
    return [Controller(params, i) for i in range(1, sc.platoon.followers + 1)]


@dataclass(frozen=True)
class Start:
    profile: LeaderProfile
    steps: int
    x0: list[float]  # initial front-bumper positions, leader first
    v0: list[float]


def start(sc: Scenario) -> Start:
    """Leader profile, number of steps and the initial platoon state.

    Every vehicle starts at v0 (default: the leader's first speed, the lead-in's if there is one), spaced
    x_{i-1} - x_i = h_d v0 + L (zero spacing error, eq. 5) unless the scenario
    sets initial_spacing.
    """
    try:
        profile = LeaderProfile.load(sc.leader.profile)
    except ProfileError as exc:
        raise ScenarioError(f"leader.profile: {exc}") from None
    lead = sc.leader.lead_in
    if lead is not None:  # a synthetic lead-in before the recorded data (scenario key leader.lead_in)
        profile = profile.with_lead_in(lead.from_speed, lead.duration)
    if abs(profile.dt - sc.dt) > 1e-9:
        raise ScenarioError(f"dt: {sc.dt} s differs from the leader profile's step {profile.dt} s")
    steps = sc.steps(profile.duration)
    if steps > len(profile.v) - 1:
        raise ScenarioError(
            f"duration: {sc.duration} s is longer than the leader profile ({profile.duration} s)"
        )
    v_start = float(profile.v[0]) if sc.platoon.initial_speed is None else sc.platoon.initial_speed
    spacing = sc.platoon.initial_spacing
    if spacing is None:
        spacing = sc.controller.h_d * v_start + sc.controller.L
    n = sc.platoon.followers
    x0 = [-i * spacing for i in range(n + 1)]
    v0 = [float(profile.v[0])] + [v_start] * n
    return Start(profile=profile, steps=steps, x0=x0, v0=v0)
