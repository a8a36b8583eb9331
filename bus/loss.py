"""V2V channel loss models: a pure, deterministic, seeded core (DESIGN section 6).

Vehicles are indexed 0 (leader) .. N. A link ``(src, dst)`` carries src's BSM of one step
to dst; in a platoon dst is src+1 or src+2. Each step a :class:`Channel` asks its
:class:`LossModel` which links deliver, then applies scripted :class:`Outage` faults on top.

Determinism (DESIGN sections 3 and 7): the emulator process and the in-process twin must make
bit-identical decisions for one seed. Therefore all randomness comes from the Channel's own
``numpy.random.Generator(PCG64(seed))`` and every model consumes a *fixed* number of draws per
step, independent of outcomes and of outages:

==============  ================================
model           draws per step (n = len(links))
==============  ================================
Perfect         0
Bernoulli       n
DistancePDR     n
GilbertElliott  2n (decision row, then transition row)
Trace           0
==============  ================================

No I/O happens here; logging the decisions is the caller's job.
"""

from __future__ import annotations

import functools
import math
from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

Link = tuple[int, int]

__all__ = [
    "Link",
    "platoon_links",
    "nakagami_pdr",
    "LossModel",
    "Perfect",
    "Bernoulli",
    "DistancePDR",
    "GilbertElliott",
    "Trace",
    "Outage",
    "Channel",
]


def platoon_links(followers: int) -> list[Link]:
    """All links (j, j+1) and (j, j+2) with dst <= followers, sorted by (dst, src).

    ``platoon_links(3) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]``.
    """
    if isinstance(followers, bool) or not isinstance(followers, int) or followers < 0:
        raise ValueError(f"followers must be a non-negative int, got {followers!r}")
    return [(src, dst) for dst in range(1, followers + 1) for src in (dst - 2, dst - 1) if src >= 0]


# --------------------------------------------------------------------------- validation helpers


def _prob(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}") from None
    if not 0.0 <= v <= 1.0:  # also rejects NaN
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    return v


def _positive(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}") from None
    if not (v > 0.0 and math.isfinite(v)):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def _int(name: str, value, minimum: int | None = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


class _LinkIndex:
    """src/dst index arrays for one links sequence, cached by object identity (hot path)."""

    __slots__ = ("links", "src", "dst", "vehicles")

    def __init__(self, links: Sequence[Link]):
        self.links = links
        self.src = np.fromiter((s for s, _ in links), dtype=np.intp, count=len(links))
        self.dst = np.fromiter((d for _, d in links), dtype=np.intp, count=len(links))
        self.vehicles = int(max(self.src.max(), self.dst.max())) + 1 if len(links) else 0


# --------------------------------------------------------------------------- models


class LossModel(ABC):
    """A per-step delivery decision for a list of links (DESIGN section 6).

    Subclasses draw a fixed number of values from ``rng`` per call (see module docstring).
    Stateful models (GilbertElliott) bind their state to the first links sequence they see:
    use one model instance per Channel.
    """

    _index: _LinkIndex | None = None

    def _links(self, links: Sequence[Link]) -> _LinkIndex:
        idx = self._index
        if idx is None or idx.links is not links:
            idx = _LinkIndex(links)
            self._index = idx
        return idx

    @abstractmethod
    def deliver(
        self,
        step: int,
        rng: np.random.Generator,
        links: Sequence[Link],
        positions: Sequence[float],
    ) -> np.ndarray:
        """Bool array, one entry per link: True = that step's BSM is delivered.

        ``positions[v]`` is vehicle v's position in metres (only DistancePDR uses it).
        """


class Perfect(LossModel):
    """Every BSM is delivered; consumes no random draws."""

    def deliver(self, step, rng, links, positions):
        return np.ones(len(links), dtype=bool)

    def __repr__(self) -> str:
        return "Perfect()"


class Bernoulli(LossModel):
    """Independent loss per link per step, by hop distance: dst-src == 1 uses ``loss_1hop``,
    >= 2 uses ``loss_2hop`` (default: same as ``loss_1hop``). One draw per link per step."""

    def __init__(self, loss_1hop: float, loss_2hop: float | None = None):
        self.loss_1hop = _prob("loss_1hop", loss_1hop)
        self.loss_2hop = self.loss_1hop if loss_2hop is None else _prob("loss_2hop", loss_2hop)
        self._loss_for: object = None
        self._loss = np.empty(0)

    def deliver(self, step, rng, links, positions):
        idx = self._links(links)
        if self._loss_for is not idx:
            hop = idx.dst - idx.src
            self._loss = np.where(hop >= 2, self.loss_2hop, self.loss_1hop)
            self._loss_for = idx
        return rng.random(len(links)) >= self._loss

    def __repr__(self) -> str:
        return f"Bernoulli(loss_1hop={self.loss_1hop}, loss_2hop={self.loss_2hop})"


@functools.cache
def _inv_factorials(m: int) -> tuple[np.ndarray, ...]:
    # 1/i! as 0-d arrays: array-with-0-d-array ufuncs are faster than array-with-float ones
    return tuple(np.array(1.0 / math.factorial(i)) for i in range(m))


def _nakagami_series(mx: np.ndarray, m: int) -> np.ndarray:
    """exp(-mx) * sum_{i<m} mx^i / i!, the sum by Horner's rule (mx: float array, reused)."""
    c = _inv_factorials(m)
    total = np.exp(-mx)
    if m == 1:
        return total
    acc = mx * c[m - 1]
    for i in range(m - 2, -1, -1):
        acc += c[i]
        if i:
            acc *= mx
    acc *= total
    return acc


def nakagami_pdr(d, range_m: float, m: int = 3):
    """Nakagami-m packet delivery ratio at distance ``d`` (scalar or array), nominal range R.

    With x = (d/R)^2: P = exp(-m x) * sum_{i<m} (m x)^i / i!. For m = 3:
    P = exp(-3x)(1 + 3x + 4.5x^2) (DESIGN section 6).
    """
    r = np.asarray(d, dtype=float) / range_m
    p = _nakagami_series(np.asarray(m * r * r, dtype=float), m)
    return float(p) if np.ndim(p) == 0 else p


class DistancePDR(LossModel):
    """Distance-dependent delivery (Nakagami-m) with ambient interference (DESIGN section 6).

    Delivery probability of link (src, dst):
    ``pdr(|x_src - x_dst|) * (1 - interference) ** n``, where n is the number of vehicles
    other than src and dst within ``interference_range_m`` (default ``range_m``) of dst;
    every vehicle in ``positions`` is taken to transmit in every step. One draw per link.
    """

    def __init__(
        self,
        range_m: float,
        m: float = 3.0,
        interference: float = 0.0,
        interference_range_m: float | None = None,
    ):
        self.range_m = _positive("range_m", range_m)
        try:
            m_ok = float(m) == int(m) and int(m) >= 1
        except (TypeError, ValueError, OverflowError):
            m_ok = False
        if isinstance(m, bool) or not m_ok:
            raise ValueError(f"m must be a positive integer (Nakagami shape), got {m!r}")
        self.m = int(m)
        self.interference = _prob("interference", interference)
        self.interference_range_m = (
            self.range_m
            if interference_range_m is None
            else _positive("interference_range_m", interference_range_m)
        )
        self._keep = 1.0 - self.interference
        self._m_over_r2 = np.array(self.m / (self.range_m * self.range_m))
        self._r_i = np.array(self.interference_range_m)
        self._keep_pow = np.empty(0)  # (1 - interference) ** k, k = 0 .. vehicles

    def pdr(self, d):
        """Interference-free delivery ratio at distance ``d`` (pure; scalar or array)."""
        return nakagami_pdr(d, self.range_m, self.m)

    def probabilities(self, links: Sequence[Link], positions: Sequence[float]) -> np.ndarray:
        """Delivery probability of every link for the given positions (no randomness)."""
        idx = self._links(links)
        x = np.asarray(positions, dtype=float)
        if x.ndim != 1 or len(x) < idx.vehicles:
            raise ValueError(f"positions must hold at least {idx.vehicles} floats, got {x.shape}")
        xd = x[idx.dst]
        d = x[idx.src] - xd
        y = d * d
        y *= self._m_over_r2
        p = _nakagami_series(y, self.m)
        if self.interference > 0.0:
            # within[v] = vehicles (v itself included) within r of v; n = within[dst] - 1 - [src near dst]
            near = np.abs(np.subtract.outer(x, x)) <= self._r_i
            within = np.add.reduce(near, axis=1)
            n1 = within[idx.dst] - near[idx.dst, idx.src]  # = n + 1
            if len(self._keep_pow) <= len(x):  # table[n + 1] = (1 - interference) ** n
                self._keep_pow = self._keep ** np.arange(-1.0, len(x) + 1)
            p *= self._keep_pow[n1]
        return p

    def deliver(self, step, rng, links, positions):
        return rng.random(len(links)) < self.probabilities(links, positions)

    def __repr__(self) -> str:
        return (
            f"DistancePDR(range_m={self.range_m}, m={self.m}, interference={self.interference}, "
            f"interference_range_m={self.interference_range_m})"
        )


class GilbertElliott(LossModel):
    """Burst loss: an independent two-state (good/bad) Markov chain per link.

    Per step and link, in this order: (1) loss decision in the *current* state (lost with
    probability ``loss_good`` / ``loss_bad``), (2) state transition (good->bad with
    ``p_good_to_bad``, bad->good with ``p_bad_to_good``) for the next step. Draws per step:
    ``rng.random((2, n))``, row 0 for decisions, row 1 for transitions.

    Stationary loss rate: (p_bg * loss_good + p_gb * loss_bad) / (p_gb + p_bg). With
    loss_good=0, loss_bad=1 the mean loss burst is 1 / p_bad_to_good steps.
    """

    def __init__(
        self,
        p_good_to_bad: float,
        p_bad_to_good: float,
        loss_good: float = 0.0,
        loss_bad: float = 1.0,
        start_bad: bool = False,
    ):
        self.p_good_to_bad = _prob("p_good_to_bad", p_good_to_bad)
        self.p_bad_to_good = _prob("p_bad_to_good", p_bad_to_good)
        self.loss_good = _prob("loss_good", loss_good)
        self.loss_bad = _prob("loss_bad", loss_bad)
        if not isinstance(start_bad, (bool, np.bool_)):
            raise ValueError(f"start_bad must be a bool, got {start_bad!r}")
        self.start_bad = bool(start_bad)
        self._loss = np.array([self.loss_good, self.loss_bad])
        self._p_leave = np.array([self.p_good_to_bad, self.p_bad_to_good])
        self._state_links: Sequence[Link] | None = None
        self.bad = np.empty(0, dtype=bool)  # current state per link (True = bad)

    def stationary_loss(self) -> float:
        """Long-run loss rate (NaN-free: a chain that never moves keeps its start state)."""
        gb, bg = self.p_good_to_bad, self.p_bad_to_good
        if gb + bg == 0.0:
            return self.loss_bad if self.start_bad else self.loss_good
        return (bg * self.loss_good + gb * self.loss_bad) / (gb + bg)

    def deliver(self, step, rng, links, positions):
        if self._state_links is None:
            self._state_links = links
            self.bad = np.full(len(links), self.start_bad, dtype=bool)
        elif links is not self._state_links and tuple(links) != tuple(self._state_links):
            raise ValueError("links changed: a GilbertElliott instance keeps per-link state")
        u = rng.random((2, len(links)))
        state = self.bad.view(np.int8)  # 0 = good, 1 = bad
        delivered = u[0] >= self._loss[state]
        self.bad = (u[1] < self._p_leave[state]) ^ self.bad  # leave: good->bad or bad->good
        return delivered

    def __repr__(self) -> str:
        return (
            f"GilbertElliott(p_good_to_bad={self.p_good_to_bad}, p_bad_to_good="
            f"{self.p_bad_to_good}, loss_good={self.loss_good}, loss_bad={self.loss_bad}, "
            f"start_bad={self.start_bad})"
        )


class Trace(LossModel):
    """Replay a recorded loss pattern exactly; consumes no random draws.

    ``trace`` is a mapping ``{(step, src, dst): delivered}`` or an iterable of rows
    ``(step, src, dst, delivered)`` (e.g. a K x 4 array). Anything not in the trace is
    ``default`` (delivered unless told otherwise).
    """

    def __init__(self, trace: Mapping[tuple[int, int, int], bool] | Iterable, default: bool = True):
        rows: Iterable[tuple[Any, Any]]
        if isinstance(trace, Mapping):
            rows = trace.items()
        else:
            table: Iterable[Any] = trace  # mypy keeps the Mapping member in this branch; these are rows
            rows = ((r[:3], r[3]) for r in table)
        self.default = bool(default)
        self._by_step: dict[int, dict[Link, bool]] = {}
        for key, ok in rows:
            if len(key) != 3:
                raise ValueError(f"trace keys must be (step, src, dst), got {key!r}")
            step, src, dst = (int(v) for v in key)
            self._by_step.setdefault(step, {})[(src, dst)] = bool(ok)

    @classmethod
    def from_decisions(
        cls, links: Sequence[Link], decisions, start_step: int = 0
    ) -> Trace:
        """Trace from a (steps x links) bool array, row r being step ``start_step + r``."""
        dec = np.asarray(decisions, dtype=bool)
        if dec.ndim != 2 or dec.shape[1] != len(links):
            raise ValueError(f"decisions must have shape (steps, {len(links)}), got {dec.shape}")
        return cls(
            {
                (start_step + r, s, d): bool(dec[r, c])
                for r in range(dec.shape[0])
                for c, (s, d) in enumerate(links)
            }
        )

    def deliver(self, step, rng, links, positions):
        at = self._by_step.get(step)
        if at is None:
            return np.full(len(links), self.default, dtype=bool)
        return np.fromiter(
            (at.get((s, d), self.default) for s, d in links), dtype=bool, count=len(links)
        )


# --------------------------------------------------------------------------- channel


@dataclass(frozen=True)
class Outage:
    """Scripted fault: links matching (src, dst) deliver nothing for steps in
    [start_step, end_step). None matches any vehicle, so ``Outage(a, b)`` blacks out every
    link and ``Outage(a, b, src=j)`` everything j sends."""

    start_step: int
    end_step: int  # exclusive
    src: int | None = None
    dst: int | None = None

    def __post_init__(self):
        _int("start_step", self.start_step, minimum=None)
        _int("end_step", self.end_step, minimum=None)
        if self.end_step < self.start_step:
            raise ValueError(
                f"end_step ({self.end_step}) must be >= start_step ({self.start_step})"
            )
        if self.src is not None:
            _int("src", self.src)
        if self.dst is not None:
            _int("dst", self.dst)

    def matches(self, link: Link) -> bool:
        return (self.src is None or self.src == link[0]) and (
            self.dst is None or self.dst == link[1]
        )


class Channel:
    """The V2V medium for one run (DESIGN section 6): a loss model, its own seeded stream
    ``Generator(PCG64(seed))``, scripted outages on top, and per-link counters.

    ``step`` must be called once per simulation step with strictly increasing step numbers.
    An outage forces False but the model is still called, so the random stream stays aligned.
    ``attempted`` / ``delivered`` are int arrays aligned with ``links``.
    """

    def __init__(
        self,
        links: Sequence[Link],
        model: LossModel,
        seed: int,
        outages: Sequence[Outage] = (),
    ):
        links = tuple((int(s), int(d)) for s, d in links)
        for s, d in links:
            if s < 0 or d <= s:
                raise ValueError(f"links must be (src, dst) with 0 <= src < dst, got {(s, d)!r}")
        if len(set(links)) != len(links):
            raise ValueError("links must not contain duplicates")
        if not isinstance(model, LossModel):
            raise ValueError(f"model must be a LossModel, got {model!r}")
        _int("seed", seed)
        self.links = links
        self.model = model
        self.seed = int(seed)
        self.rng = np.random.Generator(np.random.PCG64(self.seed))
        self.outages = tuple(outages)
        for o in self.outages:
            if not isinstance(o, Outage):
                raise ValueError(f"outages must contain Outage objects, got {o!r}")
        self._outage_masks = [
            (o.start_step, o.end_step, np.array([o.matches(link) for link in links], dtype=bool))
            for o in self.outages
        ]
        self._steps = 0
        self._last_step: int | None = None
        self.delivered = np.zeros(len(links), dtype=np.int64)

    @property
    def attempted(self) -> np.ndarray:
        """BSMs offered per link (every link carries one per step)."""
        return np.full(len(self.links), self._steps, dtype=np.int64)

    def step(self, step: int, positions: Sequence[float], down: np.ndarray | None = None) -> np.ndarray:
        """Delivery decision for every link at ``step`` (bool array aligned with ``links``);
        ``down``: links a fault takes down this step (True = lost), applied like an outage."""
        if self._last_step is not None and step <= self._last_step:
            raise ValueError(f"step must increase: got {step} after {self._last_step}")
        self._last_step = step
        out = self.model.deliver(step, self.rng, self.links, positions)
        for start, end, mask in self._outage_masks:
            if start <= step < end:
                out = out & ~mask
        if down is not None:
            out = out & ~down
        self._steps += 1
        self.delivered += out
        return out

    def pdr(self) -> dict[Link, float]:
        """Empirical delivery ratio per link (NaN before the first step)."""
        n = self._steps
        return {
            link: (float(k) / n if n else math.nan) for link, k in zip(self.links, self.delivered, strict=True)
        }
