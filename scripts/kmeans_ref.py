#!/usr/bin/env python3
"""scikit-learn KMeans as the outside reference for lcdrive's k-means (src/codebook/kmeans.rs).

Two uses:

1. Benchmark (BENCHMARKS.md, run by `cargo bench --bench codebook`): fit time and inertia on the
   Δ-poses lcdrive clusters. The points come from `lcdrive codebook fit --export-points FILE.npy`
   (already yaw-scaled, float64 [n, 3]); k-means++ init, one init, Lloyd, tol 0 and the given
   iteration budget, `--threads` OpenMP/BLAS threads.

     python3 scripts/kmeans_ref.py --points points.npy --k 1024 --iters 50 --threads 2

2. Golden fixture (`--fixture tests/fixtures/kmeans_sklearn.json`, committed; read by the
   `matches_scikit_learn_lloyd` test): fixed data and fixed initial centres, and the centres,
   inertia and iteration count scikit-learn's Lloyd reaches from them. Cases: run to convergence,
   stopped by a 3-iteration budget, and one initial centre far from every point (so scikit-learn
   relocates an empty cluster to the point farthest from its centre).

     pip install scikit-learn threadpoolctl numpy
     python3 scripts/kmeans_ref.py --fixture tests/fixtures/kmeans_sklearn.json
"""
import argparse
import json
import time

import numpy as np
import sklearn
from sklearn.cluster import KMeans
from threadpoolctl import threadpool_limits


def fixture(path):
    rng = np.random.default_rng(20261214)
    # Five overlapping anisotropic blobs, so Lloyd needs several iterations to settle.
    means = np.array([[0, 0, 0], [2, 0, 0.5], [0, 2.5, -0.5], [3, 3, 0], [1, 1, 2]], float)
    scales = np.array([[1.0, 0.3, 0.2], [0.4, 1.2, 0.3], [0.8, 0.8, 0.8], [0.3, 0.3, 1.0], [1.0, 1.0, 0.2]])
    x = np.concatenate([m + s * rng.standard_normal((120, 3)) for m, s in zip(means, scales)])
    # Six decimals: the JSON text is then exactly the double (no float parsing ambiguity in Rust).
    x = np.round(x, 6)
    k = 12
    init = x[rng.choice(len(x), k, replace=False)].copy()
    far = init.copy()
    far[5] = [50.0, 50.0, 50.0]
    cases = []
    for name, c0, iters in [("converged", init, 300), ("budget_3", init, 3), ("empty_cluster", far, 300)]:
        km = KMeans(n_clusters=k, init=c0, n_init=1, max_iter=iters, tol=0.0, algorithm="lloyd").fit(x)
        cases.append({"name": name, "max_iters": iters, "init": c0.tolist(),
                      "centres": km.cluster_centers_.tolist(), "inertia": float(km.inertia_),
                      "iterations": int(km.n_iter_)})
    out = {"generator": "scripts/kmeans_ref.py --fixture", "sklearn": sklearn.__version__,
           "numpy": np.__version__, "k": k, "points": x.tolist(), "cases": cases}
    with open(path, "w") as f:
        json.dump(out, f, separators=(",", ":"))
        f.write("\n")
    for c in cases:
        print(f"{c['name']}: {c['iterations']} iterations, inertia {c['inertia']:.9f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points")
    ap.add_argument("--fixture", help="write the golden fixture here instead of benchmarking")
    ap.add_argument("--k", type=int, default=1024)
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.fixture:
        return fixture(args.fixture)
    if not args.points:
        ap.error("--points or --fixture is required")
    x = np.load(args.points)
    with threadpool_limits(limits=args.threads):
        t, c = time.perf_counter(), time.process_time()
        km = KMeans(n_clusters=args.k, init="k-means++", n_init=1, max_iter=args.iters, tol=0.0,
                    algorithm="lloyd", random_state=args.seed).fit(x)
        secs, cpu = time.perf_counter() - t, time.process_time() - c
    counts = np.bincount(km.labels_, minlength=args.k)
    print(json.dumps({"points": len(x), "k": args.k, "seconds": secs, "cpu_seconds": cpu, "inertia": float(km.inertia_),
                      "iterations": int(km.n_iter_), "dead_codes": int((counts == 0).sum()),
                      "threads": args.threads, "sklearn": sklearn.__version__,
                      "centres": km.cluster_centers_.tolist()}))


if __name__ == "__main__":
    main()
