"""Scenario files: the one place where configuration is typed and validated.

A scenario is a YAML file (see ``scenarios/ngsim.yaml``).  :func:`load_scenario`
returns a frozen :class:`Scenario` or raises :class:`ScenarioError` with one
line that names the file and the offending key.  Relative paths in a scenario
(leader profile, DBC) are resolved against the scenario file's folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ecu.controller import ControllerParams, Mode

MAX_FOLLOWERS = 63  # what the 11-bit ID plan of dbc/platoon.dbc can address


class ScenarioError(Exception):
    """A scenario that cannot be run; the message is one line naming the key or file."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


PosFloat = Annotated[float, Field(gt=0)]
Prob = Annotated[float, Field(ge=0, le=1)]


class PlatoonConfig(_Strict):
    followers: Annotated[int, Field(ge=1, le=MAX_FOLLOWERS)] = 9
    vehicle_length: PosFloat = 5.0
    #: initial speed of every vehicle, m/s; null = the leader profile's first speed
    initial_speed: Annotated[float, Field(ge=0)] | None = None
    #: initial x_{i-1} - x_i, m; null = h_d v0 + L (equilibrium, zero spacing error)
    initial_spacing: PosFloat | None = None


class LeadInConfig(_Strict):
    """A synthetic lead-in before the recorded profile (not NGSIM data): the leader's speed blends
    from ``from_speed`` to the profile's first speed over ``duration`` s (raised cosine), so the
    platoon can start at the paper's 25 m/s (section V.A) while the recorded data stay unchanged."""

    from_speed: Annotated[float, Field(ge=0)]
    duration: PosFloat


class LeaderConfig(_Strict):
    profile: Path = Path("data/ngsim_i80_leader.csv")
    #: null = none: the run starts with the profile's first sample
    lead_in: LeadInConfig | None = None


class WConfig(_Strict):
    """PD cut-off frequency w_K per mode (Table 1)."""

    CACC1: PosFloat = 0.8
    CACC2: PosFloat = 0.8
    CACC3: PosFloat = 0.9
    ACC: PosFloat = 1.45


class ControllerConfig(_Strict):
    policy: Literal["dift", "fift"] = "dift"
    discretisation: Literal["exact", "literal"] = "exact"
    h_d: PosFloat = 1.0
    L: Annotated[float, Field(ge=0)] = 5.0
    w: WConfig = WConfig()


class PerfectLoss(_Strict):
    model: Literal["perfect"]


class BernoulliLoss(_Strict):
    model: Literal["bernoulli"]
    loss_1hop: Prob
    loss_2hop: Prob | None = None  # null = same as loss_1hop


class DistanceLoss(_Strict):
    """Nakagami-m PDR P(d) with ambient interference (DESIGN section 6)."""

    model: Literal["distance"]
    range_m: PosFloat
    m: Annotated[int, Field(ge=1, le=10)] = 3
    interference: Prob = 0.0
    interference_range_m: PosFloat | None = None


class GilbertElliottLoss(_Strict):
    model: Literal["gilbert_elliott"]
    p_good_to_bad: Prob
    p_bad_to_good: Prob
    loss_good: Prob = 0.0
    loss_bad: Prob = 1.0


LossConfig = Annotated[
    Union[PerfectLoss, BernoulliLoss, DistanceLoss, GilbertElliottLoss],
    Field(discriminator="model"),
]


class OutageConfig(_Strict):
    """A scripted link outage from ``start`` for ``duration`` seconds.

    src/dst null = any: no src and no dst is an all-link blackout.
    """

    start: Annotated[float, Field(ge=0)]
    duration: PosFloat
    src: Annotated[int, Field(ge=0)] | None = None
    dst: Annotated[int, Field(ge=1)] | None = None


class ChannelConfig(_Strict):
    loss: LossConfig = PerfectLoss(model="perfect")
    outages: tuple[OutageConfig, ...] = ()


class BusConfig(_Strict):
    """Which python-can bus the nodes open (the bus factory reads this)."""

    interface: str = "hub"
    channel: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)


class TimingConfig(_Strict):
    mode: Literal["lockstep", "realtime"] = "lockstep"
    speedup: PosFloat = 1.0


class Scenario(_Strict):
    name: str = "scenario"
    seed: int = 0
    dt: PosFloat = 0.1
    #: simulated seconds; null = the whole leader profile
    duration: PosFloat | None = None
    platoon: PlatoonConfig = PlatoonConfig()
    leader: LeaderConfig = LeaderConfig()
    controller: ControllerConfig = ControllerConfig()
    channel: ChannelConfig = ChannelConfig()
    bus: BusConfig = BusConfig()
    timing: TimingConfig = TimingConfig()
    dbc: Path = Path("../dbc/platoon.dbc")
    output_dir: Path = Path("runs")

    @model_validator(mode="after")
    def _links_exist(self) -> "Scenario":
        n = self.platoon.followers
        for i, o in enumerate(self.channel.outages):
            where = f"channel.outages.{i}"
            if o.src is not None and o.src > n:
                raise ValueError(f"{where}.src: vehicle {o.src} does not exist (followers: {n})")
            if o.dst is not None and o.dst > n:
                raise ValueError(f"{where}.dst: vehicle {o.dst} does not exist (followers: {n})")
            if o.src is not None and o.dst is not None and o.dst - o.src not in (1, 2):
                raise ValueError(f"{where}: no V2V link {o.src} -> {o.dst} (links go to the next two followers)")
        lead = self.leader.lead_in
        if lead is not None and abs(round(lead.duration / self.dt) * self.dt - lead.duration) > 1e-9:
            raise ValueError(f"leader.lead_in.duration: {lead.duration} s is not a whole number of steps "
                             f"(dt = {self.dt} s)")
        return self

    def controller_params(self) -> ControllerParams:
        c = self.controller
        return ControllerParams(
            w={m: getattr(c.w, m.name) for m in Mode},
            h_d=c.h_d,
            L=c.L,
            T=self.dt,
            vehicle_length=self.platoon.vehicle_length,
            policy=c.policy,
            discretisation=c.discretisation,
        )

    def steps(self, profile_duration: float) -> int:
        """Number of control steps: the scenario's duration, else the profile's."""
        duration = self.duration if self.duration is not None else profile_duration
        return int(round(duration / self.dt))


def _format_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"] if not (isinstance(p, str) and p in _UNION_TAGS))
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
        if not loc and ":" in msg:
            return msg
    return f"{loc}: {msg}" if loc else msg


_UNION_TAGS = {"perfect", "bernoulli", "distance", "gilbert_elliott"}


def parse_scenario(data: Any, base_dir: Path, source: str = "<scenario>") -> Scenario:
    """Validate a mapping (already read from YAML) and resolve its paths against base_dir."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: a scenario must be a mapping of keys, not {type(data).__name__}")
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {_format_error(exc)}") from None
    sc = sc.model_copy(
        update={
            "leader": sc.leader.model_copy(update={"profile": (base_dir / sc.leader.profile).resolve()}),
            "dbc": (base_dir / sc.dbc).resolve(),
        }
    )
    for key, path in (("leader.profile", sc.leader.profile), ("dbc", sc.dbc)):
        if not path.is_file():
            raise ScenarioError(f"{source}: {key}: file not found: {path}")
    return sc


def load_scenario(path: str | Path) -> Scenario:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read scenario ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ScenarioError(f"{path}: not valid YAML{where}") from None
    return parse_scenario(data, path.parent, str(path))


def dump_scenario(sc: Scenario) -> str:
    """The resolved scenario as YAML (written into every run folder)."""
    return yaml.safe_dump(sc.model_dump(mode="json"), sort_keys=False)
