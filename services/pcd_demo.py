"""`classmap pcd`: decompose a data file with PCD, print the collections, write
labels, and draw the decomposition steps (CHOP cuts, pieces, MERGE) as PNG."""
from __future__ import annotations

import argparse
import gzip
import sys
import time
from pathlib import Path

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("file", nargs="?", help="data file, one point per row (.txt, .csv, .gz, .npy)")
    src.add_argument("--demo", choices=["yinyang"], help="decompose a generated example instead of a file")
    p.add_argument("--plot", metavar="PNG", help="draw the decomposition steps into this PNG file")
    p.add_argument("--labels", metavar="PATH",
                   help="where to write one label per row (default: <input name>.labels.txt here)")
    p.add_argument("--epsilon", type=float, default=None,
                   help="resolution of every dimension (default: derived from the data)")
    p.add_argument("--n-samples", type=int, default=1500, help="points of the --demo data set")
    p.add_argument("--seed", type=int, default=0, help="seed of the --demo data set")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")


def load_points(path: str | Path) -> np.ndarray:
    """Read a numeric matrix, one point per row; raise ValueError with the reason."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"no such file: {path}")
    if path.is_dir():
        raise ValueError(f"{path} is a directory, not a data file")
    name = path.name.lower()
    try:
        if name.endswith(".npy"):
            X = np.load(path, allow_pickle=False)
        else:
            opener = gzip.open if name.endswith(".gz") else open
            with opener(path, "rt") as fh:
                lines = [ln for ln in fh.read().splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
            if not lines:
                raise ValueError(f"{path} holds no data rows")
            delimiter = "," if ("," in lines[0] or ".csv" in name) else None
            try:
                [float(v) for v in lines[0].replace(",", " ").split()]
            except ValueError:
                lines = lines[1:]  # a header row
            X = np.loadtxt(lines, delimiter=delimiter, ndmin=2)
    except (OSError, EOFError) as exc:
        raise ValueError(f"cannot read {path}: {exc}") from None
    except ValueError as exc:
        raise ValueError(f"{path} is not a numeric matrix: {exc}") from None
    X = np.asarray(X, dtype=np.float64)
    if X.ndim == 1:
        X = X[:, None]
    return X


class ProgressPrinter:
    """Prints PCD's stages to stderr, at most a few lines a second."""

    def __init__(self, stream=sys.stderr):
        self.stream, self.t0, self.last = stream, time.monotonic(), 0.0

    def __call__(self, stage, done, total):
        now = time.monotonic()
        if now - self.last < 0.25 and done not in (0, total):
            return
        self.last = now
        of = f"/{total}" if total else ""
        print(f"[{now - self.t0:6.2f}s] {stage} {done}{of}", file=self.stream, flush=True)


def run(args) -> int:
    from classmap.core import PCD

    try:
        if args.demo:
            from classmap.core.datasets import make_yinyang
            X, truth = make_yinyang(args.n_samples, random_state=args.seed)
            stem = Path("yinyang")
        else:
            X, truth = load_points(args.file), None
            stem = Path(Path(args.file).name.split(".")[0])
        model = PCD(epsilon=args.epsilon, progress=None if args.quiet else ProgressPrinter())
        t0 = time.perf_counter()
        model.fit(X)
        seconds = time.perf_counter() - t0
    except ValueError as exc:
        print(f"classmap pcd: error: {exc}", file=sys.stderr)
        return 2
    n, d = X.shape
    print(f"{n} points, {d} dimensions, epsilon = {np.array2string(model.epsilon_, precision=4)}")
    print(f"{model.n_pieces_} pieces in {model.n_clusters_} collections, fitted in {seconds:.2f} s")
    print(f"description length: {model.description_length_:.1f} bits "
          f"(one Gaussian for all: {model.null_description_length_:.1f} bits)")
    print(f"{'collection':>10} {'points':>8} {'pieces':>6} {'DL bits':>12} {'bits/point':>10}")
    for c in range(model.n_clusters_):
        members = model.labels_ == c
        k = int((model.piece_collection_ == c).sum())
        dl = model.collection_description_lengths_[c]
        print(f"{c:>10} {int(members.sum()):>8} {k:>6} {dl:>12.1f} {dl / max(members.sum(), 1):>10.2f}")
    if truth is not None:
        print(f"adjusted Rand index against the generator's labels: {adjusted_rand(truth, model.labels_):.3f}")
    labels_path = Path(args.labels) if args.labels else Path(f"{stem}.labels.txt")
    try:
        np.savetxt(labels_path, model.labels_, fmt="%d")
    except OSError as exc:
        print(f"classmap pcd: error: cannot write labels to {labels_path}: {exc}", file=sys.stderr)
        return 2
    print(f"labels written to {labels_path}")
    if args.plot:
        from .pcd_plot import plot_decomposition
        try:
            plot_decomposition(X, model, args.plot)
        except OSError as exc:
            print(f"classmap pcd: error: cannot write {args.plot}: {exc}", file=sys.stderr)
            return 2
        print(f"decomposition steps drawn in {args.plot}")
    return 0


def adjusted_rand(a, b) -> float:
    """Adjusted Rand index (Hubert and Arabie), without scikit-learn."""
    a = np.unique(a, return_inverse=True)[1]
    b = np.unique(b, return_inverse=True)[1]
    table = np.zeros((a.max() + 1, b.max() + 1))
    np.add.at(table, (a, b), 1)
    comb = lambda x: x * (x - 1) / 2.0  # noqa: E731
    index = comb(table).sum()
    rows, cols = comb(table.sum(1)).sum(), comb(table.sum(0)).sum()
    expected = rows * cols / comb(len(a)) if len(a) > 1 else 0.0
    top = 0.5 * (rows + cols) - expected
    return float((index - expected) / top) if top else 1.0
