"""The warp cut scan against the numpy reference (warp's CPU device here; CUDA where marked gpu)."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from classmap.core import backend
from classmap.core.cutscan import cut_scan

wp_cutscan = pytest.importorskip("classmap.core.warp_cutscan")
warp_cut_scan = wp_cutscan.warp_cut_scan

HAS_CUDA = backend.cuda_available()
needs_cuda = pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device visible to warp")


def random_level(rng, d, sizes, ties=True, scatter=True, int_weights=True):
    """A CHOP level: collections of the given sizes (empty and tiny ones too), centred per collection."""
    n = int(sum(sizes))
    offsets = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
    Y = rng.normal(size=(n, d)) * rng.uniform(0.5, 20.0, size=d)
    if ties and n:
        Y[::3, 0] = np.round(Y[::3, 0])  # repeated projections on axis 0
        Y[1::4, -1] = np.round(Y[1::4, -1] / 4.0) * 4.0
        Y[rng.random(n) < 0.1, d // 2] = -0.0  # -0.0 and +0.0 are one value for the order
        Y[rng.random(n) < 0.1, d // 2] = 0.0
    for a, b in zip(offsets[:-1], offsets[1:]):
        if b > a:
            Y[a:b] -= Y[a:b].mean(axis=0)
    if int_weights:
        w = rng.integers(1, 5, size=n).astype(np.float64)
    else:
        w = rng.uniform(0.2, 3.0, size=n)
    S = rng.uniform(0.0, 0.4, size=(n, d)) if scatter else None
    return Y, w, offsets, S


def assert_same_cuts(ref, got):
    fin = np.isfinite(ref.cost)
    np.testing.assert_array_equal(fin, np.isfinite(got.cost))
    np.testing.assert_allclose(got.cost[fin], ref.cost[fin], rtol=1e-9, atol=0)
    np.testing.assert_array_equal(got.threshold, ref.threshold)
    np.testing.assert_allclose(got.left_weight, ref.left_weight, rtol=1e-12, atol=1e-12)
    assert np.all(got.threshold[~fin] == 0) and np.all(got.left_weight[~fin] == 0)


@pytest.mark.parametrize("d", [1, 2, 3, 5, 8, 9, 12, 16])
@pytest.mark.parametrize("scatter", [False, True])
def test_matches_numpy_on_random_levels(d, scatter):
    rng = np.random.default_rng(100 + d + 50 * scatter)
    sizes = [0, 1, 2, 3, 17, 250, 0, 90, 600, 5]
    Y, w, off, S = random_level(rng, d, sizes, scatter=scatter)
    N, m_min = float(w.sum()) * 1.5, 3.0
    ref = cut_scan(Y, w, off, N, m_min, S)
    got = warp_cut_scan(Y, w, off, N, m_min, S, device="cpu")
    assert_same_cuts(ref, got)
    assert np.isfinite(ref.cost).sum() > 0  # the comparison covers real cuts, not only "no cut"


@pytest.mark.parametrize("d", [4, 11])
def test_many_chunks_blocks_and_axis_batches(monkeypatch, d):
    # Tiny chunks and batches make one small input cross every chunk, scan-block and batch boundary.
    monkeypatch.setattr(wp_cutscan, "CPU_CHUNK", 3)
    monkeypatch.setattr(wp_cutscan, "ROWS_PER_BATCH", 900)
    rng = np.random.default_rng(7 + d)
    Y, w, off, S = random_level(rng, d, [40, 0, 1, 333, 7, 120], int_weights=False)
    ref = cut_scan(Y, w, off, 700.0, 2.5, S)
    got = warp_cut_scan(Y, w, off, 700.0, 2.5, S, device="cpu")
    assert_same_cuts(ref, got)


def _poison_kept_buffers():
    # stale contents of every kept scratch buffer: NaN floats, out-of-range indices
    for buf in wp_cutscan._SCRATCH.values():
        if buf.dtype in (wp_cutscan.wp.float64, wp_cutscan.wp.float32):
            buf.fill_(float("nan"))
        else:
            buf.fill_(-123456)


@pytest.mark.parametrize("cap", [1 << 30, 40_000])
def test_kept_scratch_buffers_give_the_fresh_buffer_results(monkeypatch, cap):
    # Scans reuse their device buffers (grown, shrunk views, stale contents): each result must equal,
    # bit for bit, the scan with fresh buffers, and the numpy reference. With the small cap some
    # buffers are kept and the others allocated per scan.
    monkeypatch.setattr(wp_cutscan, "CPU_CHUNK", 5)
    rng = np.random.default_rng(21)
    shapes = [(5, [300, 0, 250]), (2, [40]), (9, [500, 120, 3]), (3, [7, 60, 1]), (1, [900]), (6, [80, 80])]
    levels = [random_level(rng, d, sizes, scatter=bool(i % 2)) for i, (d, sizes) in enumerate(shapes)]

    def scans():
        out = []
        for Y, w, off, S in levels:
            out.append(warp_cut_scan(Y, w, off, float(w.sum()) * 1.2, 2.0, S, device="cpu"))
            _poison_kept_buffers()
        return out

    monkeypatch.setattr(wp_cutscan, "SCRATCH_BYTES", 0)
    wp_cutscan.release_scratch()
    fresh = scans()
    assert not wp_cutscan._SCRATCH
    monkeypatch.setattr(wp_cutscan, "SCRATCH_BYTES", cap)
    for _ in range(2):  # first pass grows the buffers, second reuses them
        kept = scans()
        assert wp_cutscan._SCRATCH
        held = sum(b.size * wp_cutscan.wp.types.type_size_in_bytes(b.dtype) for b in wp_cutscan._SCRATCH.values())
        assert held <= cap
        for (Y, w, off, S), a, b in zip(levels, fresh, kept):
            for f in ("cost", "threshold", "left_weight"):
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
            assert_same_cuts(cut_scan(Y, w, off, float(w.sum()) * 1.2, 2.0, S), b)
    wp_cutscan.release_scratch()
    assert not wp_cutscan._SCRATCH


def test_gather_from_the_sorted_arrays_equals_the_gather_from_the_rows(monkeypatch):
    # Several (axis, collection) segments per sort: the pass after the segment sort reads the sorted
    # projections and weights in order (GATHER_FROM_SORTED) instead of Y and w at random rows. The same
    # rows and values in the same order: bit-identical results, with float32 ties fixed up, small chunks
    # and several axis batches (so kept buffers are reused by a later batch with the other path's layout).
    monkeypatch.setattr(wp_cutscan, "CPU_CHUNK", 4)
    monkeypatch.setattr(wp_cutscan, "ROWS_PER_BATCH", 1500)
    rng = np.random.default_rng(44)
    levels = [random_level(rng, d, sizes, scatter=bool(i % 2), int_weights=bool(i % 3))
              for i, (d, sizes) in enumerate([(4, [300, 0, 250, 9]), (7, [500, 120, 3]), (3, [700]),
                                              (16, [60, 1, 200])])]
    results = {}
    for flag in (False, True):
        monkeypatch.setattr(wp_cutscan, "GATHER_FROM_SORTED", flag)
        results[flag] = [warp_cut_scan(Y, w, off, float(w.sum()) * 1.3, 2.0, S, device="cpu")
                         for Y, w, off, S in levels]
        _poison_kept_buffers()
    for (Y, w, off, S), a, b in zip(levels, results[False], results[True]):
        for f in ("cost", "threshold", "left_weight"):
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
        assert_same_cuts(cut_scan(Y, w, off, float(w.sum()) * 1.3, 2.0, S), b)
        assert np.isfinite(b.cost).sum() > 0


@pytest.mark.parametrize("one_axis_per_batch", [False, "rows", "knob"])
def test_single_collection_and_heavy_ties(monkeypatch, one_axis_per_batch):
    if one_axis_per_batch == "rows":  # one segment per sort: the sorted keys double as the sorted projections
        monkeypatch.setattr(wp_cutscan, "ROWS_PER_BATCH", 2000)
    elif one_axis_per_batch == "knob":  # the same path, chosen for one collection whatever its size
        monkeypatch.setattr(wp_cutscan, "SINGLE_COLLECTION_AXIS_BATCHES", True)
    rng = np.random.default_rng(3)
    Y = rng.integers(-4, 5, size=(2000, 6)).astype(np.float64)  # 9 distinct values per axis
    w = np.ones(len(Y))
    off = np.array([0, len(Y)])
    ref = cut_scan(Y, w, off, 2000.0, 10.0)
    got = warp_cut_scan(Y, w, off, 2000.0, 10.0, device="cpu")
    assert_same_cuts(ref, got)
    # every chosen threshold is the low side's largest grid value: ties are never split
    assert np.all(got.threshold == np.round(got.threshold))


@pytest.mark.parametrize("scale", [1e60, 1e100])
def test_huge_spreads(scale):
    # Variances of 1e120..1e200 exercise the overflow guard of the running log-products. Sides keep
    # >= 5 points: a one-point side's variance is pure rounding noise at this scale, in both paths.
    rng = np.random.default_rng(12)
    Y, w, off, _ = random_level(rng, 8, [300, 40], ties=False, scatter=False)
    Y *= scale
    ref = cut_scan(Y, w, off, 1000.0, 20.0)
    assert_same_cuts(ref, warp_cut_scan(Y, w, off, 1000.0, 20.0, device="cpu"))


def test_all_variances_floored():
    # Every point inside one bin: each side's variance is floored, so the cost depends on the side
    # weights only and many cuts tie up to rounding; the minimum cost must still agree.
    rng = np.random.default_rng(13)
    Y, w, off, _ = random_level(rng, 5, [200, 60], ties=False)
    Y *= 1e-3
    ref = cut_scan(Y, w, off, 500.0, 3.0)
    got = warp_cut_scan(Y, w, off, 500.0, 3.0, device="cpu")
    np.testing.assert_allclose(got.cost, ref.cost, rtol=1e-9)


def test_single_collection_signed_zeros_one_axis_per_batch(monkeypatch):
    monkeypatch.setattr(wp_cutscan, "ROWS_PER_BATCH", 10)
    rng = np.random.default_rng(14)
    Y, w, off, S = random_level(rng, 7, [900])
    ref = cut_scan(Y, w, off, 900.0, 4.0, S)
    assert_same_cuts(ref, warp_cut_scan(Y, w, off, 900.0, 4.0, S, device="cpu"))


def test_min_weight_forbids_every_cut():
    rng = np.random.default_rng(4)
    Y, w, off, _ = random_level(rng, 3, [5, 6, 0], scatter=False)
    got = warp_cut_scan(Y, w, off, 100.0, 1e9, device="cpu")
    assert np.all(np.isinf(got.cost)) and got.cost.shape == (3, 3)
    assert np.all(got.threshold == 0) and np.all(got.left_weight == 0)


def test_empty_inputs_give_empty_results():
    got = warp_cut_scan(np.zeros((0, 4)), np.zeros(0), [0, 0, 0], 1.0, 1.0, device="cpu")
    assert got.cost.shape == (2, 4) and np.all(np.isinf(got.cost))


def test_warp_arrays_are_accepted_without_copies():
    import warp as wp

    rng = np.random.default_rng(5)
    Y, w, off, S = random_level(rng, 7, [30, 44, 2])
    ref = cut_scan(Y, w, off, 200.0, 2.0, S)
    got = warp_cut_scan(wp.array(Y, dtype=wp.float64, device="cpu"), wp.array(w, dtype=wp.float64, device="cpu"),
                        off, 200.0, 2.0, wp.array(S, dtype=wp.float64, device="cpu"), device="cpu")
    assert_same_cuts(ref, got)
    with pytest.raises(ValueError, match="dtype"):
        warp_cut_scan(wp.array(Y.astype(np.float32), dtype=wp.float32, device="cpu"), w, off, 200.0, 2.0,
                      device="cpu")


def test_project_and_scan_matches_host_projection():
    rng = np.random.default_rng(6)
    D, K = 5, 4
    sizes = [60, 0, 3, 45]
    off = np.concatenate(([0], np.cumsum(sizes)))
    n = off[-1]
    X = rng.normal(size=(n, D)) * 4.0
    w = rng.integers(1, 3, size=n).astype(np.float64)
    A = rng.normal(size=(n, D, 2))
    Sfull = 0.05 * A @ A.transpose(0, 2, 1)  # each point's own scatter matrix
    means = np.stack([X[a:b].mean(0) if b > a else np.zeros(D) for a, b in zip(off[:-1], off[1:])])
    covs = np.stack([np.cov(X[a:b].T) if b - a > 1 else np.eye(D) for a, b in zip(off[:-1], off[1:])])
    lam, V = wp_cutscan.batched_eigh(covs)
    V = V[:, :, :K]
    seg = np.repeat(np.arange(len(sizes)), sizes)
    Yref = np.einsum("nj,njk->nk", X - means[seg], V[seg])
    Sref = np.einsum("njk,njm,nmk->nk", V[seg], Sfull, V[seg])
    ref = cut_scan(Yref, w, off, float(w.sum()), 2.0, Sref)
    got, Y = wp_cutscan.warp_project_and_scan(X, w, off, means, V, float(w.sum()), 2.0, scatter=Sfull,
                                              device="cpu", return_projection=True)
    np.testing.assert_allclose(Y, Yref, rtol=1e-12, atol=1e-12)
    fin = np.isfinite(ref.cost)
    np.testing.assert_array_equal(fin, np.isfinite(got.cost))
    np.testing.assert_allclose(got.cost[fin], ref.cost[fin], rtol=1e-9)
    # projections differ from the host's in the last bits, so thresholds agree to rounding
    np.testing.assert_allclose(got.threshold, ref.threshold, rtol=1e-9, atol=1e-9)


def test_batched_eigh_decreasing_and_exact():
    rng = np.random.default_rng(8)
    A = rng.normal(size=(20, 6, 6))
    C = A @ A.transpose(0, 2, 1)
    lam, V = wp_cutscan.batched_eigh(C)
    assert np.all(np.diff(lam, axis=1) <= 0)
    np.testing.assert_allclose(np.einsum("mij,mj,mkj->mik", V, lam, V), C, rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError):
        wp_cutscan.batched_eigh(np.ones((3, 2, 4)))


@pytest.mark.parametrize("bad, match", [
    (dict(Y=np.ones(5)), "2-D"),
    (dict(weights=np.ones(4)), "shape"),
    (dict(offsets=[0, 3]), "end at n"),
    (dict(offsets=[0, 4, 2, 5]), "non-decreasing"),
    (dict(offsets=[1, 5]), "start at 0"),
    (dict(n_total=0.0), "n_total"),
    (dict(n_total=float("nan")), "n_total"),
    (dict(min_weight="x"), "min_weight"),
    (dict(scatter_diag=np.ones((5, 3))), "shape"),
    (dict(device="gpu"), "device"),
])
def test_bad_arguments_raise_value_error(bad, match):
    args = dict(Y=np.arange(10.0).reshape(5, 2), weights=np.ones(5), offsets=[0, 2, 5], n_total=5.0,
                min_weight=1.0, scatter_diag=None, device="cpu")
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        warp_cut_scan(**args)


@pytest.mark.parametrize("field, value, match", [
    ("Y", np.nan, "Y"), ("Y", np.inf, "Y"), ("Y", 1e200, "Y"),
    ("w", -1.0, "weights"), ("w", np.nan, "weights"), ("S", np.nan, "scatter"),
])
def test_bad_values_found_by_the_kernels_raise_value_error(field, value, match):
    Y, w, S = np.arange(12.0).reshape(6, 2), np.ones(6), np.zeros((6, 2))
    {"Y": Y, "w": w, "S": S}[field].flat[3] = value
    with pytest.raises(ValueError, match=match):
        warp_cut_scan(Y, w, [0, 6], 6.0, 1.0, S, device="cpu")


def test_hold_cuda_memory_leaves_the_cpu_device_alone():
    wp = wp_cutscan.wp
    dev = wp.get_device("cpu")
    assert backend.hold_cuda_memory(dev) is dev
    assert "cpu" not in backend._HELD_DEVICES


def test_release_threshold_bytes():
    # warp turns a fraction into bytes but hands 0.0 to ctypes as a float, which it refuses:
    # the benchmarks' --mempool-hold 0 crashed so on the GPU host
    gib = 1 << 30
    assert backend.release_threshold_bytes(0, 80 * gib) == 0
    assert backend.release_threshold_bytes(0.0, 80 * gib) == 0
    assert backend.release_threshold_bytes(-1, 80 * gib) == 0
    assert backend.release_threshold_bytes(0.25, 80 * gib) == 20 * gib
    assert backend.release_threshold_bytes(1, 80 * gib) == 80 * gib
    assert backend.release_threshold_bytes(12345, 80 * gib) == 12345
    assert all(isinstance(backend.release_threshold_bytes(t, 80 * gib), int) for t in (0, 0.5, 7.0))
    with pytest.raises(ValueError, match="finite"):
        backend.release_threshold_bytes(float("nan"), 80 * gib)


@pytest.mark.gpu
@needs_cuda
def test_a_device_scan_keeps_freed_memory_mapped_unless_the_process_chose(monkeypatch):
    wp = wp_cutscan.wp
    dev = wp.get_device("cuda:0")
    if not wp.is_mempool_supported(dev):
        pytest.skip("no CUDA mempool on this device")
    before = wp.get_mempool_release_threshold(dev)
    try:
        wp.set_mempool_release_threshold(dev, 0)
        monkeypatch.setattr(backend, "_HELD_DEVICES", set())
        Y, w, off, _ = random_level(np.random.default_rng(1), 3, [50, 60])
        warp_cut_scan(Y, w, off, 200.0, 2.0, device="cuda")
        assert wp.get_mempool_release_threshold(dev) > 0
        wp.set_mempool_release_threshold(dev, 12345)  # the process's own choice stays
        monkeypatch.setattr(backend, "_HELD_DEVICES", set())
        warp_cut_scan(Y, w, off, 200.0, 2.0, device="cuda")
        assert wp.get_mempool_release_threshold(dev) == 12345
        monkeypatch.setattr(backend, "_HELD_DEVICES", set())
        backend.hold_cuda_memory(dev, 0)  # a benchmark's --mempool-hold 0: CUDA's default, and it stays
        warp_cut_scan(Y, w, off, 200.0, 2.0, device="cuda")
        assert wp.get_mempool_release_threshold(dev) == 0
    finally:
        wp.set_mempool_release_threshold(dev, before)


def test_resolve_device():
    assert backend.resolve_device("cpu") == "cpu"
    assert backend.resolve_device("auto") == ("cuda" if HAS_CUDA else "cpu")
    for bad in ("gpu", "CUDA", None, 0):
        with pytest.raises(ValueError):
            backend.resolve_device(bad)
    if not HAS_CUDA:
        with pytest.raises(ValueError, match="CUDA"):
            backend.resolve_device("cuda")


def test_core_imports_and_resolves_without_warp():
    # A real interpreter in which `import warp` fails: core must still import and pick the CPU.
    code = ("import sys; sys.modules['warp'] = None\n"
            "import classmap.core\n"
            "from classmap.core.backend import resolve_device, warp_available\n"
            "assert not warp_available() and resolve_device('auto') == 'cpu'\n"
            "try:\n    resolve_device('cuda')\nexcept ValueError as e:\n    print('ok', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok") and "not usable" in out.stdout


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("d", [1, 4, 9, 16])
def test_cuda_matches_numpy(d):
    rng = np.random.default_rng(200 + d)
    Y, w, off, S = random_level(rng, d, [0, 1, 2, 40, 5000, 0, 777, 20000, 3])
    ref = cut_scan(Y, w, off, float(w.sum()), 3.0, S)
    got = warp_cut_scan(Y, w, off, float(w.sum()), 3.0, S, device="cuda")
    assert_same_cuts(ref, got)


@pytest.mark.gpu
@needs_cuda
def test_cuda_single_large_collection_and_project():
    rng = np.random.default_rng(9)
    n, D = 300_000, 12
    X = rng.normal(size=(n, D)) * np.linspace(1, 30, D)
    X[::5, 0] = np.round(X[::5, 0])
    w = rng.integers(1, 3, size=n).astype(np.float64)
    off = np.array([0, n])
    mean = np.average(X, axis=0, weights=w)[None]
    lam, V = wp_cutscan.batched_eigh(np.cov(X.T, aweights=w)[None])
    Y = (X - mean) @ V[0]
    ref = cut_scan(Y, w, off, float(w.sum()), 20.0)
    assert_same_cuts(ref, warp_cut_scan(Y, w, off, float(w.sum()), 20.0, device="cuda"))
    got = wp_cutscan.warp_project_and_scan(X, w, off, mean, V, float(w.sum()), 20.0, device="cuda")
    np.testing.assert_allclose(got.cost, ref.cost, rtol=1e-9)


@pytest.mark.parametrize("keys", ["f32", "f64"])
@pytest.mark.parametrize("G", [4, 8])
def test_key_modes_and_group_sizes_agree_with_numpy(monkeypatch, keys, G):
    # Both sort paths (float32 keys with the float64 fix-up, float64 keys) and both compiled group sizes.
    monkeypatch.setattr(wp_cutscan, "KEYS", keys)
    monkeypatch.setattr(wp_cutscan, "GROUP_OVERRIDE", G)
    rng = np.random.default_rng(20 + G)
    for d, scatter in ((3, False), (13, True)):
        Y, w, off, S = random_level(rng, d, [0, 4, 300, 1, 77, 500], scatter=scatter)
        ref = cut_scan(Y, w, off, float(w.sum()), 2.0, S)
        assert_same_cuts(ref, warp_cut_scan(Y, w, off, float(w.sum()), 2.0, S, device="cpu"))
        one = cut_scan(Y[:500], w[:500], [0, 500], 500.0, 2.0)  # one collection: the single-segment path
        assert_same_cuts(one, warp_cut_scan(Y[:500], w[:500], [0, 500], 500.0, 2.0, device="cpu"))


@pytest.mark.parametrize("collections", [[3000], [1000, 1200, 800]])
def test_float32_ties_are_ordered_by_the_float64_value(monkeypatch, collections):
    # Projections that differ only below float32 resolution: the float32 sort ties them in runs
    # (of 1-40 rows, shuffled), which the fix-up must order exactly as numpy's lexsort does.
    monkeypatch.setattr(wp_cutscan, "ROWS_PER_BATCH", 3000)
    rng = np.random.default_rng(31)
    n = sum(collections)
    base = np.repeat(rng.normal(size=n // 20) * 5.0, 20)[:n]
    base = np.concatenate([base, rng.normal(size=n - len(base))])
    Y = np.stack([base + rng.integers(-40, 40, size=n) * 1e-12 * np.abs(base),
                  base[::-1] * (1 + rng.integers(0, 3, size=n) * 1e-13), rng.normal(size=n)], axis=1)
    Y = Y[rng.permutation(n)]
    assert np.mean(np.float32(Y[:, 0])[:, None] == np.float32(Y[:, 0])[None, :200]) > 0  # real float32 ties
    w = rng.uniform(0.5, 2.0, size=n)
    off = np.concatenate(([0], np.cumsum(collections)))
    before = wp_cutscan.F64_RESCANS
    ref = cut_scan(Y, w, off, float(w.sum()), 3.0)
    assert_same_cuts(ref, warp_cut_scan(Y, w, off, float(w.sum()), 3.0, device="cpu"))
    assert wp_cutscan.F64_RESCANS == before  # runs this short are fixed in place


def test_long_float32_tie_runs_fall_back_to_float64_keys(monkeypatch):
    # 1e60-scale projections are all +-inf in float32: one long shuffled run, beyond the fix-up.
    rng = np.random.default_rng(32)
    Y, w, off, _ = random_level(rng, 4, [400], ties=False, scatter=False)
    Y *= 1e60
    before = wp_cutscan.F64_RESCANS
    ref = cut_scan(Y, w, off, 400.0, 10.0)
    assert_same_cuts(ref, warp_cut_scan(Y, w, off, 400.0, 10.0, device="cpu"))
    assert wp_cutscan.F64_RESCANS == before + 1


@pytest.mark.gpu
@needs_cuda
@pytest.mark.parametrize("keys, G, cap", [("f32", None, None), ("f64", None, None), ("f32", 4, 128),
                                          ("f32", 8, 128)])
def test_cuda_key_modes_group_sizes_and_register_caps(monkeypatch, keys, G, cap):
    # Many groups (d = 40), a block-wide combine over chunks of many rows, and float32 ties on CUDA.
    monkeypatch.setattr(wp_cutscan, "KEYS", keys)
    monkeypatch.setattr(wp_cutscan, "GROUP_OVERRIDE", G)
    monkeypatch.setattr(wp_cutscan, "CUDA_MAX_REGISTERS", cap)
    rng = np.random.default_rng(40)
    n = 30_000
    base = np.repeat(rng.normal(size=n // 8) * 5.0, 8)
    Y = rng.normal(size=(n, 40)) * np.linspace(1, 20, 40)
    Y[:, 1] = base + rng.integers(-40, 40, size=n) * 1e-12 * np.abs(base)  # float32 ties, shuffled
    Y = Y[rng.permutation(n)]
    w = rng.integers(1, 3, size=n).astype(np.float64)
    for off in (np.array([0, n]), np.array([0, 100, 12_000, 12_007, n])):
        ref = cut_scan(Y, w, off, float(w.sum()), 5.0)
        assert_same_cuts(ref, warp_cut_scan(Y, w, off, float(w.sum()), 5.0, device="cuda"))


def test_moment_overflow_raises_value_error():
    # |y| <= 1e150 passes the per-value check, but weights of 1e13 make w·y² overflow float64.
    rng = np.random.default_rng(5)
    Y, w, off, _ = random_level(rng, 6, [300, 200], ties=False, scatter=False)
    Y[:, 2] *= 1e148
    w[::7] = 1e13
    with pytest.raises(ValueError, match="overflow"):
        warp_cut_scan(Y, w, off, float(w.sum()), 2.0, device="cpu")


@pytest.mark.parametrize("layout", [None, "diag", "full"])
def test_level_scan_from_device_resident_points(layout):
    """warp_level_scan: a level given as row indices into all the points (no host gather) projects
    as numpy does, scans as cut_scan does on those projections, and splits at y <= t."""
    from classmap.core.pcd import scatter_in_axes
    rng = np.random.default_rng(50 + len(layout or ""))
    N, D, K = 3000, 5, 4
    X = rng.normal(size=(N, D)) * rng.uniform(1.0, 30.0, size=D)
    w = rng.integers(1, 4, size=N).astype(np.float64)
    S = None
    if layout == "full":
        B = rng.normal(size=(N, D, D)) * 0.3
        S = np.einsum("nab,ncb->nac", B, B)
    elif layout == "diag":
        S = rng.uniform(0.0, 0.5, size=(N, D))
    sizes = [0, 700, 1, 40, 900, 0, 300]
    rows = rng.permutation(N)[: sum(sizes)]
    off = np.concatenate(([0], np.cumsum(sizes)))
    means, vecs = [], []
    for a, b in zip(off[:-1], off[1:]):
        pts = X[rows[a:b]] if b - a >= 2 else X[:5]
        means.append(pts.mean(axis=0))
        vecs.append(np.linalg.eigh(np.cov(pts.T) + np.eye(D))[1][:, ::-1][:, :K])
    means, vecs = np.array(means), np.array(vecs)
    wpm = wp_cutscan.wp
    on_device = [None if a is None else wpm.array(a, dtype=wpm.float64, device="cpu") for a in (X, w, S)]
    level = wp_cutscan.warp_level_scan(on_device[0], rows, off, means, vecs, on_device[1], 9000.0, 3.0,
                                       scatter=on_device[2], device="cpu")
    Y = level.projection()
    host = np.concatenate([(X[rows[a:b]] - means[s]) @ vecs[s] for s, (a, b) in enumerate(zip(off[:-1], off[1:]))])
    np.testing.assert_allclose(Y, host, rtol=1e-12, atol=1e-9)
    sd = None if S is None else np.concatenate([scatter_in_axes(S[rows[a:b]], vecs[s])
                                                for s, (a, b) in enumerate(zip(off[:-1], off[1:]))])
    ref = cut_scan(Y, w[rows], off, 9000.0, 3.0, sd)
    got = level.result
    fin = np.isfinite(ref.cost)
    np.testing.assert_array_equal(fin, np.isfinite(got.cost))
    np.testing.assert_allclose(got.cost[fin], ref.cost[fin], rtol=1e-9, atol=0)
    np.testing.assert_array_equal(got.threshold, ref.threshold)
    # the split: each collection at its best cut (none where it has no finite cut)
    axis = np.where(np.isfinite(got.cost).any(axis=1), np.argmin(got.cost, axis=1), -1)
    thr = got.threshold[np.arange(len(axis)), np.maximum(axis, 0)]
    low = level.low_side(axis, thr)
    expect = np.zeros(len(rows), dtype=bool)
    for s, (a, b) in enumerate(zip(off[:-1], off[1:])):
        if axis[s] >= 0:
            expect[a:b] = Y[a:b, axis[s]] <= thr[s]
    np.testing.assert_array_equal(low, expect)
    assert 0 < low.sum() < len(rows)
    for bad, message in (((axis[:-1], thr[:-1]), "one entry per collection"), ((axis + K + 1, thr), "axis entries"),
                         ((axis.astype(float), thr), "axis entries")):
        with pytest.raises(ValueError, match=message):
            level.low_side(*bad)
    with pytest.raises(ValueError, match="rows must index"):
        wp_cutscan.warp_level_scan(X, np.append(rows[:-1], N), off, means, vecs, w, 9000.0, 3.0, device="cpu")
    with pytest.raises(ValueError, match="scatter must be"):
        wp_cutscan.warp_level_scan(X, rows, off, means, vecs, w, 9000.0, 3.0, scatter=np.ones((N, K - 1)),
                                   device="cpu")


@pytest.mark.parametrize("layout", [None, "diag", "full"])
def test_level_split_gives_the_children_and_their_statistics(layout):
    """DeviceLevel.split: each collection's rows low side first (stable), and per child the weight,
    mean and covariance (with the points' own scatter) of pcd.weighted_stats, without a host gather."""
    from classmap.core.pcd import weighted_stats
    rng = np.random.default_rng(70 + len(layout or ""))
    N, D = 2500, 4
    X = rng.normal(size=(N, D)) * rng.uniform(1.0, 20.0, size=D) + 300.0
    w = rng.uniform(0.5, 3.0, size=N)
    S = None
    if layout == "full":
        B = rng.normal(size=(N, D, D)) * 0.3
        S = np.einsum("nab,ncb->nac", B, B)
    elif layout == "diag":
        S = rng.uniform(0.0, 0.5, size=(N, D))
    sizes = [600, 0, 1, 900, 300]
    rows = rng.permutation(N)[: sum(sizes)]
    off = np.concatenate(([0], np.cumsum(sizes)))
    means = np.array([X[rows[a:b]].mean(axis=0) if b > a else X[0] for a, b in zip(off[:-1], off[1:])])
    vecs = np.array([np.linalg.eigh(np.cov(X[rows[a:b]].T) if b - a > 1 else np.eye(D))[1][:, ::-1]
                     for a, b in zip(off[:-1], off[1:])])
    level = wp_cutscan.warp_level_scan(X, rows, off, means, vecs, w, 4000.0, 3.0, scatter=S, device="cpu")
    res = level.result
    axis = np.where(np.isfinite(res.cost).any(axis=1), np.argmin(res.cost, axis=1), -1)
    axis[4] = -1  # a collection left whole: everything on its high side
    thr = res.threshold[np.arange(len(axis)), np.maximum(axis, 0)]
    low = level.low_side(axis, thr)
    new_rows, n_low, weight, mean, cov = level.split(axis, thr)
    assert new_rows.dtype == np.int32  # as the next level sends them up: no conversion either way
    assert n_low[4] == 0 and n_low[1] == 0
    for s, (a, b) in enumerate(zip(off[:-1], off[1:])):
        seg = rows[a:b]
        kids = (seg[low[a:b]], seg[~low[a:b]])
        np.testing.assert_array_equal(new_rows[a:b], np.concatenate(kids))
        assert n_low[s] == len(kids[0])
        for side, kid in enumerate(kids):
            g = 2 * s + side
            if len(kid) == 0:
                assert weight[g] == 0 and not mean[g].any() and not cov[g].any()
                continue
            W, mu, C = weighted_stats(X[kid], w[kid], None if S is None else S[kid])
            assert weight[g] == pytest.approx(W, rel=1e-12)
            np.testing.assert_allclose(mean[g], mu, rtol=1e-12, atol=0)
            np.testing.assert_allclose(cov[g], C, rtol=1e-9, atol=1e-9 * np.abs(C).max())


def test_segment_stats_takes_rows_already_on_the_device():
    """The rows a level's split leaves on the device give the very sums of the same rows from the host."""
    import warp as wp

    rng = np.random.default_rng(81)
    N, D = 3000, 5
    X = rng.normal(size=(N, D)) * 4.0 + 50.0
    w = rng.uniform(0.5, 2.0, size=N)
    rows = rng.permutation(N)[:2200].astype(np.int32)
    sizes = np.array([700, 0, 1, 1499])
    dev = wp.get_device("cpu")
    Xd = wp.array(X, dtype=wp.float64, device=dev)
    wd = wp.array(w, dtype=wp.float64, device=dev)
    host = wp_cutscan.segment_stats(Xd, wd, None, rows, sizes, dev)
    on_device = wp_cutscan.segment_stats(Xd, wd, None, wp.array(rows, dtype=wp.int32, device=dev), sizes, dev)
    for a, b in zip(host, on_device):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="int32"):
        wp_cutscan.segment_stats(Xd, wd, None, wp.array(rows.astype(np.int64), dtype=wp.int64, device=dev), sizes, dev)
