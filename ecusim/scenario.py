"""Scenario files: the one place where configuration is typed and validated.

A scenario is a YAML file (see ``scenarios/ngsim.yaml``).  :func:`load_scenario`
returns a frozen :class:`Scenario` or raises :class:`ScenarioError` with one
line that names the file and the offending key.  Relative paths in a scenario
(leader profile, DBC) are resolved against the scenario file's folder.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Self

import yaml
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from bus.errors import ConfigError
from bus.protocol import FAULT_KINDS, FRAME_FAULT_MESSAGES, MAX_FOLLOWERS


class ScenarioError(ConfigError):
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
    #: the followers' actuator limits, m/s^2 (null = none): the plant applies a command clamped to
    #: [accel_min, accel_max]; -9 is an emergency stop (about 0.9 g, SUMO's emergencyDecel), +3 the
    #: most a passenger car gives (SUMO's default accel is 2.6)
    accel_min: Annotated[float, Field(lt=0, ge=-50)] | None = -9.0
    accel_max: Annotated[float, Field(gt=0, le=50)] | None = 3.0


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


class TraceLoss(_Strict):
    """Replay recorded decisions: a CSV with the header ``step,src,dst,delivered`` and one row per
    (step, link) that differs from ``default`` (relative paths: from the scenario's folder)."""

    model: Literal["trace"]
    path: Path
    default: bool = True


LossConfig = Annotated[
    PerfectLoss | BernoulliLoss | DistanceLoss | GilbertElliottLoss | TraceLoss,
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


class _Fault(_Strict):
    """When a fault acts: ``start`` (s) or ``at_step``; ``duration`` (s) or ``steps``; no duration =
    until the end of the run."""

    start: Annotated[float, Field(ge=0)] | None = None
    at_step: Annotated[int, Field(ge=0)] | None = None
    duration: PosFloat | None = None
    steps: Annotated[int, Field(ge=1)] | None = None

    #: kinds whose duration is required (a window) or forbidden (permanent)
    _needs_duration: ClassVar[bool | None] = None

    if TYPE_CHECKING:
        # every concrete fault declares its own Literal ``kind``; not a field here, which would
        # move ``kind`` first in every fault's fields (and so in the dumped scenario)
        kind: str

    @model_validator(mode="after")
    def _when(self) -> Self:
        if (self.start is None) == (self.at_step is None):
            raise ValueError("give exactly one of start (s) and at_step")
        if self.duration is not None and self.steps is not None:
            raise ValueError("give at most one of duration (s) and steps")
        has = self.duration is not None or self.steps is not None
        if self._needs_duration is True and not has:
            raise ValueError(f"{self.kind} needs a duration (s) or steps")
        if self._needs_duration is False and has:
            raise ValueError(f"{self.kind} is permanent: no duration (ecu_restart kills and restarts)")
        return self

    def window(self, dt: float) -> tuple[int, int | None]:
        """[first step, end step) of the fault; end None = to the end of the run."""
        if self.at_step is not None:
            k0 = self.at_step
        elif self.start is not None:
            k0 = int(round(self.start / dt))
        else:  # unreachable once validated (_when)
            raise ValueError("give exactly one of start (s) and at_step")
        if self.steps is not None:
            return k0, k0 + self.steps
        if self.duration is not None:
            return k0, k0 + max(1, int(round(self.duration / dt)))
        return k0, None


Vehicle = Annotated[int, Field(ge=1)]


class LinkDown(_Fault):
    """One V2V link src -> dst delivers nothing."""

    kind: Literal["link_down"]
    src: Annotated[int, Field(ge=0)]
    dst: Vehicle


class V2VBlackout(_Fault):
    """No V2V link delivers."""

    kind: Literal["v2v_blackout"]


class BurstLoss(_Fault):
    """A Gilbert-Elliott loss episode on top of the channel's loss model (its own seeded stream);
    src/dst null = every link."""

    kind: Literal["burst_loss"]
    p_good_to_bad: Prob = 0.3
    p_bad_to_good: Prob = 0.2
    loss_good: Prob = 0.0
    loss_bad: Prob = 1.0
    src: Annotated[int, Field(ge=0)] | None = None
    dst: Vehicle | None = None


class V2VDelay(_Fault):
    """Real time only: the channel forwards every delivered BSM ``delay`` s late."""

    kind: Literal["v2v_delay"]
    delay: PosFloat


class EcuCrash(_Fault):
    """ECU process ``vehicle`` is killed (SIGKILL) and stays dead."""

    kind: Literal["ecu_crash"]
    vehicle: Vehicle
    _needs_duration: ClassVar[bool | None] = False


class EcuHang(_Fault):
    """ECU process ``vehicle`` is stopped (SIGSTOP) for the duration, then continued (SIGCONT)."""

    kind: Literal["ecu_hang"]
    vehicle: Vehicle
    _needs_duration: ClassVar[bool | None] = True


class EcuRestart(_Fault):
    """ECU process ``vehicle`` is killed, and a new one is started after the duration (downtime)."""

    kind: Literal["ecu_restart"]
    vehicle: Vehicle
    _needs_duration: ClassVar[bool | None] = True


class FrameCorrupt(_Fault):
    """The sender flips ``bits`` bits of every frame of ``message`` (an E2E-protected one).
    At most 3: the profile 2 CRC-8 (0x2F) detects every error of up to 3 bits in a classic
    frame; with more, some corrupted frames would pass as valid."""

    kind: Literal["frame_corrupt"]
    message: str
    bits: Annotated[int, Field(ge=1, le=3)] = 1


class FrameDrop(_Fault):
    """Frames of ``message`` never reach the bus."""

    kind: Literal["frame_drop"]
    message: str


class BabblingNode(_Fault):
    """A rogue node floods the bus with ``frame_id`` frames at ``rate_hz`` (null = as many
    8-byte frames per second as the DBC's bitrate carries)."""

    kind: Literal["babbling_node"]
    frame_id: Annotated[int, Field(ge=0, le=0x7FF)] = 0x000
    rate_hz: PosFloat | None = None
    _needs_duration: ClassVar[bool | None] = True


class NodeBusOff(_Fault):
    """``node`` (ecuN or channel) loses its bus connection for the duration, then reconnects."""

    kind: Literal["node_bus_off"]
    node: str
    _needs_duration: ClassVar[bool | None] = True


class RadarDropout(_Fault):
    """Follower ``vehicle``'s radar reports no target (Valid = 0)."""

    kind: Literal["radar_dropout"]
    vehicle: Vehicle


class RadarNoise(_Fault):
    """Gaussian noise on follower ``vehicle``'s radar (seeded per fault and step)."""

    kind: Literal["radar_noise"]
    vehicle: Vehicle
    sigma_range: Annotated[float, Field(ge=0)] = 0.5
    sigma_rate: Annotated[float, Field(ge=0)] = 0.1


FaultConfig = Annotated[
    LinkDown | V2VBlackout | BurstLoss | V2VDelay | EcuCrash | EcuHang | EcuRestart | FrameCorrupt | FrameDrop
    | BabblingNode | NodeBusOff | RadarDropout | RadarNoise,
    Field(discriminator="kind"),
]


def parse_fault(data: Any) -> FaultConfig:
    """One fault from a mapping (the pytest API's faults in code); ScenarioError on bad input."""
    try:
        return TypeAdapter(FaultConfig).validate_python(data)
    except ValidationError as exc:
        raise ScenarioError(f"fault: {_format_error(exc)}") from None


class PlantFailSafe(_Strict):
    """The plant's fallback when a follower's command is missing: hold the last command for
    ``hold_s``, then ramp (``jerk``) to ``decel`` and brake to standstill."""

    hold_s: Annotated[float, Field(ge=0)] = 0.3
    decel: PosFloat = 2.0
    jerk: PosFloat = 2.5


class EcuFailSafe(_Strict):
    """An ECU without fresh radar or ego frames dead-reckons them for ``sensor_timeout_s``, then
    goes to FAULT and ramps (``max_jerk``) to ``decel``; after a restart or whenever its
    commands were not applied it ramps from the applied acceleration at ``max_jerk``."""

    sensor_timeout_s: Annotated[float, Field(ge=0)] = 0.5
    decel: PosFloat = 2.0
    max_jerk: PosFloat = 2.5


class FailSafeConfig(_Strict):
    plant: PlantFailSafe = PlantFailSafe()
    ecu: EcuFailSafe = EcuFailSafe()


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
    faults: tuple[FaultConfig, ...] = ()
    failsafe: FailSafeConfig = FailSafeConfig()
    dbc: Path = Path("../dbc/platoon.dbc")
    output_dir: Path = Path("runs")

    @model_validator(mode="after")
    def _links_exist(self) -> Scenario:
        n = self.platoon.followers
        for i, o in enumerate(self.channel.outages):
            where = f"channel.outages.{i}"
            if o.src is not None and o.src > n:
                raise ValueError(f"{where}.src: vehicle {o.src} does not exist (followers: {n})")
            if o.dst is not None and o.dst > n:
                raise ValueError(f"{where}.dst: vehicle {o.dst} does not exist (followers: {n})")
            if o.src is not None and o.dst is not None and o.dst - o.src not in (1, 2):
                raise ValueError(f"{where}: no V2V link {o.src} -> {o.dst} (links go to the next two followers)")
        for i, f in enumerate(self.faults):
            check_fault(f, n, self.timing.mode, f"faults.{i}")
            for key in ("start", "duration"):
                value = getattr(f, key)
                if value is not None and abs(round(value / self.dt) * self.dt - value) > 1e-9:
                    raise ValueError(f"faults.{i}.{key}: {value} s is not a whole number of steps (dt = {self.dt} s)")
        check_overlaps(self.faults, self.dt)
        lead = self.leader.lead_in
        if lead is not None and abs(round(lead.duration / self.dt) * self.dt - lead.duration) > 1e-9:
            raise ValueError(f"leader.lead_in.duration: {lead.duration} s is not a whole number of steps "
                             f"(dt = {self.dt} s)")
        return self

    def steps(self, profile_duration: float) -> int:
        """Number of control steps: the scenario's duration, else the profile's."""
        duration = self.duration if self.duration is not None else profile_duration
        return int(round(duration / self.dt))


def check_fault(f: FaultConfig, followers: int, timing: str, where: str = "fault") -> None:
    """The checks of a fault that need the platoon: vehicles, links, messages, nodes exist."""
    n = followers
    vehicle: int | None = getattr(f, "vehicle", None)
    if vehicle is not None and vehicle > n:
        raise ValueError(f"{where}.vehicle: vehicle {vehicle} does not exist (followers: {n})")
    src: int | None = getattr(f, "src", None)
    dst: int | None = getattr(f, "dst", None)
    if src is not None and src > n:
        raise ValueError(f"{where}.src: vehicle {src} does not exist (followers: {n})")
    if dst is not None and dst > n:
        raise ValueError(f"{where}.dst: vehicle {dst} does not exist (followers: {n})")
    if src is not None and dst is not None and dst - src not in (1, 2):
        raise ValueError(f"{where}: no V2V link {src} -> {dst} (links go to the next two followers)")
    if f.kind == "v2v_delay" and timing != "realtime":
        raise ValueError(f"{where}: v2v_delay needs timing.mode realtime (lockstep has no wall clock to delay on)")
    if f.kind in ("frame_corrupt", "frame_drop"):
        m = re.fullmatch(r"([A-Za-z0-9]+_[A-Za-z0-9]+)_(0|[1-9]\d*)", f.message)
        if m is None or m.group(1) not in FRAME_FAULT_MESSAGES:
            raise ValueError(f"{where}.message: {f.message!r} is not one of "
                             f"{', '.join(p + '_<i>' for p in FRAME_FAULT_MESSAGES)}")
        base, i = m.group(1), int(m.group(2))
        lo = 0 if base == "V2V_BSM" else 1
        if not lo <= i <= n:
            raise ValueError(f"{where}.message: {f.message} does not exist (followers: {n})")
        if f.kind == "frame_corrupt" and not FRAME_FAULT_MESSAGES[base]:
            raise ValueError(f"{where}.message: {f.message} has no E2E CRC, so corruption would go undetected; "
                             "corrupt ECU_AccelCmd_<i> or V2V_BSM_<j>")
    if f.kind == "node_bus_off":
        m = re.fullmatch(r"ecu([1-9]\d*)", f.node)
        if f.node != "channel" and (m is None or not 1 <= int(m.group(1)) <= n):
            raise ValueError(f"{where}.node: {f.node!r} is not channel or ecu1..ecu{n}")


def _process_target(f: FaultConfig) -> str | None:
    """The process a process fault acts on ('ecu3', 'channel', 'babbler'), else None."""
    if f.kind in ("ecu_crash", "ecu_hang", "ecu_restart"):
        return f"ecu{f.vehicle}"
    if f.kind == "node_bus_off":
        return f.node
    if f.kind == "babbling_node":
        return "babbler"
    return None


def check_overlaps(faults: Iterable[FaultConfig], dt: float, first_new: int | None = None) -> None:
    """Process faults on one process must not overlap (and nothing follows a crash): the
    supervisor acts on each edge, so two at once would leave the process in neither state.
    ``first_new``: only the faults from that index on are new (injected ones)."""
    spans: dict[str, list[tuple[int, float, int]]] = {}
    for i, f in enumerate(faults):
        target = _process_target(f)
        if target is None:
            continue
        k0, k1 = f.window(dt)
        spans.setdefault(target, []).append((k0, float("inf") if k1 is None else k1, i))
    for target, ws in spans.items():
        ws.sort()
        for (a0, a1, i), (b0, _b1, j) in pairwise(ws):
            if b0 < a1 and (first_new is None or max(i, j) >= first_new):
                later = max(i, j)
                raise ValueError(f"faults.{later}: overlaps faults.{min(i, j)} on {target} (steps {a0}.."
                                 f"{'end' if a1 == float('inf') else int(a1)}); one process fault at a time")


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


_UNION_TAGS = {"perfect", "bernoulli", "distance", "gilbert_elliott", "trace", *FAULT_KINDS}


def parse_scenario(data: Any, base_dir: Path, source: str = "<scenario>") -> Scenario:
    """Validate a mapping (already read from YAML) and resolve its paths against base_dir."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: a scenario must be a mapping of keys, not {type(data).__name__}")
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {_format_error(exc)}") from None
    update: dict[str, Any] = {
        "leader": sc.leader.model_copy(update={"profile": (base_dir / sc.leader.profile).resolve()}),
        "dbc": (base_dir / sc.dbc).resolve(),
    }
    files = [("leader.profile", update["leader"].profile), ("dbc", update["dbc"])]
    if isinstance(sc.channel.loss, TraceLoss):
        trace = sc.channel.loss.model_copy(update={"path": (base_dir / sc.channel.loss.path).resolve()})
        update["channel"] = sc.channel.model_copy(update={"loss": trace})
        files.append(("channel.loss.path", trace.path))
    sc = sc.model_copy(update=update)
    for key, path in files:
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
