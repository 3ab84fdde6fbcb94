"""ContextMap.refit_handover: what a refit process needs (stores, and the models of actions with no
new points), smaller than a snapshot; restore + refit + export_contexts there and adopt_contexts
here give the same map as refitting a full snapshot (what the map service did before)."""
import numpy as np

from classmap.core.context_map import ContextMap
from test_context_map import wall_space, wall_transitions


def test_handover_refit_equals_snapshot_refit():
    cm = ContextMap(wall_space(), max_points_per_action=300, refit_every=None)
    s, a, ns, r, d = wall_transitions(3000)
    cm.add(s, a, ns, r, d)
    assert cm.refit()
    # new points for action 0 only: action 1 has no new points and keeps its model
    s2, a2, ns2, r2, d2 = wall_transitions(1500, seed=1)
    keep = a2 == 0
    cm.add(s2[keep], a2[keep], ns2[keep], r2[keep], d2[keep])
    handover = cm.refit_handover()()
    snapshot = cm.snapshot()
    assert len(handover) < len(snapshot)

    by_handover = ContextMap.restore(snapshot)
    refitted = ContextMap.restore(handover)
    assert refitted.refit()
    assert by_handover.adopt_contexts(refitted.export_contexts())

    by_snapshot = ContextMap.restore(snapshot)
    full = ContextMap.restore(snapshot)
    assert full.refit()
    assert by_snapshot.adopt_contexts(full.export_contexts())

    probe = np.random.default_rng(2).uniform(0, 10, (500, 2))
    one, two = by_handover.lookup(probe), by_snapshot.lookup(probe)
    np.testing.assert_array_equal(one.contexts, two.contexts)
    np.testing.assert_array_equal(one.signatures, two.signatures)
    np.testing.assert_allclose(one.margins, two.margins)
    np.testing.assert_array_equal(by_handover.signature_table(), by_snapshot.signature_table())
    assert by_handover.version == by_snapshot.version
    for action in (0, 1):
        for c in range(by_handover.n_contexts(action)):
            mine, theirs = by_handover.outcomes(action, c), by_snapshot.outcomes(action, c)
            assert (mine["count"], mine["n_points"], mine["next_signatures"]) == \
                (theirs["count"], theirs["n_points"], theirs["next_signatures"])
