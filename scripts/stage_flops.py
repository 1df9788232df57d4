#!/usr/bin/env python3
"""Analytic matmul FLOPs of one Stage-0 / Stage-1 training step at a config's shapes, by
component, and the ratio floor they imply: the step / decoder-only-step ratio a pipeline would
reach if every component ran at the decoder's FLOP rate (BENCHMARKS.md, "Training-pipeline
profile").

    python3 scripts/stage_flops.py configs/demo.toml [--lwm0-tokens 104 --latent-tokens 226 \
        --lwm0-pred 64 --latent-pred 164 --target-windows 160]

Counted: every matrix product (2 FLOPs per multiply-add), attention scores and values (causal
attention at half), forward; backward as 2× forward (input and weight gradients), except the
ViT's patch embedding, whose input (pixels) needs no gradient. Elementwise ops, norms and
softmax are left out: they are what the measured ratio has on top of the floor. The token
counts are the layouts' (`cargo bench --bench stages` prints them); defaults are the demo's.
"""
import argparse
import tomllib

# Per-timestep features of an LWM window (lwm::features: STATE_FEATS + CORNER_FEATS) and its length.
LWM_FEATS, WINDOW = 16, 10


def decoder(c, rows, tokens, predicted, vocab):
    d, i = c["hidden_size"], c["intermediate_size"]
    hq, hkv = c["num_attention_heads"], c["num_key_value_heads"]
    hd = c.get("head_dim", d // hq)
    proj = d * hq * hd + 2 * d * hkv * hd + hq * hd * d + 3 * d * i
    attn = 2 * tokens * hq * hd / 2  # QK^T and PV over on average half the keys (causal)
    layer = 2 * (proj + attn) * tokens
    head = 2 * d * vocab * predicted
    return 3 * rows * (c["num_hidden_layers"] * layer + head)


def vit(c, images, h, w):
    d, p = c["hidden_size"], c["patch_size"]
    patches = (h // p) * (w // p)
    t = 1 + c.get("num_register_tokens", 0) + patches
    mlp = c.get("mlp_ratio", 4) * d
    layer = 2 * t * (4 * d * d + 2 * d * mlp) + 2 * 2 * t * t * d
    embed = 2 * patches * 3 * p * p * d
    return images * (3 * c["num_hidden_layers"] * layer + 2 * embed)


def lwm(c, windows):
    d, n, f = c["d_lwm"], c["agents"], c.get("ffn_mult", 2) * c["d_lwm"]
    rows = windows * n * WINDOW
    enc = rows * 2 * (LWM_FEATS * d + c.get("mlp_blocks", 1) * 2 * d * f + 2 * d * d)  # input, MLPs, pool k/v
    pool = windows * n * 2 * (2 * d * d + 2 * WINDOW * d)  # pool q/o and attention
    m = c.get("queries", 2)
    comp = windows * (2 * n * 2 * d * d + c.get("compressor_layers", 2) * 2 * m * (2 * d * d + 2 * n * d + 2 * d * f))
    return 3 * (enc + pool + comp)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("config")
    ap.add_argument("--lwm0-tokens", type=int, default=104)
    ap.add_argument("--lwm0-pred", type=int, default=64)
    ap.add_argument("--latent-tokens", type=int, default=226)
    ap.add_argument("--latent-pred", type=int, default=164)
    ap.add_argument("--target-windows", type=int, default=160)
    a = ap.parse_args()
    cfg = tomllib.load(open(a.config, "rb"))
    dec, v, l = cfg["model"]["decoder"], cfg["model"]["vit"], cfg["lwm"]
    vocab = dec.get("vocab_size", 1152)
    cam = cfg.get("camera", {})
    images = 2 * cam.get("frames", 2)
    h, w = cam.get("height", 40), cam.get("width", 64)
    for stage, key in (("stage0", "lwm0"), ("stage1", "latent")):
        rows = cfg["train"][stage]["batch"]
        t, pred = (a.lwm0_tokens, a.lwm0_pred) if key == "lwm0" else (a.latent_tokens, a.latent_pred)
        parts = {
            "decoder + lm head": decoder(dec, rows, t, pred, vocab),
            f"ViT ({rows * images} images)": vit(v, rows * images, h, w),
            f"LWM encoder, LWM_0 ({rows} windows)": lwm(l, rows),
        }
        if key == "latent":
            parts[f"LWM encoder, targets ({a.target_windows} windows)"] = lwm(l, a.target_windows)
        total = sum(parts.values())
        print(f"{stage} `{key}` ({rows} × {t} tokens), fwd + bwd:")
        for k, x in parts.items():
            print(f"  {k:40s} {x / 1e9:7.3f} GFLOP")
        print(f"  {'floor: step / decoder-only':40s} {total / parts['decoder + lm head']:7.2f}×")


if __name__ == "__main__":
    main()
