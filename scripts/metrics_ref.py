#!/usr/bin/env python3
"""Independent reference for lcdrive's open-loop metrics, with shapely + numpy.

Reads the export written by `lcdrive eval --export FILE` (clips, predicted samples, and the Rust
per-sample metrics), recomputes every metric from the raw poses, boxes and polygons, and compares:
ADE / FDE / Corner Dist per sample to 1e-6 m, the first off-road / collision step per sample
exactly (hence every OffRoad / Coll rate exactly), and the overall summary when present.
Exit status 1 on any mismatch.

Definitions (paper §4.1; NAVSIM conventions for the polygon tests):
  ego footprint: length x width box whose centre is rear_axle_to_center ahead of the pose;
  OffRoad@T: some footprint corner not covered by the union of the drivable polygons
             (boundary counts as covered) at some future step <= T (25 / 50 steps);
  Coll@T: shapely `intersects` (touching counts) between the footprint and the box of an agent
          valid at the same step, <= T; agents intersecting the footprint at t0 are ignored;
  Corner Dist: mean over 64 steps x 4 corners of |pred corner - expert corner|.

  python3 scripts/metrics_ref.py --export export.json            # cross-check
  python3 scripts/metrics_ref.py --export export.json --bench 3  # timing only (best of 3)
"""
import argparse
import json
import sys
import time

import numpy as np
import shapely


def corners(cx, cy, yaw, length, width):
    """[..., 4, 2] corners: front-left, rear-left, rear-right, front-right."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = np.asarray(length) / 2.0, np.asarray(width) / 2.0
    lx = np.stack([hl, -hl, -hl, hl], axis=-1) * np.ones_like(np.asarray(cx))[..., None]
    ly = np.stack([hw, hw, -hw, -hw], axis=-1) * np.ones_like(np.asarray(cx))[..., None]
    x = cx[..., None] + c[..., None] * lx - s[..., None] * ly
    y = cy[..., None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([x, y], axis=-1)


def footprint(poses, ego):
    x, y, yaw = poses[..., 0], poses[..., 1], poses[..., 2]
    rac = ego["rear_axle_to_center"]
    cx, cy = x + np.cos(yaw) * rac, y + np.sin(yaw) * rac
    return corners(cx, cy, yaw, ego["length"], ego["width"])


class Clip:
    """Everything per clip that does not depend on the prediction (as the Rust side does)."""

    def __init__(self, clip, ego, t0, horizon):
        self.ego, self.horizon = ego, horizon
        self.gt = np.asarray(clip["gt"], dtype=np.float64)
        self.gt_corners = footprint(self.gt, ego)
        ego0 = shapely.polygons(footprint(np.zeros(3), ego))
        steps, polys = [], []
        for a in clip["agents"]:
            valid = np.asarray(a["valid"], dtype=bool)
            b = np.asarray(a["boxes"], dtype=np.float64)
            if valid[t0] and shapely.intersects(ego0, shapely.polygons(corners(*b[t0]))):
                continue  # already overlapping the ego at t0: ignored (NAVSIM)
            st = np.arange(1, horizon + 1)
            st = st[valid[t0 + st]]
            if len(st):
                bb = b[t0 + st]
                steps.append(st)
                polys.append(shapely.polygons(corners(bb[:, 0], bb[:, 1], bb[:, 2], bb[:, 3], bb[:, 4])))
        self.steps = np.concatenate(steps) if steps else np.zeros(0, dtype=int)
        self.agent_polys = np.concatenate(polys) if polys else np.zeros(0, dtype=object)
        if clip["map"] is None:
            self.area = None
        else:
            parts = [shapely.Polygon(p["exterior"], p["holes"]) for p in clip["map"]]
            self.area = shapely.unary_union(parts)
            shapely.prepare(self.area)

    def sample(self, pred):
        pred = np.asarray(pred, dtype=np.float64)
        d = np.hypot(pred[:, 0] - self.gt[:, 0], pred[:, 1] - self.gt[:, 1])
        pc = footprint(pred, self.ego)
        corner = np.linalg.norm(pc - self.gt_corners, axis=-1).mean()
        h = self.horizon
        off = None
        if self.area is not None:
            covered = shapely.covers(self.area, shapely.points(pc[:h].reshape(-1, 2))).reshape(h, 4)
            bad = np.nonzero(~covered.all(axis=1))[0]
            off = int(bad[0]) + 1 if len(bad) else None
        coll = None
        if len(self.steps):
            ego_polys = shapely.polygons(pc[:h])
            hit = shapely.intersects(ego_polys[self.steps - 1], self.agent_polys)
            coll = int(self.steps[hit].min()) if hit.any() else None
        return {"ade": float(d.mean()), "fde": float(d[-1]), "corner_dist": float(corner),
                "offroad_step": off, "coll_step": coll}


def compute(data):
    # Each clip names the ego box its metrics used (older exports: one box for all).
    ego, t0 = data.get("ego"), data["t0_step"]
    w25, w50 = data["windows"]
    out = []
    for c in data["clips"]:
        ref = Clip(c, c.get("ego", ego), t0, w50)
        out.append((ref.area is not None, [ref.sample(s) for s in c["samples"]]))
    return out


def summarise(results, windows):
    w25, w50 = windows
    rows = []
    for has_map, ss in results:
        n = len(ss)
        frac = lambda k, w: sum(1 for s in ss if s[k] is not None and s[k] <= w) / n
        rows.append({
            "ade": sum(s["ade"] for s in ss) / n, "fde": sum(s["fde"] for s in ss) / n,
            "min_ade": min(s["ade"] for s in ss), "corner_dist": sum(s["corner_dist"] for s in ss) / n,
            "offroad_2_5": frac("offroad_step", w25) if has_map else None,
            "offroad_5_0": frac("offroad_step", w50) if has_map else None,
            "coll_2_5": frac("coll_step", w25), "coll_5_0": frac("coll_step", w50),
        })
    n = len(rows)
    mapped = [r for r in rows if r["offroad_2_5"] is not None]
    mean = lambda k: sum(r[k] for r in rows) / n
    return {
        "clips": n, "ade": mean("ade"), "min_ade": mean("min_ade"), "fde": mean("fde"),
        "corner_dist": mean("corner_dist"),
        "offroad_2_5": 100 * sum(r["offroad_2_5"] for r in mapped) / len(mapped) if mapped else None,
        "offroad_5_0": 100 * sum(r["offroad_5_0"] for r in mapped) / len(mapped) if mapped else None,
        "offroad_clips": len(mapped), "no_map_clips": n - len(mapped),
        "coll_2_5": 100 * mean("coll_2_5"), "coll_5_0": 100 * mean("coll_5_0"),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--export", required=True, help="JSON written by `lcdrive eval --export`")
    ap.add_argument("--bench", type=int, default=0, help="time the metric computation N times; no check")
    args = ap.parse_args()
    with open(args.export) as f:
        data = json.load(f)
    if data.get("format") != "lcdrive-metrics-export/1":
        sys.exit(f"{args.export}: unknown format {data.get('format')!r}")
    samples = sum(len(c["samples"]) for c in data["clips"])
    if args.bench:
        best, best_cpu = float("inf"), float("inf")
        for _ in range(args.bench):
            t, c = time.perf_counter(), time.process_time()
            compute(data)
            best, best_cpu = min(best, time.perf_counter() - t), min(best_cpu, time.process_time() - c)
        print(json.dumps({"clips": len(data["clips"]), "samples": samples, "seconds": best,
                          "cpu_seconds": best_cpu, "samples_per_s": samples / best,
                          "shapely": shapely.__version__}))
        return

    results = compute(data)
    bad = []
    counts = {"offroad": 0, "coll": 0, "coll_between_windows": 0, "offroad_between_windows": 0}
    w25, w50 = data["windows"]
    for c, (_, ss) in zip(data["clips"], results):
        rust = c["rust"]
        for i, s in enumerate(ss):
            for k in ("ade", "fde", "corner_dist"):
                if abs(s[k] - rust[k][i]) > 1e-6:
                    bad.append(f"clip {c['id']} sample {i}: {k} shapely {s[k]!r} vs rust {rust[k][i]!r}")
            for k in ("offroad_step", "coll_step"):
                if s[k] != rust[k][i]:
                    bad.append(f"clip {c['id']} sample {i}: {k} shapely {s[k]} vs rust {rust[k][i]}")
            counts["offroad"] += s["offroad_step"] is not None
            counts["coll"] += s["coll_step"] is not None
            counts["coll_between_windows"] += s["coll_step"] is not None and w25 < s["coll_step"] <= w50
            counts["offroad_between_windows"] += s["offroad_step"] is not None and w25 < s["offroad_step"] <= w50
    ref = summarise(results, data["windows"])
    if data.get("overall") is not None:
        for k, v in ref.items():
            r = data["overall"][k]
            if (v is None) != (r is None) or (v is not None and abs(v - r) > 1e-9 * max(1.0, abs(v))):
                bad.append(f"overall {k}: shapely {v!r} vs rust {r!r}")
    print(json.dumps({"clips": len(results), "samples": samples, "mismatches": len(bad), "hits": counts,
                      "overall": ref}))
    for b in bad[:20]:
        print("MISMATCH", b, file=sys.stderr)
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
