"""The warp soft-split kernel against the numpy reference (warp's CPU device here; CUDA where marked gpu)."""
from __future__ import annotations

import numpy as np
import pytest

from classmap.core import backend
from classmap.core.pcd import PCD, Piece, weighted_stats

wm = pytest.importorskip("classmap.core.warp_mixture")

HAS_CUDA = backend.cuda_available()
needs_cuda = pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device visible to warp")


def numpy_soft_sum(Zs, ws, Ss, parts, N):
    """The weighted soft code of the points, as PCD._mixture_dl computes it before the model bits."""
    codes = PCD._codes_of_parts(Zs, ws, Ss, parts, N)
    lo = codes.min(axis=1)
    soft = lo - np.log2(np.exp2(lo[:, None] - codes).sum(axis=1))
    return float((ws * soft).sum())


def random_node(rng, n, d, L, scatter):
    """Points of one node (far from the origin, as CHOP's deep nodes are) and L leaves fitted to parts of it."""
    Z = rng.normal(size=(n, d)) * rng.uniform(1.0, 30.0, size=d) + rng.uniform(-1e3, 1e3, size=d)
    Z[: n // 3] += rng.normal(size=d) * 40.0  # a second blob: codes far apart, the mixture's minimum matters
    w = rng.uniform(0.2, 3.0, size=n)
    if scatter == "diag":
        S = rng.uniform(0.0, 2.0, size=(n, d))
    elif scatter == "full":
        B = rng.normal(size=(n, d, d)) * 0.5
        S = np.einsum("nab,ncb->nac", B, B)
    else:
        S = None
    basis = np.linalg.qr(rng.normal(size=(d, d)))[0]
    parts = []
    for j in range(L):
        idx = rng.choice(n, max(d + 2, n // max(L, 1)), replace=False)
        W, mean, cov = weighted_stats(Z[idx], w[idx], None if S is None else S[idx])
        family = ("full", "diag", "spherical")[j % 3]
        parts.append(Piece(W, mean, cov, family, basis if j % 2 else None))
    return Z, w, S, parts


def piece_inputs(parts, N):
    params = [p.code_params() for p in parts]
    means = np.array([p.mean for p in parts])
    V = np.array([v for v, _ in params])
    lam = np.array([lam for _, lam in params])
    off = np.array([PCD._code_offset(p.weight, lam, N) for p, (_, lam) in zip(parts, params)])
    return means, V, lam, off


@pytest.mark.parametrize("d, L", [(1, 1), (2, 3), (3, 7), (5, 2), (8, 64), (16, 5), (19, 3)])
@pytest.mark.parametrize("scatter", [None, "diag", "full"])
@pytest.mark.parametrize("kernel", ["auto", "generic"])
def test_one_node_matches_numpy(monkeypatch, d, L, scatter, kernel):
    # "auto": the fixed-size kernel for d <= 16 (the generic one above); "generic": the runtime-d kernel
    monkeypatch.setattr(wm, "KERNEL", kernel)
    rng = np.random.default_rng(10 * d + L + {None: 0, "diag": 1, "full": 2}[scatter])
    n = 700
    Z, w, S, parts = random_node(rng, n, d, L, scatter)
    N = 3.0 * float(w.sum())
    got = wm.mixture_code_sums(Z, w, *piece_inputs(parts, N), S, device="cpu")
    assert got.shape == (1,)
    assert got[0] == pytest.approx(numpy_soft_sum(Z, w, S, parts, N), rel=1e-9, abs=0)


def test_segments_match_one_call_per_node(monkeypatch):
    """A level of nodes in one launch (empty nodes, nodes over several chunks, one piece and many)
    gives each node's own sum."""
    monkeypatch.setattr(wm, "CPU_CHUNK_ROWS", 64)  # nodes straddle many chunks
    rng = np.random.default_rng(5)
    d, N = 4, 1e5
    sizes, n_parts = [0, 300, 1, 129, 0, 64, 500], [0, 3, 2, 1, 4, 64, 9]
    Zs, ws, Ss, inputs = [], [], [], []
    for n, L in zip(sizes, n_parts):
        Z, w, S, parts = random_node(rng, max(n, 40), d, max(L, 1), "diag")
        Zs.append(Z[:n]), ws.append(w[:n]), Ss.append(S[:n])
        inputs.append((parts[:L], piece_inputs(parts, N) if L else None))
    offsets = np.concatenate(([0], np.cumsum(sizes)))
    piece_offsets = np.concatenate(([0], np.cumsum(n_parts)))
    stacked = [np.concatenate([x[1][k] for x in inputs if x[1] is not None]) for k in range(4)]
    got = wm.mixture_code_sums(np.concatenate(Zs), np.concatenate(ws), *stacked, np.concatenate(Ss),
                               offsets=offsets, piece_offsets=piece_offsets, device="cpu")
    assert got.shape == (len(sizes),)
    for s, (Z, w, S, (parts, _)) in enumerate(zip(Zs, ws, Ss, inputs)):
        if len(Z) == 0:
            assert got[s] == 0.0
        else:
            assert got[s] == pytest.approx(numpy_soft_sum(Z, w, S, parts, N), rel=1e-9, abs=0)
    # the same nodes as index lists into shuffled points held on the device (nothing gathered)
    Zall, wall, Sall = np.concatenate(Zs), np.concatenate(ws), np.concatenate(Ss)
    perm = rng.permutation(len(Zall))
    inverse = np.argsort(perm)  # Zall[i] is now row inverse[i]
    wp = wm.wp
    on_device = [wp.array(a[perm], dtype=wp.float64, device="cpu") for a in (Zall, wall, Sall)]
    by_rows = wm.mixture_code_sums(on_device[0], on_device[1], *stacked, on_device[2], rows=inverse,
                                   offsets=offsets, piece_offsets=piece_offsets, device="cpu")
    np.testing.assert_allclose(by_rows, got, rtol=1e-13, atol=0)


def test_deterministic_and_independent_of_chunking(monkeypatch):
    rng = np.random.default_rng(6)
    Z, w, S, parts = random_node(rng, 1000, 6, 11, "full")
    args = (Z, w, *piece_inputs(parts, 5e4), S)
    a = wm.mixture_code_sums(*args, device="cpu")
    assert np.array_equal(a, wm.mixture_code_sums(*args, device="cpu"))
    monkeypatch.setattr(wm, "CPU_CHUNK_ROWS", 7)
    assert wm.mixture_code_sums(*args, device="cpu")[0] == pytest.approx(a[0], rel=1e-12)


def test_far_codes_do_not_underflow():
    """Points thousands of bits away from every piece still get a finite soft code (the
    running minimum keeps the sum of 2^(lo - code) at >= 1)."""
    rng = np.random.default_rng(7)
    Z, w, _, parts = random_node(rng, 200, 3, 4, None)
    Z = Z + 1e5
    N = 1e4
    got = wm.mixture_code_sums(Z, w, *piece_inputs(parts, N), device="cpu")[0]
    ref = numpy_soft_sum(Z, w, None, parts, N)
    assert np.isfinite(got) and ref > 1e6
    assert got == pytest.approx(ref, rel=1e-9)


def test_bad_inputs_raise_value_error():
    rng = np.random.default_rng(8)
    Z, w, S, parts = random_node(rng, 50, 3, 2, "diag")
    means, V, lam, off = piece_inputs(parts, 100.0)

    def call(**kw):
        args = dict(Z=Z, weights=w, means=means, rotations=V, variances=lam, code_offsets=off, scatter=S,
                    device="cpu")
        args.update(kw)
        return wm.mixture_code_sums(**args)

    bad_z = Z.copy()
    bad_z[3, 1] = np.nan
    cases = [
        (dict(Z=Z[:, 0]), "Z must be 2-D"),
        (dict(Z=bad_z), "Z contains NaN"),
        (dict(weights=w[:-1]), "weights must have shape"),
        (dict(weights=-w), "weights must be finite and >= 0"),
        (dict(means=means[:, :2]), "means must have shape"),
        (dict(rotations=V[:1]), "rotations must have shape"),
        (dict(variances=np.zeros_like(lam)), "variances must be positive"),
        (dict(code_offsets=off * np.inf), "code_offsets contains NaN"),
        (dict(scatter=S[:, :2]), "scatter must have shape"),
        (dict(scatter=S * np.nan), "scatter contains NaN"),
        (dict(offsets=[0, 60]), "offsets must rise from 0 to 50"),
        (dict(offsets=[0, 30, 20, 50], piece_offsets=[0, 1, 1, 2]), "offsets must rise"),
        (dict(offsets=[0.0, 50.0]), "integer"),
        (dict(offsets=[0, 20, 50], piece_offsets=[0, 2]), "piece_offsets must have 3 entries"),
        (dict(offsets=[0, 20, 50], piece_offsets=[0, 2, 2]), "has no pieces"),
        (dict(Z="points"), "Z must be an array of numbers"),
        (dict(rows=[0, 50]), "rows must index the 50 points"),
        (dict(rows=[0.5, 1.0]), "rows must be a 1-D array of integer"),
        (dict(rows=[0, 1, 2], offsets=[0, 50]), "offsets must rise from 0 to 3"),
        (dict(Z=wm.wp.array(Z, dtype=wm.wp.float32, device="cpu")), "Z must have dtype float64"),
        (dict(device="tpu"), "device"),
    ]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(wm, "KERNEL", "fast")
        with pytest.raises(ValueError, match="KERNEL must be"):
            call()
    for kw, message in cases:
        with pytest.raises(ValueError, match=message):
            call(**kw)
    # nothing was changed by the failed calls: the good call still gives the reference
    assert call()[0] == pytest.approx(numpy_soft_sum(Z, w, S, parts, 100.0), rel=1e-9)


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("d, L, scatter", [(4, 64, None), (16, 9, "diag"), (7, 5, "full"), (24, 6, "diag")])
@pytest.mark.parametrize("kernel", ["auto", "generic"])
def test_cuda_matches_numpy(monkeypatch, d, L, scatter, kernel):
    monkeypatch.setattr(wm, "KERNEL", kernel)
    rng = np.random.default_rng(300 + d)
    Z, w, S, parts = random_node(rng, 60_000, d, L, scatter)
    N = float(w.sum())
    got = wm.mixture_code_sums(Z, w, *piece_inputs(parts, N), S, device="cuda")
    assert got[0] == pytest.approx(numpy_soft_sum(Z, w, S, parts, N), rel=1e-9, abs=0)
    cpu = wm.mixture_code_sums(Z, w, *piece_inputs(parts, N), S, device="cpu")
    assert got[0] == pytest.approx(cpu[0], rel=1e-12)


@pytest.mark.gpu
@needs_cuda
def test_cuda_segments_and_determinism():
    rng = np.random.default_rng(301)
    d, N = 16, 1e6
    sizes, n_parts = [5000, 0, 1, 70_000, 333], [2, 0, 1, 64, 7]
    Zs, ws, inputs = [], [], []
    for n, L in zip(sizes, n_parts):
        Z, w, _, parts = random_node(rng, max(n, 40), d, max(L, 1), None)
        Zs.append(Z[:n]), ws.append(w[:n])
        inputs.append((parts[:L], piece_inputs(parts, N) if L else None))
    stacked = [np.concatenate([x[1][k] for x in inputs if x[1] is not None]) for k in range(4)]
    kw = dict(offsets=np.concatenate(([0], np.cumsum(sizes))), piece_offsets=np.concatenate(([0], np.cumsum(n_parts))),
              device="cuda")
    got = wm.mixture_code_sums(np.concatenate(Zs), np.concatenate(ws), *stacked, **kw)
    assert np.array_equal(got, wm.mixture_code_sums(np.concatenate(Zs), np.concatenate(ws), *stacked, **kw))
    for s, (Z, w, (parts, _)) in enumerate(zip(Zs, ws, inputs)):
        ref = numpy_soft_sum(Z, w, None, parts, N) if len(Z) else 0.0
        assert got[s] == pytest.approx(ref, rel=1e-9, abs=0)


def compressed_blobs(rng, n, d, layout):
    """Weighted points with their own scatter (full matrices or diagonals), as a PointStore keeps them."""
    centres = rng.normal(scale=8.0, size=(4, d))
    X = centres[rng.integers(0, 4, n)] + rng.normal(size=(n, d)) * rng.uniform(0.5, 2.0, size=d)
    w = rng.integers(1, 4, size=n).astype(np.float64)
    B = rng.normal(size=(n, d, d)) * 0.3
    S = np.einsum("nab,ncb->nac", B, B) * w[:, None, None]
    return X, w, (S if layout == "full" else np.diagonal(S, axis1=1, axis2=2).copy())


@pytest.mark.parametrize("layout", [None, "full", "diag"])
def test_fit_soft_splits_on_the_device_match_numpy(monkeypatch, layout):
    """PCD's soft splits on warp's CPU device: each node's mixture DL as numpy's to 1e-9, and
    the same decomposition (labels, DL) from a whole fit (every node on the device)."""
    monkeypatch.setattr(wm, "MIN_DEVICE_CODES", 0)
    rng = np.random.default_rng(40)
    X, w, S = compressed_blobs(rng, 900, 3, layout or "full")
    S = None if layout is None else S
    model = PCD(device="warp-cpu")
    Z = X / 0.05
    Sz = None if S is None else S / 0.05 ** 2
    for idx in (np.arange(900), rng.choice(900, 150, replace=False)):
        parts = []
        for part in np.array_split(rng.permutation(idx), 5):
            W, mean, cov = weighted_stats(Z[part], w[part], None if Sz is None else Sz[part])
            parts.append(Piece(W, mean, cov, ("full", "diag", "spherical", "full", "full")[len(parts)], None))
        args = (Z[idx], w[idx], None if Sz is None else Sz[idx], parts, 5000.0)
        got, ref = model._mixture_dl(*args), model._mixture_dl(*args, device="cpu")
        assert got == pytest.approx(ref, rel=1e-9, abs=0)
        # the node as row indices into all the points: the device keeps them, only the indices go up
        by_rows = (Z, w, Sz, parts, 5000.0)
        assert model._mixture_dl(*by_rows, rows=idx) == pytest.approx(ref, rel=1e-9, abs=0)
        assert model._mixture_dl(*by_rows, rows=idx, device="cpu") == ref
    kw = dict(sample_weight=w) if S is None else dict(sample_weight=w, point_scatter=S)
    ref = PCD().fit(X, **kw)
    dev = PCD(device="warp-cpu").fit(X, **kw)
    assert np.array_equal(ref.labels_, dev.labels_)
    assert dev.description_length_ == pytest.approx(ref.description_length_, rel=1e-9)


def test_small_nodes_stay_on_numpy(monkeypatch):
    """Below MIN_DEVICE_CODES point-piece codes a node is coded by numpy (bit for bit the reference);
    at and above it by the kernel."""
    rng = np.random.default_rng(42)
    Z, w, S, parts = random_node(rng, 100, 3, 4, "diag")
    model = PCD(device="warp-cpu")
    rows = np.arange(100)
    ref = model._mixture_dl(Z, w, S, parts, 1e4, device="cpu")
    wm.release_resident()
    monkeypatch.setattr(wm, "MIN_DEVICE_CODES", 401)
    assert model._mixture_dl(Z, w, S, parts, 1e4, rows=rows) == ref
    assert wm._RESIDENT[0] is None  # numpy: nothing went to the device
    monkeypatch.setattr(wm, "MIN_DEVICE_CODES", 400)
    assert model._mixture_dl(Z, w, S, parts, 1e4, rows=rows) == pytest.approx(ref, rel=1e-9)
    assert wm._RESIDENT[0] is not None  # the kernel: the points are on the device
    wm.release_resident()


@pytest.mark.gpu
@needs_cuda
def test_cuda_fit_matches_numpy(monkeypatch):
    import classmap.core.pcd as pcd_module

    monkeypatch.setattr(wm, "MIN_DEVICE_CODES", 0)
    monkeypatch.setattr(pcd_module, "MIN_DEVICE_STATS_ROWS", 0)  # piece statistics on the card too
    rng = np.random.default_rng(41)
    X, w, S = compressed_blobs(rng, 10_000, 6, "diag")
    ref = PCD().fit(X, sample_weight=w, point_scatter=S)
    dev = PCD(device="cuda").fit(X, sample_weight=w, point_scatter=S)
    assert np.array_equal(ref.labels_, dev.labels_)
    assert dev.description_length_ == pytest.approx(ref.description_length_, rel=1e-9)


def test_resident_points_are_uploaded_once_per_point_set():
    rng = np.random.default_rng(9)
    Z, w, S, parts = random_node(rng, 400, 3, 3, "diag")
    a = wm.resident_points(Z, w, S, device="cpu")
    assert wm.resident_points(Z, w, S, device="cpu") is a  # the same arrays: no second upload
    np.testing.assert_array_equal(a[0].numpy(), Z)
    Z2 = Z.copy()
    b = wm.resident_points(Z2, w, S, device="cpu")
    assert b is not a and wm.resident_points(Z2, w, None, device="cpu")[2] is None
    rows = rng.permutation(400)[:150]
    by_rows = wm.mixture_code_sums(*b[:2], *piece_inputs(parts, 1e4), b[2], rows=rows, device="cpu")
    assert by_rows[0] == pytest.approx(numpy_soft_sum(Z[rows], w[rows], S[rows], parts, 1e4), rel=1e-9)
    wm.release_resident()
    assert wm._RESIDENT[0] is None


@pytest.mark.parametrize("scatter", [None, "diag", "full"])
def test_shortest_codes_match_pcd_reassignment(scatter):
    """shortest_codes gives PCD._shortest_code's choice and bits (candidates with repeats, unusable
    pieces, rows with no usable candidate, a subset of rows)."""
    rng = np.random.default_rng(60 + len(scatter or ""))
    Z, w, S, parts = random_node(rng, 800, 4, 9, scatter)
    N = 2e4
    pieces = list(parts)
    pieces[4] = None  # an empty label, as _fit_pieces gives
    usable = np.array([p is not None for p in pieces])
    usable[6] = False
    cand = rng.integers(0, 9, size=(800, 5))
    cand[:20] = 6  # nothing usable: -1 and inf
    rows = np.sort(rng.choice(800, 500, replace=False))
    model = PCD()
    for r, c in ((np.arange(800), cand), (rows, cand[rows])):
        ref_choice, ref_bits = model._shortest_code(Z, w, S, N, r, c, pieces, usable)
        live = [p if p is not None else parts[0] for p in pieces]  # placeholders for unusable pieces
        got_choice, got_bits = wm.shortest_codes(Z, w, *piece_inputs(live, N), c, S, usable=usable,
                                                 rows=None if len(r) == 800 else r, device="cpu")
        np.testing.assert_array_equal(got_choice, ref_choice)
        fin = np.isfinite(ref_bits)
        np.testing.assert_array_equal(fin, np.isfinite(got_bits))
        np.testing.assert_allclose(got_bits[fin], ref_bits[fin], rtol=1e-12, atol=0)
    assert (got_choice == -1).sum() > 0
    with pytest.raises(ValueError, match="candidates must be piece indices"):
        wm.shortest_codes(Z, w, *piece_inputs(parts, N), cand + 9, device="cpu")
    with pytest.raises(ValueError, match="candidates must be an integer array"):
        wm.shortest_codes(Z, w, *piece_inputs(parts, N), cand[:-1], device="cpu")
    with pytest.raises(ValueError, match="usable must be"):
        wm.shortest_codes(Z, w, *piece_inputs(parts, N), cand, usable=usable[:-1], device="cpu")


@pytest.mark.gpu
@needs_cuda
def test_cuda_shortest_codes_match_pcd_reassignment():
    rng = np.random.default_rng(61)
    Z, w, S, parts = random_node(rng, 50_000, 16, 16, "diag")
    cand = rng.integers(0, 16, size=(50_000, 11))
    usable = np.ones(16, dtype=bool)
    ref_choice, ref_bits = PCD()._shortest_code(Z, w, S, 1e6, np.arange(50_000), cand, parts, usable)
    choice, bits = wm.shortest_codes(Z, w, *piece_inputs(parts, 1e6), cand, S, device="cuda")
    assert np.mean(choice == ref_choice) > 0.9999  # codes equal to ~1e-15: only near-ties may differ
    np.testing.assert_allclose(bits, ref_bits, rtol=1e-12, atol=0)


@pytest.mark.parametrize("layout", [None, "diag"])
def test_fit_reassignment_on_the_device_matches_numpy(monkeypatch, layout):
    """A fit on warp's CPU device picks each point's shortest code with the kernel (reassignment
    rounds, light pieces dissolved): the same labels and DL as the numpy fit."""
    calls = []
    kernel = wm.shortest_codes

    def counted(*args, **kwargs):
        calls.append(len(args[6]))
        return kernel(*args, **kwargs)

    monkeypatch.setattr(wm, "shortest_codes", counted)
    rng = np.random.default_rng(43)
    X, w, S = compressed_blobs(rng, 3000, 4, "diag")
    kw = dict(sample_weight=w) if layout is None else dict(sample_weight=w, point_scatter=S)
    ref = PCD().fit(X, **kw)
    assert not calls  # the numpy reference never enters the kernel
    dev = PCD(device="warp-cpu").fit(X, **kw)
    assert calls and max(calls) == 3000  # every point's candidates in one launch
    assert np.array_equal(ref.labels_, dev.labels_)
    assert dev.description_length_ == pytest.approx(ref.description_length_, rel=1e-9)


@pytest.mark.parametrize("layout", [None, "full", "diag"])
def test_chop_levels_on_the_device_grow_the_numpy_tree(monkeypatch, layout):
    """On warp's CPU device every CHOP level is projected, scanned and split there
    (warp_level_scan, DeviceLevel.split): the same tree (nodes, kept cuts, their axes and
    offsets) and the same labels and DL as the numpy loop."""
    from classmap.core import warp_cutscan

    levels = []
    scan = warp_cutscan.warp_level_scan

    def counted(*args, **kwargs):
        levels.append(len(args[1]))
        return scan(*args, **kwargs)

    monkeypatch.setattr(warp_cutscan, "warp_level_scan", counted)
    rng = np.random.default_rng(44)
    X, w, S = compressed_blobs(rng, 2500, 3, layout or "full")
    kw = dict(sample_weight=w) if layout is None else dict(sample_weight=w, point_scatter=S)
    ref = PCD().fit(X, **kw)
    assert not levels
    dev = PCD(device="warp-cpu").fit(X, **kw)
    assert levels and levels[0] == 2500  # the root's level: every point, in one launch set
    assert dev.chop_tree_size_ == ref.chop_tree_size_
    chops = [[s.detail for s in m.history_ if s.kind == "chop"] for m in (ref, dev)]
    assert len(chops[0]) == len(chops[1]) > 1
    for a, b in zip(*chops):
        assert (a["depth"], a["axis"]) == (b["depth"], b["axis"])
        np.testing.assert_array_equal(a["members"], b["members"])
        assert a["members"].dtype == b["members"].dtype == np.int64
        assert b["offset"] == pytest.approx(a["offset"], rel=1e-9, abs=1e-9)
    assert np.array_equal(ref.labels_, dev.labels_)
    assert dev.description_length_ == pytest.approx(ref.description_length_, rel=1e-9)


def test_labels_are_numbered_by_first_point():
    """Collections are numbered in the order of their first point, so two fits with the same
    partition (numpy, or statistics summed in another order on a device) give the same labels."""
    rng = np.random.default_rng(45)
    X, w, S = compressed_blobs(rng, 2000, 3, "diag")
    model = PCD().fit(X, sample_weight=w, point_scatter=S)
    labels = model.labels_
    assert model.n_clusters_ >= 3
    _, first = np.unique(labels, return_index=True)
    assert np.all(np.diff(first) > 0) and labels[0] == 0
    # the same partition relabelled at random comes back numbered the same way
    perm = rng.permutation(model.n_clusters_)
    again = PCD._canonical_collections(perm[model.piece_collection_], model.piece_labels_)
    np.testing.assert_array_equal(again[model.piece_labels_], labels)


@pytest.mark.parametrize("layout", [None, "full", "diag"])
def test_piece_statistics_on_the_device_match_the_host(monkeypatch, layout):
    """Reassignment's piece statistics summed on the device (segment_stats over the resident
    points) equal weighted_stats' to rounding, with empty and zero-weight labels as None; and a
    whole fit with them gives numpy's labels and DL."""
    import classmap.core.pcd as pcd_module

    rng = np.random.default_rng(45)
    X, w, S = compressed_blobs(rng, 2000, 3, layout or "full")
    S = None if layout is None else S
    w = w.copy()
    piece_of = rng.integers(0, 9, len(X))
    piece_of[piece_of == 4] = 5  # label 4 empty
    w[piece_of == 7] = 0.0  # label 7 weightless
    model = PCD(device="warp-cpu")
    model.families = ("full", "diag", "spherical")
    host = PCD(device="cpu")
    host.families = model.families
    monkeypatch.setattr(pcd_module, "MIN_DEVICE_STATS_ROWS", 0)
    wm.release_resident()
    got = model._fit_pieces(X, w, S, 2000.0, piece_of)
    ref = host._fit_pieces(X, w, S, 2000.0, piece_of)
    assert wm._RESIDENT[0] is not None  # the device path ran
    assert [p is None for p in got] == [p is None for p in ref] == [k in (4, 7) for k in range(9)]
    for a, b in zip(got, ref):
        if a is None:
            continue
        assert a.weight == pytest.approx(b.weight, rel=1e-12)
        np.testing.assert_allclose(a.mean, b.mean, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(a.cov, b.cov, rtol=1e-10, atol=1e-12 * np.abs(b.cov).max())
        assert a.family == b.family
    X2, w2, S2 = compressed_blobs(np.random.default_rng(46), 3000, 4, layout or "full")
    kw = dict(sample_weight=w2) if layout is None else dict(sample_weight=w2, point_scatter=S2)
    ref_fit = PCD().fit(X2, **kw)
    dev_fit = PCD(device="warp-cpu").fit(X2, **kw)
    assert np.array_equal(ref_fit.labels_, dev_fit.labels_)
    assert dev_fit.description_length_ == pytest.approx(ref_fit.description_length_, rel=1e-9)
    wm.release_resident()


def test_soft_splits_of_a_wave_go_to_the_device_together(monkeypatch):
    """Nodes whose subtrees complete together have their soft splits coded in one launch (one
    segment each): each segment's DL is the node's own, and the fit's tree, repairs, labels and
    DL are numpy's."""
    monkeypatch.setattr(wm, "MIN_DEVICE_CODES", 0)
    rng = np.random.default_rng(47)
    Z, w, S, parts = random_node(rng, 600, 3, 5, "diag")
    model = PCD(device="warp-cpu")
    segments = [(np.arange(0, 600, 2), parts[:2]), (rng.permutation(600)[:250], parts[1:5]), (None, parts[3:])]
    points = wm.resident_points(Z, w, S, device="cpu")
    together = model._mixture_dls_on_device(points, segments, 1e4, "cpu")
    alone = [model._mixture_dls_on_device(points, [seg], 1e4, "cpu")[0] for seg in segments]
    host = [model._mixture_dl(Z, w, S, seg_parts, 1e4, device="cpu", rows=rows) for rows, seg_parts in segments]
    assert together == pytest.approx(alone, rel=1e-12) and together == pytest.approx(host, rel=1e-9)

    launches = []
    kernel = wm.mixture_code_sums

    def counted(*args, offsets=None, **kwargs):
        launches.append(1 if offsets is None else len(offsets) - 1)
        return kernel(*args, offsets=offsets, **kwargs)

    monkeypatch.setattr(wm, "mixture_code_sums", counted)
    X, w2, _ = compressed_blobs(np.random.default_rng(48), 3000, 3, "full")
    ref = PCD().fit(X, sample_weight=w2)
    assert not launches
    dev = PCD(device="warp-cpu").fit(X, sample_weight=w2)
    assert max(launches) > 1  # some wave had several nodes' soft splits
    assert dev.chop_tree_size_ == ref.chop_tree_size_
    # fragment repair's pair codes went to the device too, all pairs of a round in one launch
    repairs = [[(s.detail["a"], s.detail["b"], s.detail["dl_delta"]) for s in m.history_ if s.kind == "repair"]
               for m in (ref, dev)]
    assert len(repairs[0]) == len(repairs[1]) > 5
    for (a, b, delta), (a2, b2, delta2) in zip(*repairs):
        assert (a, b) == (a2, b2) and delta2 == pytest.approx(delta, rel=1e-9)
    assert np.array_equal(ref.labels_, dev.labels_)
    assert dev.description_length_ == pytest.approx(ref.description_length_, rel=1e-9)
    wm.release_resident()


def test_neighbor_candidates_are_built_on_the_device_as_numpy_builds_them():
    """Each row's own label then its neighbours' labels, for all rows or some, from a graph kept on the
    device across calls (one upload per graph); device candidates go to shortest_codes unconverted."""
    rng = np.random.default_rng(12)
    n, k = 900, 6
    labels = rng.integers(0, 7, size=n)
    neighbors = rng.integers(0, n, size=(n, k))
    expect = np.concatenate([labels[:, None], labels[neighbors]], axis=1)
    got = wm.neighbor_candidates(labels, neighbors, device="cpu")
    np.testing.assert_array_equal(got.numpy(), expect)
    assert wm.resident_neighbors(neighbors, device="cpu") is wm.resident_neighbors(neighbors, device="cpu")
    rows = np.sort(rng.choice(n, 300, replace=False))
    np.testing.assert_array_equal(wm.neighbor_candidates(labels, neighbors, rows=rows, device="cpu").numpy(),
                                  expect[rows])
    Z, w, S, parts = random_node(rng, n, 3, 7, None)
    ref = wm.shortest_codes(Z, w, *piece_inputs(parts, 1e4), expect, device="cpu")
    dev = wm.shortest_codes(Z, w, *piece_inputs(parts, 1e4), got, device="cpu")
    np.testing.assert_array_equal(ref[0], dev[0])
    np.testing.assert_array_equal(ref[1], dev[1])
    with pytest.raises(ValueError, match="labels must be"):
        wm.neighbor_candidates(labels[:-1], neighbors, device="cpu")
    with pytest.raises(ValueError, match="rows must be"):
        wm.neighbor_candidates(labels, neighbors, rows=np.array([n]), device="cpu")
    with pytest.raises(ValueError, match="device candidates"):
        wm.shortest_codes(Z, w, *piece_inputs(parts, 1e4),
                          wm.neighbor_candidates(labels, neighbors, rows=rows, device="cpu"), device="cpu")
    wm.release_resident()
    assert wm._RESIDENT_NEIGHBORS[0] is None
