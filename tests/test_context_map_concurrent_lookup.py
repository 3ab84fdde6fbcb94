"""Lookups from several threads at once on one map (as a policy's act and observe threads do):
every signature tuple gets one id and every id one tuple."""
import sys
import threading

import numpy as np
import pytest

from classmap.core.context_map import ContextMap
from classmap.core.spaces import Dimension, StateSpace


@pytest.fixture(scope="module")
def many_context_map():
    space = StateSpace(dims=[Dimension(f"s{i}", "continuous", 0.05) for i in range(4)],
                       actions=["a", "b", "c"])
    cmap = ContextMap(space, max_points_per_action=512, refit_every=None)
    rng = np.random.default_rng(0)
    centres = rng.normal(0, 3, size=(24, 4))
    moves = rng.normal(0, 0.5, size=(24, 3, 4))
    k = rng.integers(0, 24, 6000)
    a = rng.integers(0, 3, 6000)
    s = centres[k] + 0.2 * rng.normal(size=(6000, 4))
    cmap.add(s, a, s + moves[k, a], (k % 2).astype(float), np.zeros(6000, bool))
    cmap.refit()
    assert cmap.n_contexts() > 3 * 2  # several contexts per action: many signature tuples
    return cmap, rng.normal(0, 3.5, size=(3000, 4))


def test_concurrent_lookups_give_each_signature_one_id(many_context_map):
    cmap, probes = many_context_map
    cmap._signatures.clear()  # every signature is new to this test
    results = [[] for _ in range(6)]
    start = threading.Barrier(len(results))

    def look(i):
        start.wait()
        for j in range(i, len(probes), 2):  # single states and pairs, overlapping between threads
            res = cmap.lookup(probes[j:j + 1 + (j % 2)])
            results[i].append((res.contexts, res.signatures))

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads as often as possible
    try:
        threads = [threading.Thread(target=look, args=(i,)) for i in range(len(results))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    finally:
        sys.setswitchinterval(old)
    assert not any(t.is_alive() for t in threads)
    table = cmap.signature_table()
    ids = list(cmap._signatures.values())
    assert sorted(ids) == list(range(len(ids)))  # one id per tuple, no id twice, none skipped
    tuple_of = {}
    for per_thread in results:
        for contexts, sigs in per_thread:
            for row, sid in zip(contexts.tolist(), sigs.tolist()):
                assert tuple_of.setdefault(sid, tuple(row)) == tuple(row)
                np.testing.assert_array_equal(table[sid], row)
    assert len(tuple_of) > 10
