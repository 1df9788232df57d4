#!/usr/bin/env python3
"""Summarise a `scripts/gpu_check.sh` run: OUT/gpu_check.json and a printed table.

Standard library only (the GPU machine has no package index). safetensors headers are read
directly (8-byte length, JSON header, raw little-endian tensors).
"""
import glob
import json
import math
import os
import struct
import sys

# Dense bf16 tensor-core peaks (TFLOP/s, no sparsity), from NVIDIA's data sheets.
BF16_PEAK = {"H100 PCIe": 756.0, "H100 NVL": 835.0, "H100": 989.4, "H200": 989.4, "A100": 312.0}


def safetensors(path):
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        data = f.read()
    header.pop("__metadata__", None)
    return header, data


def tensors_f32(path):
    header, data = safetensors(path)
    out = {}
    for name, t in header.items():
        if t["dtype"] != "F32":
            continue
        a, b = t["data_offsets"]
        out[name] = struct.unpack(f"<{(b - a) // 4}f", data[a:b])
    return out


def param_counts(path):
    header, _ = safetensors(path)
    counts = {}
    for name, t in header.items():
        # Checkpoints hold `model/<param>` and the optimiser's `optim/m.…`, `optim/v.…`.
        if not name.startswith("model/"):
            continue
        top = name[len("model/"):].split(".")[0]
        counts[top] = counts.get(top, 0) + math.prod(t["shape"])
    return counts


def newest_weights(run):
    ws = sorted(glob.glob(os.path.join(run, "checkpoints", "step_*", "weights.safetensors")))
    return ws[-1] if ws else None


def metrics(run):
    p = os.path.join(run, "metrics.jsonl")
    if not os.path.exists(p):
        return []
    return [json.loads(l) for l in open(p) if l.strip()]


def train_lines(run):
    return [m for m in metrics(run) if "loss" in m]


def main():
    out, device = sys.argv[1], sys.argv[2]
    res = {"device": device}
    gpu = os.path.join(out, "gpu.txt")
    if os.path.exists(gpu):
        name, driver, mem = [x.strip() for x in open(gpu).read().splitlines()[0].split(",")]
        res["gpu"] = {"name": name, "driver": driver, "memory": mem}
    res["steps"] = {}
    for line in open(os.path.join(out, "steps.txt")):
        name, rc, ms = line.split()
        res["steps"][name] = {"rc": int(rc), "seconds": int(ms) / 1000.0}

    # (2) Tiny step: device vs CPU.
    a, b = os.path.join(out, "tiny", "s0-cpu"), os.path.join(out, "tiny", "s0-device")
    la, lb = train_lines(a), train_lines(b)
    wa, wb = newest_weights(a), newest_weights(b)
    if la and lb and wa and wb:
        ta, tb = tensors_f32(wa), tensors_f32(wb)
        worst = (0.0, "")
        for k in ta:
            for x, y in zip(ta[k], tb.get(k, ())):
                d = abs(x - y) / max(1.0, abs(x))
                if d > worst[0]:
                    worst = (d, k)
        res["tiny_step"] = {
            "loss": [la[0]["loss"], lb[0]["loss"]],
            "grad_norm": [la[0]["grad_norm"], lb[0]["grad_norm"]],
            "loss_rel_diff": abs(la[0]["loss"] - lb[0]["loss"]) / max(1.0, abs(la[0]["loss"])),
            "grad_norm_rel_diff": abs(la[0]["grad_norm"] - lb[0]["grad_norm"]) / max(1.0, la[0]["grad_norm"]),
            "weights_max_rel_diff": worst[0],
            "weights_worst_tensor": worst[1],
            "tensors_compared": len(ta),
        }

    # (3) Paper-scale Stage 0: tokens/s and MFU.
    p0 = os.path.join(out, "paper", "s0")
    lines = train_lines(p0)
    w = newest_weights(p0)
    if lines and w:
        counts = param_counts(w)
        # The first step includes allocation and kernel loading: take the median of the rest.
        tps = sorted(m["tokens_per_s"] for m in lines[1:]) or [lines[0]["tokens_per_s"]]
        tok_s = tps[len(tps) // 2]
        n_dec = counts.get("decoder", 0)
        flops = 6.0 * n_dec * tok_s  # forward + backward of the decoder's matmuls per token
        peak = None
        if "gpu" in res:
            for k in sorted(BF16_PEAK, key=len, reverse=True):
                if k in res["gpu"]["name"]:
                    peak = BF16_PEAK[k]
                    break
        res["paper_stage0"] = {
            "steps": len(lines),
            "tokens_per_s": tok_s,
            "params": counts,
            "decoder_tflops": flops / 1e12,
            "bf16_peak_tflops": peak,
            "mfu": flops / (peak * 1e12) if peak else None,
            "mfu_formula": "6 · decoder parameters · tokens/s / bf16 dense peak (ViT, LWM and attention "
            "score FLOPs left out, so this understates the utilisation)",
            "loss": [m["loss"] for m in lines],
        }

    # (4) Generation.
    ev = os.path.join(out, "paper", "eval", "eval.json")
    if os.path.exists(ev):
        cost = json.load(open(ev)).get("cost") or {}
        res["paper_generate"] = {
            "batch1_latency_median_s": (cost.get("latency") or {}).get("median_s"),
            "batch1_latency_p90_s": (cost.get("latency") or {}).get("p90_s"),
            "batch8_clips_per_s": cost.get("clips_per_s"),
            "reasoning_tokens": cost.get("reasoning_tokens"),
            "sampled_tokens": cost.get("sampled_tokens"),
        }

    # (5) GRPO.
    g = train_lines(os.path.join(out, "paper", "s2"))
    if g:
        res["paper_grpo"] = {
            "steps": len(g),
            "rollout_s": [m.get("rollout_s") for m in g],
            "backward_s": [m.get("backward_s") for m in g],
            "completions_per_s": [m.get("completions_per_s") for m in g],
        }

    mem = os.path.join(out, "memory.txt")
    if os.path.exists(mem):
        used = [int(l) for l in open(mem) if l.strip().isdigit()]
        if used:
            res["paper_peak_memory_mib"] = max(used)

    with open(os.path.join(out, "gpu_check.json"), "w") as f:
        json.dump(res, f, indent=2)
    print(json.dumps(res, indent=2))
    failed = [k for k, v in res["steps"].items() if v["rc"] != 0]
    print(f"\nsteps failed: {', '.join(failed) if failed else 'none'}")


if __name__ == "__main__":
    main()
