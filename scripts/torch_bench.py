#!/usr/bin/env python3
"""PyTorch/transformers side of benches/backbone.rs: the same decoder (Qwen3ForCausalLM, 4 layers,
hidden 192, 4 q / 2 kv heads × 48, MLP 512, vocab 1152, tied), the same training batch
(16 × [256 input embeddings + 128 ids], CE on the id positions, fwd + bwd + AdamW) with SDPA and
eager attention, and greedy KV-cache generation (64-token prompt, 200 new tokens, batch 1 and 8).

    .venv-parity/bin/python scripts/torch_bench.py [--quick] [--threads 2]
"""
import argparse
import time

import torch
from transformers import Qwen3Config, Qwen3ForCausalLM

B, N_EMB, N_IDS = 16, 256, 128


def cfg(attn):
    c = Qwen3Config(
        vocab_size=1152, hidden_size=192, intermediate_size=512, num_hidden_layers=4,
        num_attention_heads=4, num_key_value_heads=2, head_dim=48, max_position_embeddings=1024,
        rope_parameters={"rope_type": "default", "rope_theta": 10000.0}, tie_word_embeddings=True,
        bos_token_id=None, eos_token_id=None, pad_token_id=None,
    )
    c._attn_implementation = attn
    return c


def median(v):
    v = sorted(v)
    return v[len(v) // 2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    reps = 2 if a.quick else 5

    x = torch.randn(1024, 1024)
    y = torch.randn(1024, 1024)
    x @ y
    ts = []
    for _ in range(reps * 2):
        t = time.perf_counter()
        x @ y
        ts.append(time.perf_counter() - t)
    print(f"torch matmul 1024^3 f32: {2 * 1024**3 / median(ts) / 1e9:.0f} GFLOP/s")

    for attn in ["sdpa", "eager"]:
        model = Qwen3ForCausalLM(cfg(attn)).train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
        emb = torch.randn(B, N_EMB, 192)
        ids = (torch.arange(B * N_IDS) * 7919 % 1152).reshape(B, N_IDS)

        def step():
            t0 = time.perf_counter()
            xin = torch.cat([emb, model.model.embed_tokens(ids)], 1)
            h = model.model(inputs_embeds=xin, use_cache=False).last_hidden_state
            logits = model.lm_head(h[:, N_EMB - 1 : N_EMB - 1 + N_IDS])
            loss = torch.nn.functional.cross_entropy(logits.reshape(-1, 1152), ids.reshape(-1))
            loss.item()
            t1 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            return t1 - t0, time.perf_counter() - t0

        step()
        r = [step() for _ in range(reps)]
        print(f"torch {attn} train step: {median([t for _, t in r]):.3f} s (forward {median([f for f, _ in r]):.3f} s)")

    model = Qwen3ForCausalLM(cfg("sdpa")).eval()
    with torch.no_grad():
        for bs in [1, 8]:
            prompt = (torch.arange(bs * 64) * 31 % 1152).reshape(bs, 64)
            kw = dict(max_new_tokens=200, min_new_tokens=200, do_sample=False, use_cache=True)
            model.generate(prompt, **{**kw, "max_new_tokens": 8, "min_new_tokens": 8})
            ts = []
            for _ in range(min(reps, 3)):
                t = time.perf_counter()
                out = model.generate(prompt, **kw)
                assert out.shape[1] == 264
                ts.append(time.perf_counter() - t)
            t = median(ts)
            print(f"torch generate batch {bs}: {bs * 200 / t:.0f} tok/s ({t:.3f} s)")


if __name__ == "__main__":
    main()
