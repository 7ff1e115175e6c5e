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
