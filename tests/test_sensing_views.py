"""Per-segment sensing views and LDP rate reports against brute force."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax import ldp
from mtjax.sensing import Vehicles, segment_views

_views = jax.jit(segment_views, static_argnames=("window", "max_segments"))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_segment_views__match_brute_force(seed):
    rng = np.random.default_rng(seed)
    v = 200
    x, y = rng.uniform(0, 400, v), rng.uniform(0, 400, v)
    seg = rng.integers(-1, 12, v)
    rv = rng.random(v) < 0.5
    out = _views(Vehicles.pad(x, y, seg, rv, size=256), 30.0, max_segments=12)
    assert not bool(out.overflow)
    for i in range(v):
        near = np.hypot(x - x[i], y - y[i]) <= 30.0
        ref = {}
        for j in np.flatnonzero(near & (seg >= 0)):
            c = ref.setdefault(int(seg[j]), [0, 0])
            c[0] += 1
            c[1] += int(rv[j])
        got = {int(s): [int(c), int(r)] for s, c, r, ok in zip(out.segment[i], out.count[i], out.rv_count[i], out.valid[i]) if ok}
        assert got == ref
        if seg[i] >= 0:
            assert int(out.segment[i, 0]) == seg[i]  # own segment first


def test_segment_views__padding_and_overflow_flag():
    x = np.arange(10) * 1.0
    out = _views(Vehicles.pad(x, np.zeros(10), np.arange(10), np.ones(10, bool), size=64), 30.0, max_segments=3)
    assert bool(out.overflow)  # each vehicle sees 10 segments, only 3 slots
    assert not np.asarray(out.valid)[10:].any()
    assert np.asarray(out.count).min() >= 0


def test_ldp__laplace_rates_unbiased_before_clipping_and_bounded():
    key = jax.random.PRNGKey(0)
    rate = jnp.full((20000,), 0.5)
    noisy = np.asarray(jax.jit(ldp.laplace_rates)(key, rate, 2.0))
    assert noisy.min() >= 0.0 and noisy.max() <= 1.0
    assert abs(noisy.mean() - 0.5) < 0.02  # symmetric noise, symmetric clipping around 0.5
    assert noisy.std() > 0.2  # scale 1/epsilon = 0.5 before clipping


def test_ldp__vmaps_over_seeds():
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    out = jax.vmap(lambda k: ldp.laplace_rates(k, jnp.full((8,), 0.3), 1.0))(keys)
    assert out.shape == (4, 8) and not np.allclose(out[0], out[1])


def _road_traffic(seed: int, n: int, spread_m: float, queue: int = 0):
    """Vehicles along a few roads, the first ``queue`` of them in one 20 m queue; a share on internal lanes."""
    rng = np.random.default_rng(seed)
    road = np.where(np.arange(n) < queue, 0, rng.integers(0, 6, n))
    along = np.concatenate([rng.uniform(0, 20, queue), rng.uniform(0, spread_m, n - queue)])
    x = np.where(road % 2 == 0, along, road * 40.0) + rng.normal(0, 2, n)
    y = np.where(road % 2 == 0, road * 40.0, along) + rng.normal(0, 2, n)
    return x, y, np.where(rng.random(n) < 0.1, -1, road * 3 + (along // 60).astype(int)), rng.random(n) < 0.5


# sparse (the first tier only), a queue (all three tiers), a jam (the full pass)
@pytest.mark.parametrize("spread_m, queue", [(4000.0, 0), (1500.0, 40), (40.0, 0)])
def test_sensing__tiered_windows_give_the_bits_of_one_full_window_pass(spread_m, queue, monkeypatch):
    from mtjax import sensing

    x, y, seg, rv = _road_traffic(3, 900, spread_m, queue)
    veh = Vehicles.pad(x, y, seg, rv, size=1024)
    cells = sensing._cells(veh, jnp.float32(30.0))
    run = np.asarray(jnp.where(cells.valid, jnp.max(cells.hi - cells.lo, axis=1), 0))
    fns = lambda: (jax.jit(sensing.segment_views, static_argnames=("window", "max_segments")),  # noqa: E731
                   jax.jit(sensing.local_rates, static_argnames=("window",)))  # fmt: skip
    tiered = [f(veh, 30.0, window=64) for f in fns()]
    monkeypatch.setattr(sensing, "TIER_WINDOWS", ())
    one_pass = [f(veh, 30.0, window=64) for f in fns()]
    for a, b in zip(tiered, one_pass):
        for p, q in zip(a, b):
            np.testing.assert_array_equal(np.asarray(p), np.asarray(q))
    if queue:
        assert 0 < (run > 16).sum() <= 1024 // 4 and 0 < (run > 32).sum() <= 64  # every tier was used
    if spread_m == 40.0:
        assert (run > 16).sum() > 1024 // 4  # and the jam the full pass
