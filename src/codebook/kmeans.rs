//! k-means over 3-D points: greedy k-means++ seeding (scikit-learn's variant) and Lloyd
//! iterations in parallel over fixed-size chunks.
//!
//! Determinism: every parallel step works on fixed chunks of `CHUNK` points and the per-chunk
//! partial results are reduced sequentially in chunk order, so the result depends on the seed
//! and the data only — never on the number of threads or on scheduling.
use rand::Rng as _;
use rayon::prelude::*;

use crate::rng::Rng;

/// Points per parallel work item (fixed, so floating-point sums do not depend on thread count).
const CHUNK: usize = 4096;

pub type Point = [f64; 3];

#[derive(Debug, Clone)]
pub struct KMeansParams {
    pub k: usize,
    pub max_iters: usize,
    /// Relative tolerance on the summed squared centre shift (scikit-learn's `tol`).
    pub tol: f64,
    /// Centres that are part of the solution from the start and never move (the zero code).
    pub fixed: Vec<Point>,
}

#[derive(Debug, Clone)]
pub struct KMeansResult {
    /// `k` centres; the fixed ones first, in the order given.
    pub centres: Vec<Point>,
    /// Nearest centre of every point under the final centres.
    pub labels: Vec<u32>,
    /// Points per centre under the final centres (0 = dead code).
    pub counts: Vec<usize>,
    /// Sum of squared distances of the points to their nearest centre.
    pub inertia: f64,
    /// Lloyd iterations run.
    pub iterations: usize,
    /// Whether it stopped by the tolerance or by an unchanged assignment (not by the budget).
    pub converged: bool,
}

/// Centres in structure-of-arrays layout so the distance loop vectorises.
struct Soa {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
}

impl Soa {
    fn new(c: &[Point]) -> Self {
        Soa {
            x: c.iter().map(|p| p[0]).collect(),
            y: c.iter().map(|p| p[1]).collect(),
            z: c.iter().map(|p| p[2]).collect(),
        }
    }

    /// Index (lowest on ties) and squared distance of the centre nearest to `p`.
    fn nearest(&self, p: &Point, buf: &mut Vec<f64>) -> (usize, f64) {
        buf.clear();
        buf.extend(self.x.iter().zip(&self.y).zip(&self.z).map(|((&x, &y), &z)| {
            let (dx, dy, dz) = (x - p[0], y - p[1], z - p[2]);
            dx * dx + dy * dy + dz * dz
        }));
        // Lane-wise minimum (vectorises), then the first index holding it.
        let mut lanes = [f64::INFINITY; 8];
        let chunks = buf.chunks_exact(8);
        let rem = chunks.remainder();
        for ch in chunks {
            for l in 0..8 {
                lanes[l] = if ch[l] < lanes[l] { ch[l] } else { lanes[l] };
            }
        }
        let best = lanes.iter().chain(rem).fold(f64::INFINITY, |a, &b| if b < a { b } else { a });
        let idx = buf.iter().position(|&v| v == best).unwrap_or(0);
        (idx, best)
    }
}

fn d2(a: &Point, b: &Point) -> f64 {
    let (dx, dy, dz) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    dx * dx + dy * dy + dz * dz
}

/// Greedy k-means++ (Arthur & Vassilvitskii with `2 + ln k` local trials per centre, as
/// scikit-learn does), starting from the fixed centres.
fn kmeans_pp(points: &[Point], p: &KMeansParams, rng: &mut Rng) -> Vec<Point> {
    let n = points.len();
    let mut centres: Vec<Point> = p.fixed.clone();
    let mut closest: Vec<f64> = if centres.is_empty() {
        let first = points[rng.random_range(0..n)];
        centres.push(first);
        points.par_iter().map(|q| d2(q, &first)).collect()
    } else {
        let soa = Soa::new(&centres);
        points.par_iter().map_init(Vec::new, |buf, q| soa.nearest(q, buf).1).collect()
    };
    let trials = 2 + (p.k as f64).ln() as usize;
    while centres.len() < p.k {
        let chunk_sums: Vec<f64> = closest.par_chunks(CHUNK).map(|c| c.iter().sum()).collect();
        let pot: f64 = chunk_sums.iter().sum();
        // Sample candidates with probability ∝ D²: find the chunk, then the point inside it.
        let cands: Vec<usize> = (0..trials)
            .map(|_| {
                let r = rng.random::<f64>() * pot;
                let mut acc = 0.0;
                for (ci, s) in chunk_sums.iter().enumerate() {
                    if acc + s > r {
                        let base = ci * CHUNK;
                        for (j, d) in closest[base..(base + CHUNK).min(n)].iter().enumerate() {
                            acc += d;
                            if acc > r {
                                return base + j;
                            }
                        }
                        return (base + CHUNK).min(n) - 1;
                    }
                    acc += s;
                }
                n - 1
            })
            .collect();
        // The potential each candidate would leave, in one pass over the points.
        let cand_pts: Vec<Point> = cands.iter().map(|&i| points[i]).collect();
        let parts: Vec<Vec<f64>> = points
            .par_chunks(CHUNK)
            .zip(closest.par_chunks(CHUNK))
            .map(|(pts, cl)| {
                let mut s = vec![0.0; cand_pts.len()];
                for (q, &c) in pts.iter().zip(cl) {
                    for (acc, cp) in s.iter_mut().zip(&cand_pts) {
                        *acc += d2(q, cp).min(c);
                    }
                }
                s
            })
            .collect();
        let pots: Vec<f64> = (0..cand_pts.len()).map(|t| parts.iter().map(|s| s[t]).sum::<f64>()).collect();
        let best = (0..pots.len()).fold(0, |b, t| if pots[t] < pots[b] { t } else { b });
        let c = cand_pts[best];
        centres.push(c);
        closest.par_iter_mut().zip(points.par_iter()).for_each(|(cl, q)| *cl = cl.min(d2(q, &c)));
    }
    centres
}

/// One assignment pass: labels, squared distances, per-centre sums and counts, changed labels.
struct Assign {
    sums: Vec<Point>,
    counts: Vec<usize>,
    inertia: f64,
    changed: usize,
}

fn assign(points: &[Point], centres: &[Point], labels: &mut [u32], dist: &mut [f64]) -> Assign {
    let soa = Soa::new(centres);
    let k = centres.len();
    let parts: Vec<Assign> = points
        .par_chunks(CHUNK)
        .zip(labels.par_chunks_mut(CHUNK))
        .zip(dist.par_chunks_mut(CHUNK))
        .map(|((pts, labs), ds)| {
            let mut a = Assign { sums: vec![[0.0; 3]; k], counts: vec![0; k], inertia: 0.0, changed: 0 };
            let mut buf = Vec::with_capacity(k);
            for ((q, l), d) in pts.iter().zip(labs.iter_mut()).zip(ds.iter_mut()) {
                let (j, dd) = soa.nearest(q, &mut buf);
                if *l != j as u32 {
                    a.changed += 1;
                    *l = j as u32;
                }
                *d = dd;
                a.inertia += dd;
                a.counts[j] += 1;
                for (s, v) in a.sums[j].iter_mut().zip(q) {
                    *s += v;
                }
            }
            a
        })
        .collect();
    let mut total = Assign { sums: vec![[0.0; 3]; k], counts: vec![0; k], inertia: 0.0, changed: 0 };
    for a in parts {
        total.inertia += a.inertia;
        total.changed += a.changed;
        for j in 0..k {
            total.counts[j] += a.counts[j];
            for d in 0..3 {
                total.sums[j][d] += a.sums[j][d];
            }
        }
    }
    total
}

/// Fit k-means: k-means++ seeding, then [`lloyd`]. `points` must be non-empty and finite.
pub fn fit(points: &[Point], p: &KMeansParams, rng: &mut Rng) -> KMeansResult {
    assert!(!points.is_empty() && p.k > p.fixed.len(), "k-means needs points and k > fixed centres");
    let init = kmeans_pp(points, p, rng);
    lloyd(points, p, init)
}

/// Lloyd iterations from the given `p.k` initial centres (the first `p.fixed.len()` stay put),
/// step for step as scikit-learn's `KMeans(algorithm="lloyd")` runs them.
pub fn lloyd(points: &[Point], p: &KMeansParams, init: Vec<Point>) -> KMeansResult {
    assert!(!points.is_empty() && init.len() == p.k, "Lloyd needs points and k initial centres");
    let n = points.len();
    let nf = p.fixed.len();
    // scikit-learn's tolerance: relative to the mean per-axis variance of the data.
    let mean: Vec<f64> = (0..3).map(|d| points.iter().map(|q| q[d]).sum::<f64>() / n as f64).collect();
    let var: f64 =
        (0..3).map(|d| points.iter().map(|q| (q[d] - mean[d]).powi(2)).sum::<f64>() / n as f64).sum::<f64>()
            / 3.0;
    let tol = p.tol * var;

    let mut centres = init;
    let mut labels = vec![u32::MAX; n];
    let mut dist = vec![0.0; n];
    let mut iterations = 0;
    let mut converged = false;
    while iterations < p.max_iters {
        iterations += 1;
        let mut a = assign(points, &centres, &mut labels, &mut dist);
        if iterations > 1 && a.changed == 0 {
            converged = true;
            break;
        }
        // Empty clusters take the points farthest from their centres (as scikit-learn does).
        let empty: Vec<usize> = (nf..p.k).filter(|&j| a.counts[j] == 0).collect();
        if !empty.is_empty() {
            let mut order: Vec<usize> = (0..n).collect();
            let far = |a: &usize, b: &usize| dist[*b].total_cmp(&dist[*a]).then(a.cmp(b));
            let m = empty.len().min(n);
            if m < n {
                order.select_nth_unstable_by(m, far);
            }
            order.truncate(m);
            order.sort_by(far);
            for (&j, &i) in empty.iter().zip(&order) {
                let old = labels[i] as usize;
                if a.counts[old] > 1 {
                    a.counts[old] -= 1;
                    for d in 0..3 {
                        a.sums[old][d] -= points[i][d];
                    }
                    a.counts[j] = 1;
                    a.sums[j] = points[i];
                }
            }
        }
        let mut shift = 0.0;
        for j in nf..p.k {
            if a.counts[j] > 0 {
                let c = a.sums[j].map(|s| s / a.counts[j] as f64);
                shift += d2(&c, &centres[j]);
                centres[j] = c;
            }
        }
        if shift <= tol {
            converged = true;
            break;
        }
    }
    // Final assignment so the labels and inertia match the returned centres.
    let a = assign(points, &centres, &mut labels, &mut dist);
    KMeansResult { centres, labels, counts: a.counts, inertia: a.inertia, iterations, converged }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::rng_for;

    fn blobs(seed: u64) -> (Vec<Point>, Vec<Point>) {
        let mut r = rng_for(seed, "blobs", 0);
        let truth: Vec<Point> =
            (0..5).map(|i| [i as f64 * 10.0, (i % 2) as f64 * 7.0, -(i as f64)]).collect();
        let pts = (0..5000)
            .map(|i| {
                let c = truth[i % 5];
                [
                    c[0] + r.random::<f64>() - 0.5,
                    c[1] + r.random::<f64>() - 0.5,
                    c[2] + r.random::<f64>() - 0.5,
                ]
            })
            .collect();
        (pts, truth)
    }

    #[test]
    fn recovers_separated_blobs_and_keeps_fixed_centre() {
        let (pts, truth) = blobs(1);
        let p = KMeansParams { k: 6, max_iters: 50, tol: 0.0, fixed: vec![[100.0, 100.0, 100.0]] };
        let r = fit(&pts, &p, &mut rng_for(0, "km", 0));
        assert_eq!(r.centres[0], [100.0, 100.0, 100.0]);
        assert_eq!(r.counts[0], 0);
        assert!(r.converged);
        for t in &truth {
            let best = r.centres.iter().map(|c| d2(c, t)).fold(f64::INFINITY, f64::min);
            assert!(best < 0.01, "no centre near {t:?}: {:?}", r.centres);
        }
        // Uniform noise of width 1 per axis: variance 1/12 per axis → inertia ≈ n · 3/12.
        assert!((r.inertia / pts.len() as f64 - 0.25).abs() < 0.02, "inertia {}", r.inertia);
        let brute: f64 =
            pts.iter().map(|q| r.centres.iter().map(|c| d2(q, c)).fold(f64::INFINITY, f64::min)).sum();
        assert!((brute - r.inertia).abs() < 1e-6 * brute);
    }

    #[test]
    fn independent_of_thread_count() {
        let (pts, _) = blobs(2);
        // More points than one chunk so the chunked reduction matters.
        let pts: Vec<Point> = pts
            .iter()
            .cycle()
            .take(3 * CHUNK + 17)
            .enumerate()
            .map(|(i, q)| [q[0] + (i as f64 * 0.37).sin(), q[1], q[2]])
            .collect();
        let p = KMeansParams { k: 40, max_iters: 20, tol: 0.0, fixed: vec![[0.0; 3]] };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| fit(&pts, &p, &mut rng_for(9, "km", 0)))
        };
        let (a, b) = (run(1), run(3));
        assert_eq!(a.centres, b.centres);
        assert_eq!(a.labels, b.labels);
        assert_eq!(a.inertia.to_bits(), b.inertia.to_bits());
        let c = fit(&pts, &p, &mut rng_for(10, "km", 0));
        assert_ne!(a.centres, c.centres, "a different seed should give a different seeding");
    }

    #[test]
    fn more_codes_than_distinct_points_leaves_dead_codes() {
        let pts: Vec<Point> = (0..100).map(|i| [(i % 3) as f64, 0.0, 0.0]).collect();
        let p = KMeansParams { k: 8, max_iters: 10, tol: 0.0, fixed: vec![[0.0; 3]] };
        let r = fit(&pts, &p, &mut rng_for(0, "km", 0));
        assert_eq!(r.inertia, 0.0);
        assert_eq!(r.counts.iter().sum::<usize>(), 100);
        assert!(r.counts.iter().filter(|&&c| c == 0).count() >= 5);
    }

    /// Golden values from scikit-learn (`scripts/kmeans_ref.py --fixture`): from the same initial
    /// centres our Lloyd must reach sklearn's centres, inertia and iteration count — to
    /// convergence, under a 3-iteration budget, and through an empty-cluster relocation.
    #[test]
    fn matches_scikit_learn_lloyd() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/kmeans_sklearn.json");
        let f: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let pts = |v: &serde_json::Value| -> Vec<Point> {
            v.as_array()
                .unwrap()
                .iter()
                .map(|r| {
                    let r = r.as_array().unwrap();
                    [r[0].as_f64().unwrap(), r[1].as_f64().unwrap(), r[2].as_f64().unwrap()]
                })
                .collect()
        };
        let points = pts(&f["points"]);
        let k = f["k"].as_u64().unwrap() as usize;
        let cases = f["cases"].as_array().unwrap();
        assert_eq!(cases.len(), 3);
        for c in cases {
            let name = c["name"].as_str().unwrap();
            let p = KMeansParams {
                k,
                max_iters: c["max_iters"].as_u64().unwrap() as usize,
                tol: 0.0,
                fixed: vec![],
            };
            let r = lloyd(&points, &p, pts(&c["init"]));
            assert_eq!(r.iterations, c["iterations"].as_u64().unwrap() as usize, "{name}: iterations");
            let want = c["inertia"].as_f64().unwrap();
            assert!(
                (r.inertia - want).abs() < 1e-9 * want,
                "{name}: inertia {} vs sklearn {want}",
                r.inertia
            );
            for (j, (a, b)) in r.centres.iter().zip(pts(&c["centres"])).enumerate() {
                assert!(d2(a, &b).sqrt() < 1e-9, "{name}: centre {j} {a:?} vs sklearn {b:?}");
            }
        }
    }
}
