"""The phase rule (``mtjax.intersection.phases``) against brute force and a plain-Python reference."""

from __future__ import annotations

from itertools import combinations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax.intersection import phases as ph


def _brute_force_sets(conflicts, present):
    free = []
    ms = [m for m in range(8) if present[m]]
    for size in range(1, len(ms) + 1):
        for combo in combinations(ms, size):
            if not any(conflicts[a, b] for a, b in combinations(combo, 2)):
                free.append(frozenset(combo))
    return {s for s in free if not any(s < t for t in free)}


def _random_conflicts(rng):
    c = rng.random((8, 8)) < 0.45
    c = c | c.T
    np.fill_diagonal(c, False)
    return c, rng.random(8) < 0.8


@pytest.mark.parametrize("seed", range(10))
def test_phase_sets__are_the_maximal_conflict_free_sets(seed):
    conflicts, present = _random_conflicts(np.random.default_rng(seed))
    sets = ph.phase_sets(conflicts, present)
    got = {frozenset(np.flatnonzero(row).tolist()) for row in sets}
    assert got == (_brute_force_sets(conflicts, present) or {frozenset()})
    for row in sets:  # never a conflicting pair, never an absent movement
        idx = np.flatnonzero(row)
        assert not conflicts[np.ix_(idx, idx)].any() and present[idx].all()


def test_phase_sets__a_four_leg_junction_has_the_textbook_phases():
    # straight s_k = 2k, left l_k = 2k + 1; opposite approaches k and k + 2
    c = np.zeros((8, 8), bool)
    for k in range(4):
        for j in (k + 1, k + 3):  # crossing approaches: everything conflicts
            for a in (2 * k, 2 * k + 1):
                for b in (2 * (j % 4), 2 * (j % 4) + 1):
                    c[a, b] = c[b, a] = True
        opp = (k + 2) % 4
        c[2 * k + 1, 2 * opp] = c[2 * opp, 2 * k + 1] = True  # a left turn crosses the opposing straight
    sets = {frozenset(np.flatnonzero(r).tolist()) for r in ph.phase_sets(c, np.ones(8, bool))}
    assert frozenset({0, 4}) in sets and frozenset({1, 5}) in sets  # through pair, protected lefts
    assert frozenset({0, 1}) in sets  # one approach alone (straight + left)


def _reference_select(phase, since, pressure, sets, set_mask, dt, p: ph.PhaseParams):
    out_phase, out_since = [], []
    for j in range(len(phase)):
        score = [float((sets[j, k] * pressure[j]).sum()) if set_mask[j, k] else -1.0 for k in range(sets.shape[1])]
        cur = score[phase[j]]
        s = since[j] + dt
        best = int(np.argmax(score))
        others = list(score)
        others[phase[j]] = -1.0
        best_other = int(np.argmax(others))
        held = s >= p.min_hold_s
        better = score[best] > cur * (1 + p.hysteresis) + 1e-6
        if held and better and best != phase[j]:
            new = best
        elif s >= p.max_hold_s and others[best_other] > 0:
            new = best_other
        else:
            new = phase[j]
        out_phase.append(new)
        out_since.append(0.0 if new != phase[j] else s)
    return out_phase, out_since


@pytest.mark.parametrize("seed", range(8))
def test_select_phase__matches_the_reference(seed):
    rng = np.random.default_rng(seed)
    per = [ph.phase_sets(*_random_conflicts(rng)) for _ in range(5)]
    sets, mask = ph.stack_phase_sets(per)
    phase = np.array([rng.integers(0, len(s)) for s in per], np.int32)
    since = rng.uniform(0, 50, 5).astype(np.float32)
    pressure = (rng.uniform(0, 5, (5, 8)) * (rng.random((5, 8)) < 0.6)).astype(np.float32)
    p = ph.PhaseParams()
    got = ph.select_phase(ph.PhaseState(jnp.asarray(phase), jnp.asarray(since)), jnp.asarray(pressure),
                          jnp.asarray(sets), jnp.asarray(mask), 1.0, p)  # fmt: skip
    ref_phase, ref_since = _reference_select(phase, since, pressure, sets, mask, 1.0, p)
    assert np.asarray(got.phase).tolist() == ref_phase
    assert np.allclose(np.asarray(got.since_s), ref_since)


def test_select_phase__holds_gaps_out_and_caps():
    sets = jnp.asarray([[[True, False] + [False] * 6, [False, True] + [False] * 6]])
    mask = jnp.ones((1, 2), bool)
    p = ph.PhaseParams(min_hold_s=5.0, max_hold_s=20.0, hysteresis=0.3)
    busy_other = jnp.asarray([[1.0, 9.0] + [0.0] * 6])
    young = ph.PhaseState(jnp.zeros(1, jnp.int32), jnp.asarray([2.0]))
    assert int(ph.select_phase(young, busy_other, sets, mask, 1.0, p).phase[0]) == 0  # within the minimum hold
    old = ph.PhaseState(jnp.zeros(1, jnp.int32), jnp.asarray([6.0]))
    assert int(ph.select_phase(old, busy_other, sets, mask, 1.0, p).phase[0]) == 1  # much more pressure elsewhere
    empty = jnp.asarray([[0.0, 1.0] + [0.0] * 6])
    assert int(ph.select_phase(old, empty, sets, mask, 1.0, p).phase[0]) == 1  # gap-out
    close = jnp.asarray([[5.0, 6.0] + [0.0] * 6])
    assert int(ph.select_phase(old, close, sets, mask, 1.0, p).phase[0]) == 0  # within the hysteresis
    capped = ph.PhaseState(jnp.zeros(1, jnp.int32), jnp.asarray([19.5]))
    assert int(ph.select_phase(capped, close, sets, mask, 1.0, p).phase[0]) == 1  # past the maximum hold


def test_movement_pressure__sums_weighted_queues_and_ignores_padding():
    j = jnp.asarray([0, 0, 1, 0, -1], jnp.int32)
    d = jnp.asarray([2, 2, 7, 3, 0], jnp.int32)
    w = jnp.asarray([0.0, 20.0, 40.0, 10.0, 99.0])
    m = jnp.asarray([True, True, True, False, True])
    out = np.asarray(ph.movement_pressure(j, d, w, m, 2, wait_scale_s=20.0))
    expect = np.zeros((2, 8))
    expect[0, 2] = 1.0 + 2.0
    expect[1, 7] = 3.0
    assert np.allclose(out, expect)


def test_select_phase__vmaps_over_seeds():
    rng = np.random.default_rng(0)
    sets, mask = ph.stack_phase_sets([ph.phase_sets(*_random_conflicts(rng)) for _ in range(3)])
    press = jnp.asarray(rng.uniform(0, 3, (4, 3, 8)), jnp.float32)
    state = ph.PhaseState(jnp.zeros((4, 3), jnp.int32), jnp.full((4, 3), 10.0))
    out = jax.vmap(lambda s, p: ph.select_phase(s, p, jnp.asarray(sets), jnp.asarray(mask), 1.0))(state, press)
    for k in range(4):
        one = ph.select_phase(ph.PhaseState(state.phase[k], state.since_s[k]), press[k], jnp.asarray(sets), jnp.asarray(mask), 1.0)
        assert np.array_equal(np.asarray(out.phase[k]), np.asarray(one.phase))
