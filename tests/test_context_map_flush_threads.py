"""ContextMap's background flushes (flush_threads): the stores absorb on their own threads and end
up the same bit for bit as when they absorb inside add(); whatever reads a store waits for them."""
import threading

import numpy as np
import pytest

from classmap.core.context_map import ContextMap
from classmap.core.spaces import Dimension, StateSpace


def space(n_actions=3):
    return StateSpace(dims=[Dimension(f"x{i}", resolution=0.05) for i in range(3)],
                      actions=[f"a{i}" for i in range(n_actions)])


def stream(n, seed=0, n_actions=3):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, 3))
    a = rng.integers(0, n_actions, n)
    s2 = s + 0.1 * rng.normal(size=s.shape) + a[:, None] * 0.3
    r = rng.normal(size=n)
    done = rng.random(n) < 0.02
    return s, a, s2, r, done


def fill(cm, data, batch):
    s, a, s2, r, d = data
    for lo in range(0, len(s), batch):
        sl = slice(lo, lo + batch)
        cm.add(s[sl], a[sl], s2[sl], r[sl], d[sl])


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_stores_are_the_same_bit_for_bit_with_flush_threads(threads):
    # small stores and buffers (cap 96, flush 40): hundreds of flushes, most in flight beside add()
    data = stream(12000)
    inline = ContextMap(space(), max_points_per_action=96, refit_every=None, flush_size=40)
    threaded = ContextMap(space(), max_points_per_action=96, refit_every=None, flush_size=40,
                          flush_threads=threads)
    assert threaded.flush_threads == threads and inline.flush_threads == 0
    # batches of 250 hold ~83 rows per action: a flush, then rows into the buffer swapped in
    fill(inline, data, 250)
    fill(threaded, data, 250)
    # a snapshot reads every store (after its flushes) and their pending rows: the same bytes
    assert threaded.snapshot() == inline.snapshot()
    for a_inline, a_threaded in zip(inline._stores, threaded._stores):
        assert a_inline.n_merges == a_threaded.n_merges > 0
        assert np.array_equal(a_inline.scatters_, a_threaded.scatters_)
    st_inline, st_threaded = inline.stats(), threaded.stats()
    # (the threaded map also holds the spare buffers it swaps in while one is absorbed)
    assert st_threaded.pop("memory_bytes") > st_inline.pop("memory_bytes")
    assert st_threaded == st_inline
    # and a refit sees the same points: the same contexts
    assert inline.refit() and threaded.refit()
    probe = stream(500, seed=1)[0]
    assert np.array_equal(inline.lookup(probe).contexts, threaded.lookup(probe).contexts)
    assert threaded.snapshot() == inline.snapshot()


def test_flush_threads_follow_set_flush_threads_and_restore_keeps_the_default():
    data = stream(3000)
    cm = ContextMap(space(), max_points_per_action=64, refit_every=None, flush_size=32)
    cm.set_flush_threads(5)  # at most one per action
    assert cm.flush_threads == 3
    fill(cm, data, 100)
    names = {t.name for t in threading.enumerate()}
    assert any(n.startswith("contextmap-flush") for n in names)
    cm.set_flush_threads(0)  # what they held is in the stores, the threads are gone
    assert cm.flush_threads == 0
    total = sum(st.total_weight() for st in cm._stores) + cm._n_pending.sum()
    assert total == 3000
    restored = ContextMap.restore(cm.snapshot())
    assert restored.flush_threads == 0 and restored.snapshot() == cm.snapshot()
    with pytest.raises(ValueError):
        cm.set_flush_threads(-1)


def test_a_refit_during_background_flushes_fits_every_transition():
    data = stream(4000)
    cm = ContextMap(space(), max_points_per_action=64, refit_every=1000, flush_size=32, flush_threads=2)
    fill(cm, data, 200)  # refits inside add() (every 1,000): each waits for the stores first
    assert cm.version >= 1
    weights = [m.ctx_weight.sum() for m in cm._models]
    stored = [st.total_weight() for st in cm._stores]
    assert weights == stored  # the last refit (at 4,000) fitted every stored point
    assert sum(stored) + cm._n_pending.sum() == 4000
