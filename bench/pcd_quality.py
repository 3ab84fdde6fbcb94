"""PCD against the clustering methods people use, on the 31 benchmark data sets.

Runs, in the same process and on the same data: PCD (defaults), scikit-learn
HDBSCAN (defaults, and with noise points given to their nearest cluster),
HDBSCAN(min_cluster_size=10) with noise to nearest (the best peer, tuned on these
data), GaussianMixture with k chosen by BIC among 1..2·k_true, and KMeans given
the true k (a ceiling for centroid methods, not a peer). Scores ARI and NMI on
labels0 with noise (label 0) left out; prints per-data-set rows and per-group
means, PCD's sensitivity to ε (×0.1, ×10), its fit time against HDBSCAN, and how
its time grows with n (d = 8). Appends the tables to bench/RESULTS.md and draws
bench/pcd_quality.png.

    python -m classmap.bench.pcd_quality [--data ../shared/data/clustering] [--no-scaling]
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np


def find_data_dir(explicit: str | None) -> Path:
    candidates = [explicit] if explicit else []
    here = Path(__file__).resolve()
    candidates += [os.environ.get("CLASSMAP_CLUSTERING_DATA"), here.parents[1] / "../shared/data/clustering",
                   Path.cwd() / "../shared/data/clustering", "/work/shared/data/clustering"]
    for c in candidates:
        if c and (Path(c) / "README.md").exists():
            return Path(c).resolve()
    raise SystemExit("cannot find the clustering data (pass --data DIR or set CLASSMAP_CLUSTERING_DATA)")


def read_catalogue(data: Path):
    """(name, group, preprocessing) of each data set, from the data README's table."""
    rows, col = [], None
    for line in (data / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.split("|")]
        if line.startswith("| dataset |"):
            # columns by their header: a fixed index once read the licence column as preproc
            col = {c: i for i, c in enumerate(cells)}
        elif line.startswith("| `") and "/" in line and col is not None:
            rows.append((cells[col["dataset"]].strip("`"), cells[col["group"]], cells[col["preproc"]]))
    if not rows or {p for _, _, p in rows} - {"raw", "z-score"}:
        raise SystemExit(f"cannot read the data set table of {data / 'README.md'}")
    return rows


def load(data: Path, name: str, preproc: str):
    X = np.loadtxt(data / f"{name}.data.gz", ndmin=2)
    y = np.loadtxt(data / f"{name}.labels0.gz").astype(int)
    if preproc == "z-score":
        X = (X - X.mean(0)) / X.std(0)
    return X, y


def noise_to_nearest(X, labels):
    labels = labels.copy()
    noise = labels < 0
    if noise.all() or not noise.any():
        return np.where(noise, 0, labels)
    from scipy.spatial import cKDTree
    _, j = cKDTree(X[~noise]).query(X[noise])
    labels[noise] = labels[~noise][j]
    return labels


def methods(k_true: int):
    from sklearn.cluster import HDBSCAN, KMeans
    from sklearn.mixture import GaussianMixture

    from classmap.core import PCD

    def hdb(mcs, nn):
        def f(X):
            lab = HDBSCAN(min_cluster_size=mcs, copy=True).fit_predict(X)
            return noise_to_nearest(X, lab) if nn else np.where(lab < 0, lab.max() + 1, lab)
        return f

    def gmm(X):
        best, lab = np.inf, None
        for k in range(1, 2 * k_true + 1):
            if k > len(X):
                break
            g = GaussianMixture(k, covariance_type="full", random_state=0).fit(X)
            b = g.bic(X)
            if b < best:
                best, lab = b, g.predict(X)
        return lab

    return {
        "pcd": lambda X: PCD().fit(X).labels_,
        "hdbscan": hdb(5, False),
        "hdbscan_nn": hdb(5, True),
        "hdbscan10_nn": hdb(10, True),
        "gmm_bic": gmm,
        "kmeans_true_k": lambda X: KMeans(k_true, n_init=10, random_state=0).fit_predict(X),
    }


def machine() -> str:
    cpu = platform.processor() or ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="folder of the clustering data sets")
    ap.add_argument("--no-scaling", action="store_true", help="skip the n = 10k..1M timing")
    ap.add_argument("--max-scaling-n", type=int, default=1_000_000)
    ap.add_argument("--results", default=str(Path(__file__).with_name("RESULTS.md")))
    ap.add_argument("--plot", default=str(Path(__file__).with_name("pcd_quality.png")))
    ap.add_argument("--subsamples", type=int, default=2,
                    help="PCD is also scored on this many 97%% subsamples of each data set (mean row)")
    args = ap.parse_args(argv)
    from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score

    from classmap.core import PCD

    data = find_data_dir(args.data)
    catalogue = read_catalogue(data)
    names = ["pcd", "hdbscan", "hdbscan_nn", "hdbscan10_nn", "gmm_bic", "kmeans_true_k"]
    scores = {}  # (dataset, method) -> (ari, nmi, seconds)
    eps_scores = {}  # (dataset, scale) -> ari
    sub_scores = {}  # dataset -> PCD's mean ari over the full data and its subsamples
    print(f"{'data set':22s} {'group':9s} " + " ".join(f"{m:>13s}" for m in names) + "   (ARI)", flush=True)
    for i, (name, group, pre) in enumerate(catalogue):
        X, y = load(data, name, pre)
        keep = y > 0
        k_true = len(np.unique(y[keep]))
        for m, f in methods(k_true).items():
            t0 = time.perf_counter()
            lab = f(X)
            dt = time.perf_counter() - t0
            scores[(name, m)] = (adjusted_rand_score(y[keep], lab[keep]),
                                 normalized_mutual_info_score(y[keep], lab[keep]), dt)
        base = PCD().fit(X)
        for scale in (0.1, 10.0):
            lab = PCD(epsilon=base.epsilon_ * scale).fit(X).labels_
            eps_scores[(name, scale)] = adjusted_rand_score(y[keep], lab[keep])
        # One draw of the data is a noisy score where clusters overlap (sipu/s4
        # ranged 0.05-0.43 over 97% subsamples): PCD also on a few subsamples.
        draws = [scores[(name, "pcd")][0]]
        for j in range(1, args.subsamples + 1):
            sub = np.sort(np.random.default_rng(j).choice(len(X), int(0.97 * len(X)), replace=False))
            ks = keep[sub]
            lab = PCD().fit(X[sub]).labels_
            draws.append(adjusted_rand_score(y[sub][ks], lab[ks]))
        sub_scores[name] = float(np.mean(draws))
        print(f"{name:22s} {group:9s} " + " ".join(f"{scores[(name, m)][0]:13.3f}" for m in names)
              + f"   [{i + 1}/{len(catalogue)}]", flush=True)

    groups = ["nonconvex", "blobs", "highdim"]
    by_group = {g: [n for n, gg, _ in catalogue if gg == g] for g in groups}

    def mean(metric, m, g):
        return float(np.mean([scores[(n, m)][metric] for n in by_group[g]]))

    lines = []
    lines.append(f"### PCD quality, {time.strftime('%Y-%m-%d')}, {machine()}")
    lines.append("")
    command = " ".join(["python -m classmap.bench.pcd_quality"] + list(sys.argv[1:] if argv is None else argv))
    lines.append(f"Command: `{command}`. Mean ARI (NMI) per group, labels0, noise left out.")
    lines.append("")
    lines.append("| method | " + " | ".join(f"{g} ({len(by_group[g])})" for g in groups) + " | fit s (sum) |")
    lines.append("|---|" + "---|" * (len(groups) + 1))
    for m in names:
        total_t = sum(scores[(n, m)][2] for n, _, _ in catalogue)
        lines.append(f"| {m} | " + " | ".join(f"{mean(0, m, g):.3f} ({mean(1, m, g):.3f})" for g in groups)
                     + f" | {total_t:.1f} |")
    for scale in (0.1, 10.0):
        vals = [float(np.mean([eps_scores[(n, scale)] for n in by_group[g]])) for g in groups]
        lines.append(f"| pcd, ε × {scale:g} | " + " | ".join(
            f"{v:.3f} (Δ {v - mean(0, 'pcd', g):+.3f})" for v, g in zip(vals, groups)) + " | |")
    vals = [float(np.mean([sub_scores[n] for n in by_group[g]])) for g in groups]
    lines.append(f"| pcd, mean of full + {args.subsamples} subsamples (97%) | "
                 + " | ".join(f"{v:.3f}" for v in vals) + " | |")
    lines.append("")
    lines.append("Targets (issue 2): above the best peer in every group: non-convex > 0.806, blobs > 0.850, "
                 "high-dim > 0.588; ε × 0.1 / × 10 moves each group's mean by ≤ 0.05.")
    lines.append("")
    lines.append("<details><summary>per data set (ARI)</summary>")
    lines.append("")
    lines.append("| data set | group | " + " | ".join(names) + " | pcd, mean of draws |")
    lines.append("|---|---|" + "---|" * (len(names) + 1))
    for n, g, _ in catalogue:
        lines.append(f"| {n} | {g} | " + " | ".join(f"{scores[(n, m)][0]:.3f}" for m in names)
                     + f" | {sub_scores[n]:.3f} |")
    lines.append("")
    lines.append("</details>")
    lines.append("")

    # The source paper's example: two interlocking C shapes.
    from classmap.core.datasets import make_yinyang
    yy = [adjusted_rand_score(*(lambda X, y: (y, PCD().fit(X).labels_))(*make_yinyang(1500, random_state=s)))
          for s in range(10)]
    lines.append(f"Yin-yang (1,500 points, 10 seeds): mean ARI {np.mean(yy):.3f}, min {np.min(yy):.3f}, "
                 f"max {np.max(yy):.3f} (target ≥ 0.95).")
    lines.append("")

    if not args.no_scaling:
        from sklearn.cluster import HDBSCAN
        from classmap.core.datasets import make_blobs
        lines.append("PCD fit time against n (Gaussian blobs, 8 centres, d = 8), HDBSCAN in the same run "
                     "where it finishes in 60 s:")
        lines.append("")
        lines.append("| n | PCD s | PCD s / (n log n) ×1e6 | HDBSCAN s |")
        lines.append("|---|---|---|---|")
        hdb_ok = True
        n = 10_000
        while n <= args.max_scaling_n:
            X, _ = make_blobs(n, centers=8, n_features=8, cluster_std=1.0, random_state=0)
            t0 = time.perf_counter()
            PCD().fit(X)
            tp = time.perf_counter() - t0
            th = "-"
            if hdb_ok:
                t0 = time.perf_counter()
                HDBSCAN(copy=True).fit(X)
                th_v = time.perf_counter() - t0
                th = f"{th_v:.2f}"
                hdb_ok = th_v < 20  # the next size, ~10x, would pass 60 s
            lines.append(f"| {n:,} | {tp:.2f} | {tp / (n * np.log(n)) * 1e6:.3f} | {th} |")
            print(lines[-1], flush=True)
            n *= 10
        lines.append("")

    text = "\n".join(lines)
    print(text)
    with open(args.results, "a") as fh:
        fh.write("\n" + text + "\n")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(8, 4))
        width = 0.8 / len(names)
        for j, m in enumerate(names):
            ax.bar(np.arange(len(groups)) + j * width, [mean(0, m, g) for g in groups], width, label=m)
        ax.set_xticks(np.arange(len(groups)) + 0.4 - width / 2, groups)
        ax.set_ylabel("mean ARI")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=8, ncol=3)
        ax.set_title("PCD against peers, same run")
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
    except Exception as exc:  # the table is the result; the plot is a convenience
        print(f"(no plot: {exc})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
