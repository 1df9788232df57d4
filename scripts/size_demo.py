#!/usr/bin/env python3
"""Sizing the demo's Stage 0: train None at several settings around configs/demo.toml on one
benchmark and print the final validation ADE and the wall time of each run (a markdown table).

    python3 scripts/size_demo.py --data runs/full/data --codebook runs/full/codebook.safetensors \
        --out runs/size [--jobs 2] [--only NAME ...]

`--data` / `--codebook`: a `lcdrive reproduce` output's first-seed benchmark (demo.toml and
full.toml synthesise the same one). Every run validates once, at its end, on all val clips
(`train.val_ade_clips = 240`: the 32-clip curve of the demo moves by ±0.5 m). Runs go `--jobs` at a
time, one thread each, as `lcdrive reproduce` runs them; a finished run is not rerun.
"""
import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# (name, what changes, --set overrides). One knob at a time from the demo's Stage 0; each runs
# with every training seed of `--seeds` (the spread says how far apart two runs land).
SETTINGS = [
    ("demo", "configs/demo.toml: 750 steps, batch 16, lr 3e-3, 2 × 96 decoder", []),
    ("lr1e-3", "lr 1e-3", ["train.stage0.lr=1e-3"]),
    ("lr1e-2", "lr 1e-2", ["train.stage0.lr=1e-2"]),
    ("const-lr", "no decay (min_lr_ratio 1.0)", ["train.stage0.min_lr_ratio=1.0"]),
    ("batch8", "batch 8", ["train.stage0.batch=8"]),
    ("batch32", "batch 32", ["train.stage0.batch=32"]),
    (
        "width64",
        "decoder 2 × 64 (head_dim 16, FFN 176)",
        ["model.decoder.hidden_size=64", "model.decoder.head_dim=16", "model.decoder.intermediate_size=176"],
    ),
    (
        "width128",
        "decoder 2 × 128 (head_dim 32, FFN 352)",
        ["model.decoder.hidden_size=128", "model.decoder.head_dim=32", "model.decoder.intermediate_size=352"],
    ),
    ("layers3", "decoder 3 × 96", ["model.decoder.num_hidden_layers=3"]),
    ("steps1500", "1 500 steps", ["train.stage0.steps=1500"]),
]


def run_one(exe, args, name, sets, seed):
    out = args.out / (name if seed == 0 else f"{name}-seed{seed}")
    result = out / "size.json"
    if result.exists():
        return json.loads(result.read_text())
    cmd = [str(exe), "train", "stage0", "--variant", "none", "--config", str(ROOT / "configs/demo.toml")]
    for s in ["train.stage0.val_every=0", "train.val_ade_clips=240", "train.val_clips=240"] + sets:
        cmd += ["--set", s]
    cmd += ["--seed", str(seed), "--data", str(args.data), "--codebook", str(args.codebook), "--out", str(out)]
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, RAYON_NUM_THREADS="1")
    t = time.time()
    with open(out / "train.log", "w") as log:
        subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT, env=env)
    wall = time.time() - t
    val = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if l.strip()]
    val = [v for v in val if "val_ade" in v]
    if not val:
        sys.exit(f"{out}/metrics.jsonl: no val_ade record")
    r = {"name": name, "wall_s": wall, "val_ade": val[-1]["val_ade"], "step": val[-1].get("step"), "cmd": cmd}
    result.write_text(json.dumps(r, indent=1))
    return r


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--codebook", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", nargs="*")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--exe", type=Path, default=ROOT / "target/release/lcdrive")
    args = ap.parse_args()
    todo = [s for s in SETTINGS if not args.only or s[0] in args.only]
    jobs = [(s, seed) for s in todo for seed in args.seeds]
    with ThreadPoolExecutor(args.jobs) as pool:
        done = list(pool.map(lambda j: run_one(args.exe, args, j[0][0], j[0][2], j[1]), jobs))
    by = {}
    for (s, seed), r in zip(jobs, done):
        by.setdefault(s[0], []).append(r)
    mean = {n: sum(r["val_ade"] for r in rs) / len(rs) for n, rs in by.items()}
    seeds = ", ".join(str(s) for s in args.seeds)
    print(f"| setting | what changes | val ADE (m, 240 clips; mean over seeds {seeds}) | per seed | vs demo | wall time per run (s) |")
    print("|---|---|---|---|---|---|")
    for name, what, _ in todo:
        rs = by[name]
        rel = f"{100 * (mean[name] / mean['demo'] - 1):+.1f} %" if "demo" in mean else "–"
        per = " / ".join(f"{r['val_ade']:.3f}" for r in rs)
        wall = sum(r["wall_s"] for r in rs) / len(rs)
        print(f"| `{name}` | {what} | {mean[name]:.3f} | {per} | {rel} | {wall:.0f} |")


if __name__ == "__main__":
    main()
