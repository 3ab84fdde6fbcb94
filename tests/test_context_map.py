"""ContextMap: a wall found as a context boundary, outcomes, signatures, snapshots, bad input."""
import numpy as np
import pytest

from classmap.core.context_map import ContextMap, SNAPSHOT_FORMAT_VERSION
from classmap.core.spaces import Dimension, StateSpace

WALL_X = 5.0


def wall_space():
    return StateSpace(dims=(Dimension("x", resolution=0.05), Dimension("y", resolution=0.05)),
                      actions=("right", "up"))


def wall_transitions(n, seed=0):
    """10 x 10 room; "right" moves +0.5 in x, except behind the wall (x >= 5) where
    it is blocked; "up" always moves +0.5 in y. Small noise on the move."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0, 10, size=(n, 2))
    a = rng.integers(0, 2, size=n)
    ns = s.copy()
    right = a == 0
    moves = s[right, 0] < WALL_X
    ns[right, 0] = s[right, 0] + np.where(moves, 0.5, 0.0) + 0.02 * rng.normal(size=right.sum())
    ns[~right, 1] = s[~right, 1] + 0.5 + 0.02 * rng.normal(size=(~right).sum())
    r = (ns[:, 0] > 9.5).astype(float)
    done = ns[:, 0] > 9.8
    return s, a, ns, r, done


@pytest.fixture(scope="module")
def wall_map():
    cm = ContextMap(wall_space(), max_points_per_action=400, refit_every=None)
    s, a, ns, r, done = wall_transitions(4000)
    for start in range(0, len(s), 64):
        sl = slice(start, start + 64)
        cm.add(s[sl], a[sl], ns[sl], r[sl], done[sl])
    assert cm.refit()
    return cm


def test_the_blocked_action_has_a_boundary_at_the_wall(wall_map):
    cm = wall_map
    assert cm.n_contexts("right") >= 2
    xs = np.linspace(0.25, 9.0, 71)  # x > 9.5 is the rewarding, terminal strip: an outcome of its own
    probe = np.c_[xs, np.full_like(xs, 5.0)]
    res = cm.lookup(probe)
    right = res.contexts[:, 0]
    # deep on either side of the wall, "right" is in different contexts
    before, behind = right[xs < WALL_X - 1.0], right[xs > WALL_X + 1.0]
    assert len(set(before.tolist())) == 1 and len(set(behind.tolist())) == 1
    assert before[0] != behind[0]
    # the switch happens at the wall, and the margin is smallest there
    switch = xs[np.flatnonzero(np.diff(right) != 0)]
    assert len(switch) >= 1 and np.all(np.abs(switch - WALL_X) < 0.5)
    near = np.abs(xs - WALL_X) < 0.5
    inside = np.abs(xs - WALL_X) > 1.0
    assert res.margins[near, 0].min() < res.margins[inside, 0].min()
    # and what "right" does on each side
    moving = cm.outcomes("right", int(before[0]))
    blocked = cm.outcomes("right", int(behind[0]))
    assert moving["mean_change"][0] == pytest.approx(0.5, abs=0.05)
    assert blocked["mean_change"][0] == pytest.approx(0.0, abs=0.05)
    assert blocked["mean_state"][0] > WALL_X > moving["mean_state"][0]


def test_outcomes_account_for_every_transition(wall_map):
    cm = wall_map
    s, a, ns, r, done = wall_transitions(4000)
    for act in range(2):
        outs = [cm.outcomes(act, c) for c in range(cm.n_contexts(act))]
        total = sum(o["count"] for o in outs)
        assert total == pytest.approx((a == act).sum(), rel=1e-12)
        reward = sum(o["count"] * o["mean_reward"] for o in outs)
        assert reward == pytest.approx(r[a == act].sum(), rel=1e-9, abs=1e-9)
        dones = sum(o["count"] * o["done_rate"] for o in outs)
        assert dones == pytest.approx(done[a == act].sum(), rel=1e-9, abs=1e-9)
        nxt = sum(sum(o["next_signatures"].values()) for o in outs)
        assert nxt == pytest.approx(total, rel=1e-12)
        for o in outs:
            assert set(o["next_signatures"]) <= set(range(len(cm.signature_table())))
    with pytest.raises(ValueError):
        cm.outcomes("right", cm.n_contexts("right"))
    with pytest.raises(ValueError):
        cm.outcomes("jump", 0)


def test_signatures_are_stable_ids_of_context_tuples(wall_map):
    cm = wall_map
    rng = np.random.default_rng(11)
    probe = rng.uniform(0, 10, size=(500, 2))
    first = cm.lookup(probe)
    again = cm.lookup(probe[::-1])
    np.testing.assert_array_equal(first.signatures, again.signatures[::-1])
    table = cm.signature_table()
    np.testing.assert_array_equal(table[first.signatures], first.contexts)
    for sid, tup in first.signature_tuples.items():
        assert tuple(table[sid]) == tup
    # distinct tuples get distinct ids
    assert len(np.unique(first.signatures)) == len(np.unique(first.contexts, axis=0))


def test_linear_model_of_the_change():
    # one consistent outcome, linear in the state: s' - s = 0.1 x + 0.3 (in x), 0 (in y)
    rng = np.random.default_rng(2)
    sp = StateSpace(dims=(Dimension("x", resolution=0.01), Dimension("y", resolution=0.01)), actions=("go",))
    cm = ContextMap(sp, max_points_per_action=300, refit_every=None)
    s = rng.uniform(0, 1, size=(2000, 2))
    ns = s.copy()
    ns[:, 0] += 0.1 * s[:, 0] + 0.3
    cm.add(s, np.zeros(2000, int), ns, np.zeros(2000), np.zeros(2000, bool))
    cm.refit()
    total = sum(cm.outcomes("go", c)["count"] for c in range(cm.n_contexts("go")))
    assert total == 2000
    big = max(range(cm.n_contexts("go")), key=lambda c: cm.outcomes("go", c)["count"])
    model = cm.outcomes("go", big)["model"]
    np.testing.assert_allclose(model["coef"][0], [0.1, 0.0], atol=0.01)
    assert model["intercept"][0] == pytest.approx(0.3, abs=0.01)
    np.testing.assert_allclose(model["coef"][1], [0.0, 0.0], atol=1e-6)


def test_circular_changes_wrap_and_categorical_states_validate():
    sp = StateSpace(dims=(Dimension("heading", kind="circular", resolution=0.01),
                          Dimension("door", kind="categorical", n_categories=2)), actions=("turn",))
    cm = ContextMap(sp, max_points_per_action=50, refit_every=None)
    rng = np.random.default_rng(4)
    h = rng.uniform(-np.pi, np.pi, 200)
    s = np.c_[h, rng.integers(0, 2, 200)]
    ns = s.copy()
    ns[:, 0] = np.mod(h + 0.1 + np.pi, 2 * np.pi) - np.pi  # crosses the +-pi seam for some
    cm.add(s, np.zeros(200, int), ns, np.zeros(200), np.zeros(200, bool))
    cm.refit()
    for c in range(cm.n_contexts("turn")):
        assert cm.outcomes("turn", c)["mean_change"][0] == pytest.approx(0.1, abs=1e-9)
    with pytest.raises(ValueError, match="categorical"):
        cm.lookup(np.array([[0.0, 2.0]]))
    with pytest.raises(ValueError, match="categorical"):
        cm.lookup(np.array([[0.0, 0.5]]))


def test_version_counts_context_changes():
    cm = ContextMap(wall_space(), max_points_per_action=100, refit_every=None)
    assert cm.version == 0 and cm.n_contexts() == 2  # one (unknown) context per action
    res = cm.lookup(np.array([[1.0, 1.0]]))
    assert res.contexts.tolist() == [[0, 0]] and np.isinf(res.margins).all()
    s, a, ns, r, done = wall_transitions(600, seed=3)
    cm.add(s, a, ns, r, done)
    assert cm.version == 0  # add alone never re-decomposes without refit_every
    assert cm.refit() and cm.version == 1
    assert not cm.refit() and cm.version == 1  # nothing new
    cm.add(s[:10], a[:10], ns[:10], r[:10], done[:10])
    assert cm.refit() and cm.version == 2


def test_refit_every_triggers_refits():
    cm = ContextMap(wall_space(), max_points_per_action=100, refit_every=500)
    s, a, ns, r, done = wall_transitions(1200, seed=5)
    for start in range(0, 1200, 100):
        cm.add(s[start:start + 100], a[start:start + 100], ns[start:start + 100], r[start:start + 100],
               done[start:start + 100])
    assert cm.version == 2


def test_snapshot_round_trips_exactly(wall_map):
    data = wall_map.snapshot()
    restored = ContextMap.restore(data)
    assert restored.snapshot() == data
    probe = np.random.default_rng(8).uniform(0, 10, size=(300, 2))
    a, b = wall_map.lookup(probe), restored.lookup(probe)
    np.testing.assert_array_equal(a.contexts, b.contexts)
    np.testing.assert_array_equal(a.margins, b.margins)
    np.testing.assert_array_equal(a.signatures, b.signatures)
    assert restored.version == wall_map.version and restored.stats() == wall_map.stats()
    for c in range(wall_map.n_contexts(0)):
        oa, ob = wall_map.outcomes(0, c), restored.outcomes(0, c)
        assert oa["next_signatures"] == ob["next_signatures"] and oa["count"] == ob["count"]


def test_restored_map_continues_like_the_original():
    s, a, ns, r, done = wall_transitions(1500, seed=9)
    one = ContextMap(wall_space(), max_points_per_action=150, refit_every=None)
    one.add(s[:700], a[:700], ns[:700], r[:700], done[:700])
    one.refit()
    one.add(s[700:800], a[700:800], ns[700:800], r[700:800], done[700:800])  # pending, not yet refit
    two = ContextMap.restore(one.snapshot())
    for cm in (one, two):
        cm.add(s[800:], a[800:], ns[800:], r[800:], done[800:])
        cm.refit()
    assert one.snapshot() == two.snapshot()


def test_corrupt_or_foreign_snapshots_raise(wall_map):
    data = bytearray(wall_map.snapshot())
    flipped = bytearray(data)
    flipped[len(flipped) // 2] ^= 0x01
    with pytest.raises(ValueError, match="checksum"):
        ContextMap.restore(bytes(flipped))
    with pytest.raises(ValueError, match="length|short"):
        ContextMap.restore(bytes(data[:-10]))
    with pytest.raises(ValueError, match="magic|short"):
        ContextMap.restore(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(ValueError):
        ContextMap.restore(b"")
    with pytest.raises(ValueError):
        ContextMap.restore("not bytes")
    future = bytearray(data)
    future[8:12] = (SNAPSHOT_FORMAT_VERSION + 1).to_bytes(4, "little")
    with pytest.raises(ValueError, match="format"):
        ContextMap.restore(bytes(future))


def _good_batch(n=5):
    s, a, ns, r, done = wall_transitions(n, seed=12)
    return dict(states=s, actions=a, next_states=ns, rewards=r, done=done)


@pytest.mark.parametrize("field,value,match", [
    ("states", np.zeros((5, 3)), "shape"),                       # wrong dimensionality
    ("states", np.zeros(5), "shape"),
    ("next_states", np.zeros((4, 2)), "rows|shape"),
    ("states", np.array([[0.0, np.nan]] * 5), "non-finite"),
    ("next_states", np.array([[np.inf, 0.0]] * 5), "non-finite"),
    ("rewards", np.array([0.0, 0.0, np.nan, 0.0, 0.0]), "non-finite"),
    ("rewards", np.zeros(4), "shape"),
    ("actions", np.array([0, 1, 2, 0, 1]), "unknown action"),    # unknown action id
    ("actions", np.array([0, 1, -1, 0, 1]), "unknown action"),
    ("actions", np.array(["right", "up", "jump", "up", "up"]), "unknown action"),
    ("actions", np.array([0.0, 1.5, 0.0, 0.0, 1.0]), "integer"),
    ("done", np.array([0, 1, 2, 0, 1]), "done"),
    ("done", np.zeros(3, bool), "shape"),
])
def test_bad_input_raises_and_leaves_the_map_unchanged(wall_map, field, value, match):
    before = wall_map.snapshot()
    batch = _good_batch()
    batch[field] = value
    with pytest.raises(ValueError, match=match):
        wall_map.add(**batch)
    assert wall_map.snapshot() == before


def test_action_names_are_accepted():
    cm = ContextMap(wall_space(), max_points_per_action=50, refit_every=None)
    b = _good_batch()
    names = np.array(["right", "up"])[b["actions"]]
    assert cm.add(b["states"], names, b["next_states"], b["rewards"], b["done"]) == 5
    assert cm.stats()["transitions"] == 5


def test_memory_is_flat_once_the_cap_is_reached():
    cm = ContextMap(wall_space(), max_points_per_action=200, refit_every=None, flush_size=64)
    s, a, ns, r, done = wall_transitions(6000, seed=13)
    sizes = []
    for start in range(0, 6000, 500):
        sl = slice(start, start + 500)
        cm.add(s[sl], a[sl], ns[sl], r[sl], done[sl])
        st = cm.stats()
        assert max(st["points_stored"]) <= 200
        sizes.append(st["memory_bytes"])
    assert len(set(sizes)) == 1
    assert sum(cm.stats()["weights"]) == 6000


def test_space_round_trips_through_dicts_and_rejects_bad_declarations():
    sp = StateSpace(dims=(Dimension("x", resolution=0.1), Dimension("h", kind="circular", resolution=0.05),
                          Dimension("c", kind="categorical", n_categories=3)), actions=("a", "b"))
    assert StateSpace.from_dict(sp.to_dict()) == sp
    for bad in (dict(name="x", kind="spiral"), dict(name="x", resolution=0.0), dict(name="x", kind="categorical"),
                dict(name="x", n_categories=3), dict(name="")):
        with pytest.raises(ValueError):
            Dimension(**bad)
    with pytest.raises(ValueError):
        StateSpace(dims=(Dimension("x"), Dimension("x")), actions=("a",))
    with pytest.raises(ValueError):
        StateSpace(dims=(Dimension("x"),), actions=())
    with pytest.raises(ValueError):
        StateSpace.from_dict({"dims": [{"kind": "continuous"}], "actions": ["a"]})


class _FailingDecomposer:
    """A decomposer plug-in whose fit always fails (refit must then change nothing)."""

    def __init__(self, epsilon):
        self.epsilon = epsilon

    def fit(self, X, sample_weight=None, point_scatter=None):
        raise np.linalg.LinAlgError("deliberate failure")


def test_a_failed_refit_names_the_action_and_changes_no_context():
    cm = ContextMap(wall_space(), max_points_per_action=100, refit_every=None, decomposer=_FailingDecomposer)
    s, a, ns, r, done = wall_transitions(300, seed=14)
    cm.add(s, a, ns, r, done)
    lookup_before = cm.lookup(s[:20])
    with pytest.raises(RuntimeError, match="right|up"):
        cm.refit()
    assert cm.version == 0 and cm.n_contexts() == 2
    np.testing.assert_array_equal(cm.lookup(s[:20]).contexts, lookup_before.contexts)
    with pytest.raises(ValueError, match="custom decomposer"):
        ContextMap.restore(cm.snapshot())
    assert ContextMap.restore(cm.snapshot(), decomposer=_FailingDecomposer).snapshot() == cm.snapshot()


def test_format_1_snapshots_still_restore():
    # format 1 (before the point stores kept refresh_budget/absorb): restored with
    # the defaults, and the map then ingests like a freshly restored format-2 one
    import hashlib

    import msgpack

    from classmap.core import context_map as cmod

    s, a, ns, r, done = wall_transitions(1200, seed=4)
    cm = ContextMap(wall_space(), max_points_per_action=150, refit_every=None)
    cm.add(s[:600], a[:600], ns[:600], r[:600], done[:600])
    cm.refit()
    data = cm.snapshot()
    body = data[cmod._HEADER.size:-cmod._DIGEST_BYTES]
    payload = msgpack.unpackb(body, ext_hook=cmod._unpack_ext, raw=False)
    for st in payload["stores"]:
        del st["absorb"], st["refresh_budget"]
    old_body = msgpack.packb(payload, default=cmod._pack_default, use_bin_type=True)
    old = cmod._HEADER.pack(cmod.SNAPSHOT_MAGIC, 1, len(old_body)) + old_body + hashlib.sha256(old_body).digest()
    from_old, from_new = ContextMap.restore(old), ContextMap.restore(data)
    assert from_old.stats() == cm.stats()
    for m in (from_old, from_new):
        m.add(s[600:], a[600:], ns[600:], r[600:], done[600:])
        m.refit()
    assert from_old.snapshot() == from_new.snapshot()


def test_wide_spaces_keep_diagonal_scatters_and_stay_small():
    # 40 continuous dimensions encode to 82 features of z: over the full-scatter limit
    dims = [Dimension(f"x{i}", resolution=0.1) for i in range(40)]
    space = StateSpace(dims, actions=["a", "b"])
    auto = ContextMap(space, max_points_per_action=300, refit_every=None)
    assert auto.scatter_mode_ == "diagonal"
    assert ContextMap(wall_space()).scatter_mode_ == "full"
    rng = np.random.default_rng(5)
    n = 3000
    s = rng.normal(size=(n, 40))
    a = rng.integers(0, 2, n)
    ns = s + np.where(a[:, None] == 0, 0.5, -0.5) * (s[:, :1] > 0)
    auto.add(s, a, ns, np.zeros(n), np.zeros(n, bool))
    assert auto.refit()
    stats = auto.stats()
    assert sum(stats["weights"]) == n and max(stats["points_stored"]) <= 300
    # diagonal scatters: (points, features) floats per store, not (points, features, features)
    dz = auto._dz
    assert stats["memory_bytes"] < 2 * 2 * (300 + 1024) * dz * 8 * 8
    back = ContextMap.restore(auto.snapshot())
    assert back.scatter_mode_ == "diagonal"
    np.testing.assert_array_equal(back.lookup(s[:50]).contexts, auto.lookup(s[:50]).contexts)
    # what action "a" does on each side of x0 = 0 is told apart
    ctx = auto.lookup(np.c_[np.full((2, 1), [[-2.0], [2.0]]), np.zeros((2, 39))]).contexts[:, 0]
    assert ctx[0] != ctx[1]
    with pytest.raises(ValueError, match="scatter"):
        ContextMap(space, scatter="low-rank")


def test_a_copy_refitted_elsewhere_hands_its_contexts_to_the_live_map():
    s, a, ns, r, done = wall_transitions(6000, seed=3)
    live = ContextMap(wall_space(), max_points_per_action=300, refit_every=None)
    live.add(s[:4000], a[:4000], ns[:4000], r[:4000], done[:4000])
    copy = ContextMap.restore(live.snapshot())
    # the live map goes on ingesting while the copy is refitted
    live.add(s[4000:], a[4000:], ns[4000:], r[4000:], done[4000:])
    assert copy.refit()
    stores_before = [st.to_state() for st in live._stores]
    assert live.adopt_contexts(copy)
    assert live.version == copy.version and live.n_transitions == 6000
    probe = np.c_[np.linspace(0.5, 9.0, 40), np.full(40, 5.0)]
    np.testing.assert_array_equal(live.lookup(probe).contexts, copy.lookup(probe).contexts)
    np.testing.assert_array_equal(live.signature_table(), copy.signature_table())
    # its own stores (with the 2000 later transitions) are untouched, and due for a refit
    assert all(np.array_equal(b["ids"], st.ids_) for b, st in zip(stores_before, live._stores))
    assert sum(live.stats()["weights"]) == 6000
    assert live._dirty.all()
    assert not live.adopt_contexts(copy)  # nothing newer to adopt
    # what a refit process sends back: the contexts alone, checksummed
    exported = copy.export_contexts()
    assert len(exported) < len(copy.snapshot()) / 2
    assert not live.adopt_contexts(exported)
    with pytest.raises(ValueError, match="checksum"):
        live.adopt_contexts(exported[:-1] + bytes([exported[-1] ^ 1]))
    with pytest.raises(ValueError, match="bad magic"):
        live.adopt_contexts(copy.snapshot())
    assert live.refit() and live.version == copy.version + 1
    other = ContextMap(StateSpace([Dimension("x", resolution=0.1)], actions=["a"]))
    with pytest.raises(ValueError, match="same space"):
        live.adopt_contexts(other)


def test_a_serving_copy_answers_like_its_map_and_holds_no_stores(wall_map):
    exported = wall_map.export_contexts()
    served = ContextMap.serving_copy(exported)
    probe = np.c_[np.linspace(0.2, 9.8, 60), np.linspace(9.8, 0.2, 60)]
    ours, theirs = wall_map.lookup(probe), served.lookup(probe)
    np.testing.assert_array_equal(theirs.contexts, ours.contexts)
    np.testing.assert_array_equal(theirs.margins, ours.margins)
    np.testing.assert_array_equal(theirs.signatures, ours.signatures)
    np.testing.assert_array_equal(served.signature_table(), wall_map.signature_table())
    assert served.version == wall_map.version and served.n_contexts() == wall_map.n_contexts()
    for a in range(wall_map.space.n_actions):
        for c in range(wall_map.n_contexts(a)):
            mine, copy = wall_map.outcomes(a, c), served.outcomes(a, c)
            assert copy["count"] == mine["count"] and copy["next_signatures"] == mine["next_signatures"]
            np.testing.assert_array_equal(copy["model"]["coef"], mine["model"]["coef"])
    # no stored points: a fraction of the map's memory
    assert served.stats()["memory_bytes"] < wall_map.stats()["memory_bytes"] / 2
    assert sum(served.stats()["points_stored"]) == 0
    # read-only: what would need the stores is refused, and the copy stays as it was
    s, a, ns, r, done = wall_transitions(10, seed=5)
    for refused in (lambda: served.add(s, a, ns, r, done), served.refit, served.snapshot,
                    served.export_contexts):
        with pytest.raises(ValueError, match="serving copy"):
            refused()
    np.testing.assert_array_equal(served.lookup(probe).contexts, ours.contexts)
    # foreign or damaged bytes
    with pytest.raises(ValueError, match="bad magic"):
        ContextMap.serving_copy(wall_map.snapshot())
    with pytest.raises(ValueError, match="checksum"):
        ContextMap.serving_copy(exported[:-1] + bytes([exported[-1] ^ 1]))
    with pytest.raises(ValueError, match="must be bytes"):
        ContextMap.serving_copy("contexts")


def test_lookup_by_quadratic_features_matches_the_per_piece_form(wall_map):
    """Lookups up to 64 features take one GEMM of quadratic features; states far from
    every piece too must get the contexts (and nearly the margins) of the direct form."""
    cm = wall_map
    assert cm._lk_quad is not None
    rng = np.random.default_rng(5)
    probe = np.r_[rng.uniform(-5, 15, (2000, 2)), rng.uniform(-1e3, 1e3, (200, 2))]
    fast = cm.lookup(probe)
    table, cm._lk_quad = cm._lk_quad, None
    try:
        direct = cm.lookup(probe)
    finally:
        cm._lk_quad = table
    assert np.array_equal(fast.contexts, direct.contexts)
    assert np.array_equal(fast.signatures, direct.signatures)
    finite = np.isfinite(direct.margins)
    assert np.array_equal(finite, np.isfinite(fast.margins))
    assert np.allclose(fast.margins[finite], direct.margins[finite], rtol=1e-6, atol=1e-6)
