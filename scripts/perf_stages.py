#!/usr/bin/env python3
"""Breakdown of a `perf record --call-graph dwarf` profile of `cargo bench --bench stages -- --only
STAGE`: every sample under the timed step (`stages::runner_step`) is put in one bucket — forward
samples by the model component whose frame encloses them, backward and optimiser samples by what
they compute (candle runs the whole backward in one function, so its samples cannot be split by
component; `--breakdown` of the bench times the components' backward in isolation instead).

    perf script -i PERF.DATA --no-inline -F ip,sym > STACKS.txt
    python3 scripts/perf_stages.py STACKS.txt [--top N]

Percentages are of the samples in the timed steps (setup and synthesis excluded).
"""
import argparse
import collections
import re
import sys

# Forward component markers, in precedence order (the first one found anywhere in the stack wins).
FORWARD = [
    ("rollout (generate, KV cache, sampling)", ("lcdrive::model::generate::",)),
    ("LWM encoder: action-conditioned targets (encode)", ("lcdrive::lwm::targets::action_conditioned_targets",)),
    ("input assembly (windows, images, ego, ids)", (
        "lcdrive::lwm::features::", "lcdrive::lwm::targets::block_window", "lcdrive::model::inputs::",
        "discrete_ids", "teacher_batch", "::sampled",
    )),
    # (also the `--only targets` loop, which encodes the target windows without the wrapper)
    ("LWM encoder: LWM_0 inputs", ("lcdrive::lwm::LatentWorldModel::",)),
    ("ViT + adapter", ("lcdrive::model::vit::", "Vla::embed_images")),
    ("decoder", ("lcdrive::model::decoder::Decoder::forward_embeds",)),
    ("f_phi head", ("Vla::lwm_head",)),
    ("lm head + losses", ("Vla::action_logits", "log_softmax", "Tensor>::gather", "argmax", "cross_entropy")),
]

# What a sample computes, from its innermost frames (forward and backward alike).
LEAF = [
    ("broadcast-gradient sums (candle reduce_op, strided)", ("reduce_op",)),
    ("matmul (gemm)", ("gemm_",)),
    ("alloc, zeroing, page faults", ("memset", "malloc", "_int_free", "cfree", "page", "clear_page", "alloc_", "mmap", "munmap")),
    ("elementwise + gradient accumulation (binary/unary map)", ("binary_map", "unary_map", "affine", "Affine")),
    ("copies (strided copy, cat, index_select/add)", ("copy_strided", "copy2d", "memmove", "memcpy", "index_add", "IndexAdd", "index_select", "IndexSelect", "ConcatOp")),
    ("exp / softmax (libm)", ("exp", "softmax")),
]
FUSED = "lcdrive::nn fused kernels (attention, norms, SwiGLU, linear, CE)"


def samples(path):
    stack = []
    with open(path, errors="replace") as f:
        for line in f:
            line = line.rstrip("\n")
            if not line.strip():
                if stack:
                    yield stack
                stack = []
                continue
            parts = line.strip().split(None, 1)
            if len(parts) == 2 and re.fullmatch(r"[0-9a-f]+", parts[0]):
                stack.append(parts[1])
            elif len(parts) == 1 and re.fullmatch(r"[0-9a-f]+", parts[0]):
                stack.append("[unknown]")
    if stack:
        yield stack


def leaf_class(stack):
    for name, pats in LEAF[:3]:
        if any(p in fr for fr in stack[:6] for p in pats):
            return name
    # A fused kernel's own loops (its matmuls were caught above).
    outer = next((i for i, fr in enumerate(stack) if "backprop::" in fr or "lcdrive::model::" in fr), len(stack))
    if any("lcdrive::nn::" in fr for fr in stack[:outer]):
        return FUSED
    for name, pats in LEAF[3:]:
        if any(p in fr for fr in stack[:6] for p in pats):
            return name
    return "other: " + stack[0][:70]


def classify(stack):
    joined = "\n".join(stack)
    if not any(r in joined for r in ("stages::runner_step", "DecoderOnly", "stages::component_step")):
        return None
    if "lcdrive::train::optim::" in joined:
        return ("optimiser (clip + AdamW)", "")
    if "backprop::<impl candle_core::tensor::Tensor>::backward" in joined:
        return ("backward", leaf_class(stack))
    for name, pats in FORWARD:
        if any(p in joined for p in pats):
            return ("forward: " + name, leaf_class(stack))
    return ("forward: glue (cat, index_select, embed, pooling, …)", leaf_class(stack))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("stacks")
    ap.add_argument("--top", type=int, default=4, help="leaf classes shown per bucket")
    a = ap.parse_args()
    buckets = collections.Counter()
    leaves = collections.defaultdict(collections.Counter)
    n = 0
    for st in samples(a.stacks):
        c = classify(st)
        if c is None:
            continue
        n += 1
        buckets[c[0]] += 1
        if c[1]:
            leaves[c[0]][c[1]] += 1
    if n == 0:
        sys.exit("no samples under stages::runner_step")
    print(f"{n} samples in the timed steps")
    for k, v in buckets.most_common():
        print(f"{100 * v / n:5.1f}%  {k}")
        for lk, lv in leaves[k].most_common(a.top):
            print(f"        {100 * lv / n:5.1f}%  {lk}")


if __name__ == "__main__":
    main()
