"""Tests for bus/loss.py (DESIGN section 6). Statistical bounds are 4 standard errors derived
from the model parameters (binomial, or the Markov-chain asymptotic variance), never from the
code's own output; all seeds are fixed, so every test is deterministic."""

import math

import numpy as np
import pytest

from bus.loss import (
    Bernoulli,
    Channel,
    DistancePDR,
    GilbertElliott,
    Outage,
    Perfect,
    Trace,
    nakagami_pdr,
    platoon_links,
)


def run(channel, steps, positions=(0.0,) * 16, start=0):
    """(steps x links) bool array of decisions."""
    return np.array([channel.step(k, positions) for k in range(start, start + steps)])


# ---------------------------------------------------------------------------- links


def test_platoon_links_order():
    # sorted by (dst, src): dst 1 <- 0; dst 2 <- 0, 1; dst 3 <- 1, 2
    assert platoon_links(3) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
    assert platoon_links(1) == [(0, 1)]
    assert platoon_links(0) == []
    assert len(platoon_links(9)) == 1 + 2 * 8


# ---------------------------------------------------------------------------- Perfect / Bernoulli


def test_perfect_delivers_everything():
    ch = Channel(platoon_links(5), Perfect(), seed=0)
    assert run(ch, 100).all()
    assert set(ch.pdr().values()) == {1.0}
    assert (ch.attempted == 100).all() and (ch.delivered == 100).all()


def test_bernoulli_loss_rates_per_hop():
    steps = 20_000
    links = platoon_links(3)
    dec = run(Channel(links, Bernoulli(0.2, 0.5), seed=1), steps)
    hop = np.array([d - s for s, d in links])
    for h, loss in ((1, 0.2), (2, 0.5)):
        n = steps * int((hop == h).sum())  # 3 one-hop links, 2 two-hop links
        rate = 1.0 - dec[:, hop == h].mean()
        assert abs(rate - loss) < 4 * math.sqrt(loss * (1 - loss) / n)


def test_bernoulli_defaults_and_extremes():
    assert Bernoulli(0.3).loss_2hop == 0.3
    dec = run(Channel(platoon_links(4), Bernoulli(0.0, 1.0), seed=2), 50)
    one_hop = np.array([d - s == 1 for s, d in platoon_links(4)])
    assert dec[:, one_hop].all() and not dec[:, ~one_hop].any()


def test_bernoulli_uses_the_channel_stream_one_draw_per_link():
    links = platoon_links(4)
    ch = Channel(links, Bernoulli(0.25, 0.4), seed=11)
    ref = np.random.Generator(np.random.PCG64(11))
    loss = np.array([0.25 if d - s == 1 else 0.4 for s, d in links])
    for k in range(200):
        assert np.array_equal(ch.step(k, ()), ref.random(len(links)) >= loss)


# ---------------------------------------------------------------------------- DistancePDR


def test_nakagami_pdr_values():
    R = 250.0
    model = DistancePDR(R)
    assert model.pdr(0.0) == 1.0
    assert model.pdr(R) == pytest.approx(math.exp(-3) * (1 + 3 + 4.5), rel=1e-12)
    assert model.pdr(R) == pytest.approx(0.42319, abs=1e-5)
    # d = R/2: x = 1/4, exp(-3/4) * (1 + 3/4 + 4.5/16)
    assert model.pdr(R / 2) == pytest.approx(math.exp(-0.75) * (1 + 0.75 + 4.5 / 16), rel=1e-12)
    d = np.linspace(0, 3 * R, 200)
    p = model.pdr(d)
    assert np.all(np.diff(p) < 0) and p[-1] > 0
    x = (d / R) ** 2
    np.testing.assert_allclose(DistancePDR(R, m=1).pdr(d), np.exp(-x), rtol=1e-12)
    np.testing.assert_allclose(nakagami_pdr(d, R, 2), np.exp(-2 * x) * (1 + 2 * x), rtol=1e-12)
    assert DistancePDR(R, m=3.0).m == 3


def test_distance_pdr_empirical():
    R, steps = 200.0, 10_000
    links = [(0, 1), (0, 2), (1, 2)]
    positions = [0.0, -R / 2, -R]  # distances R/2, R, R/2
    p_half = math.exp(-0.75) * (1 + 0.75 + 4.5 / 16)
    p_full = math.exp(-3) * 8.5
    dec = run(Channel(links, DistancePDR(R), seed=3), steps, positions)
    for col, p in enumerate((p_half, p_full, p_half)):
        assert abs(dec[:, col].mean() - p) < 4 * math.sqrt(p * (1 - p) / steps)


def test_distance_pdr_interference_counts():
    # range 100 m, interference radius 50 m, 10 % failure per other transmitter in radius.
    # Positions: v0 0, v1 -30, v2 -60, v3 -90, v4 -200. Within 50 m of each receiver:
    #   v1: {v0, v2}   v2: {v1, v3}   v3: {v2}   v4: {}
    # n (others than src and dst): (0,1) 1  (0,2) 2  (1,2) 1  (1,3) 1  (2,3) 0  (2,4) 0  (3,4) 0
    links = platoon_links(4)
    assert links == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3), (2, 4), (3, 4)]
    positions = [0.0, -30.0, -60.0, -90.0, -200.0]
    n = [1, 2, 1, 1, 0, 0, 0]
    dist = [30, 60, 30, 60, 30, 140, 110]
    model = DistancePDR(100.0, interference=0.1, interference_range_m=50.0)
    expected = [nakagami_pdr(d, 100.0) * 0.9**k for d, k in zip(dist, n)]
    np.testing.assert_allclose(model.probabilities(links, positions), expected, rtol=1e-12)
    # no interference -> plain P(d); default interference radius = range (100 m):
    # within 100 m of v1: v0, v2, v3; of v2: v0, v1, v3; of v3: v0 (90 m), v1, v2; of v4: none
    # (v3 is 110 m away), so every link into v1..v3 has n = 2 and links into v4 have n = 0
    np.testing.assert_allclose(
        DistancePDR(100.0).probabilities(links, positions), [nakagami_pdr(d, 100.0) for d in dist]
    )
    n_default = [2, 2, 2, 2, 2, 0, 0]
    expected = [nakagami_pdr(d, 100.0) * 0.8**k for d, k in zip(dist, n_default)]
    np.testing.assert_allclose(
        DistancePDR(100.0, interference=0.2).probabilities(links, positions), expected, rtol=1e-12
    )


def test_distance_pdr_interference_empirical():
    steps = 10_000
    links = [(0, 1)]
    positions = [0.0, 0.0, 0.0, 0.0]  # two others at the receiver: factor 0.7^2, P(0) = 1
    dec = run(Channel(links, DistancePDR(100.0, interference=0.3), seed=4), steps, positions)
    p = 0.49
    assert abs(dec.mean() - p) < 4 * math.sqrt(p * (1 - p) / steps)


def test_distance_pdr_positions_too_short():
    with pytest.raises(ValueError, match="^positions"):
        Channel([(0, 2)], DistancePDR(100.0), seed=0).step(0, [0.0, 1.0])


# ---------------------------------------------------------------------------- Gilbert-Elliott


def test_gilbert_elliott_stationary_loss_rate():
    gb, bg, lg, lb = 0.05, 0.2, 0.1, 0.8
    model = GilbertElliott(gb, bg, loss_good=lg, loss_bad=lb)
    assert model.stationary_loss() == pytest.approx((0.2 * 0.1 + 0.05 * 0.8) / 0.25)  # 0.24
    steps, links = 10_000, platoon_links(5)  # 9 independent chains
    dec = run(Channel(links, model, seed=5), steps)
    rate = 1.0 - dec.mean()
    # asymptotic variance of a Markov-modulated Bernoulli indicator:
    # Var(L) + 2 sum_j Cov(L_0, L_j), Cov = (lb - lg)^2 pi_g pi_b lam^j, lam = 1 - gb - bg
    pi_b, lam, mean = gb / (gb + bg), 1 - gb - bg, 0.24
    var = mean * (1 - mean) + 2 * (lb - lg) ** 2 * pi_b * (1 - pi_b) * lam / (1 - lam)
    assert abs(rate - mean) < 4 * math.sqrt(var / (steps * len(links)))


def test_gilbert_elliott_burst_lengths():
    gb, bg = 0.1, 0.25
    steps = 10_000
    dec = run(Channel(platoon_links(5), GilbertElliott(gb, bg), seed=6), steps)
    bursts, gaps = [], []
    for col in dec.T:  # starts good (delivered); count only runs closed before the end
        edges = np.flatnonzero(np.diff(col.astype(np.int8))) + 1
        runs = np.diff(edges)
        vals = col[edges[:-1]]
        bursts.extend(runs[~vals])
        gaps.extend(runs[vals])
    for runs, p in ((bursts, bg), (gaps, gb)):  # geometric: mean 1/p, sd sqrt(1-p)/p
        runs = np.asarray(runs)
        assert len(runs) > 1000
        assert abs(runs.mean() - 1 / p) < 4 * math.sqrt(1 - p) / p / math.sqrt(len(runs))


def test_gilbert_elliott_decision_before_transition():
    # always jumps to bad and never returns: step 0 is decided in the start (good) state
    dec = run(Channel([(0, 1), (0, 2)], GilbertElliott(1.0, 0.0), seed=0), 5)
    assert dec[0].all() and not dec[1:].any()
    assert not run(Channel([(0, 1)], GilbertElliott(0.0, 0.0, start_bad=True), seed=0), 20).any()
    assert run(Channel([(0, 1)], GilbertElliott(0.0, 0.0), seed=0), 20).all()


# ---------------------------------------------------------------------------- determinism


MODELS = [
    lambda: Bernoulli(0.3, 0.4),
    lambda: DistancePDR(150.0, interference=0.05),
    lambda: GilbertElliott(0.1, 0.3, loss_good=0.05, loss_bad=0.9),
]
DRAWS_PER_LINK = [1, 1, 2]


def moving_positions(k):
    return [-30.0 * i - 0.7 * k * i for i in range(6)]


def run_moving(channel, steps):
    return np.array([channel.step(k, moving_positions(k)) for k in range(steps)])


@pytest.mark.parametrize("make", MODELS)
def test_same_seed_same_decisions_different_seed_differs(make):
    links = platoon_links(5)
    a = run_moving(Channel(links, make(), seed=42), 500)
    b = run_moving(Channel(links, make(), seed=42), 500)
    c = run_moving(Channel(links, make(), seed=43), 500)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize("make, draws", list(zip(MODELS, DRAWS_PER_LINK)))
def test_outage_does_not_shift_the_stream(make, draws):
    links = platoon_links(5)
    plain = Channel(links, make(), seed=9)
    faulty = Channel(links, make(), seed=9, outages=[Outage(100, 200), Outage(250, 300, src=2)])
    a, b = run_moving(plain, 400), run_moving(faulty, 400)
    inside = np.zeros(a.shape, dtype=bool)
    inside[100:200] = True
    inside[250:300, [s == 2 for s, _ in links]] = True
    assert not b[inside].any()
    assert np.array_equal(a[~inside], b[~inside])
    # a fixed number of draws per step: the stream has advanced by steps * links * draws
    ref = np.random.Generator(np.random.PCG64(9))
    ref.random(400 * len(links) * draws)
    assert faulty.rng.random() == ref.random()


# ---------------------------------------------------------------------------- outages / counters


def test_outage_semantics_and_counters():
    links = platoon_links(3)  # (0,1) (0,2) (1,2) (1,3) (2,3)
    outages = [
        Outage(5, 8, src=0, dst=1),  # one link, steps 5, 6, 7
        Outage(10, 12),  # blackout, steps 10, 11
        Outage(15, 17, src=1),  # (1,2), (1,3)
        Outage(20, 21, dst=3),  # (1,3), (2,3)
        Outage(22, 22),  # empty
    ]
    dec = run(Channel(links, Perfect(), seed=0, outages=outages), 25)
    expected = np.ones((25, 5), dtype=bool)
    expected[5:8, 0] = False
    expected[10:12, :] = False
    expected[15:17, [2, 3]] = False
    expected[20, [3, 4]] = False
    assert np.array_equal(dec, expected)
    ch = Channel(links, Perfect(), seed=0, outages=outages)
    assert all(math.isnan(v) for v in ch.pdr().values())
    run(ch, 25)
    assert (ch.attempted == 25).all()
    # delivered by hand: (0,1) 25-3-2, (0,2) 25-2, (1,2) 25-2-2, (1,3) 25-2-2-1, (2,3) 25-2-1
    assert ch.delivered.tolist() == [20, 23, 21, 20, 22]
    assert ch.pdr() == {(0, 1): 0.8, (0, 2): 0.92, (1, 2): 0.84, (1, 3): 0.8, (2, 3): 0.88}


def test_steps_must_increase():
    ch = Channel([(0, 1)], Perfect(), seed=0)
    ch.step(3, [])
    with pytest.raises(ValueError, match="^step"):
        ch.step(3, [])


# ---------------------------------------------------------------------------- Trace


def test_trace_replays_mapping_and_rows():
    links = [(0, 1), (0, 2), (1, 2)]
    trace = {(2, 0, 1): False, (3, 1, 2): False, (3, 0, 1): True, (4, 0, 2): False}
    dec = run(Channel(links, Trace(trace), seed=0), 6)
    expected = np.ones((6, 3), dtype=bool)
    expected[2, 0] = expected[3, 2] = expected[4, 1] = False
    assert np.array_equal(dec, expected)
    rows = np.array([[1, 0, 2, 1], [1, 1, 2, 1]])
    dec = run(Channel(links, Trace(rows, default=False), seed=0), 3)
    assert dec.tolist() == [[False] * 3, [False, True, True], [False] * 3]


def test_trace_from_recorded_decisions_is_exact():
    links = platoon_links(4)
    recorded = run(Channel(links, Bernoulli(0.3, 0.6), seed=12), 300, start=10)
    replay = Channel(links, Trace.from_decisions(links, recorded, start_step=10), seed=999)
    assert np.array_equal(run(replay, 300, start=10), recorded)
    assert replay.rng.random() == np.random.Generator(np.random.PCG64(999)).random()  # no draws


# ---------------------------------------------------------------------------- validation


BAD = [
    ("followers", lambda: platoon_links(-1)),
    ("loss_1hop", lambda: Bernoulli(-0.1)),
    ("loss_1hop", lambda: Bernoulli(float("nan"))),
    ("loss_2hop", lambda: Bernoulli(0.1, 1.5)),
    ("range_m", lambda: DistancePDR(0.0)),
    ("range_m", lambda: DistancePDR(-5.0)),
    ("m", lambda: DistancePDR(100.0, m=2.5)),
    ("m", lambda: DistancePDR(100.0, m=0)),
    ("interference", lambda: DistancePDR(100.0, interference=1.1)),
    ("interference_range_m", lambda: DistancePDR(100.0, interference_range_m=0.0)),
    ("p_good_to_bad", lambda: GilbertElliott(1.2, 0.1)),
    ("p_bad_to_good", lambda: GilbertElliott(0.1, -1.0)),
    ("loss_good", lambda: GilbertElliott(0.1, 0.1, loss_good=2.0)),
    ("loss_bad", lambda: GilbertElliott(0.1, 0.1, loss_bad=-0.5)),
    ("start_bad", lambda: GilbertElliott(0.1, 0.1, start_bad="yes")),
    ("end_step", lambda: Outage(5, 4)),
    ("start_step", lambda: Outage(1.5, 4)),
    ("src", lambda: Outage(0, 1, src=-1)),
    ("dst", lambda: Outage(0, 1, dst="x")),
    ("seed", lambda: Channel([(0, 1)], Perfect(), seed=-1)),
    ("links", lambda: Channel([(1, 1)], Perfect(), seed=0)),
    ("links", lambda: Channel([(0, 1), (0, 1)], Perfect(), seed=0)),
    ("model", lambda: Channel([(0, 1)], object(), seed=0)),
    ("outages", lambda: Channel([(0, 1)], Perfect(), seed=0, outages=[(0, 1)])),
]


@pytest.mark.parametrize("name, make", BAD, ids=[f"{n}-{i}" for i, (n, _) in enumerate(BAD)])
def test_bad_parameters_raise_value_error_naming_them(name, make):
    with pytest.raises(ValueError, match=rf"^{name}\b"):
        make()
