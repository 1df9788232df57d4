#!/usr/bin/env python3
"""Golden fixtures for the backbone parity tests, made with HF transformers (the reference).

Builds random tiny `Qwen3ForCausalLM` and `Dinov2Model` instances, saves them in HF format and
stores fixed inputs with transformers' outputs (f32). Rust tests (src/model/tests.rs) load them.

    python3 -m venv .venv-parity && .venv-parity/bin/pip install torch transformers safetensors
    .venv-parity/bin/python scripts/hf_parity.py            # writes tests/fixtures/hf/

Re-running reproduces the files bit for bit only with the same torch/transformers versions; the
committed fixtures record the versions they were made with in meta.json.
"""
import json
import os
import sys

import torch
import transformers
from safetensors.torch import save_file
from transformers import Dinov2Config, Dinov2Model, Qwen3Config, Qwen3ForCausalLM

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures", "hf")


def randomize(model, gen):
    # HF initialises norms to 1 and biases to 0; random values make the test see every tensor.
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() == 1 or "norm" in name or "lambda" in name:
                p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=gen))
            else:
                p.copy_(0.15 * torch.randn(p.shape, generator=gen))


def qwen3(gen):
    cfg = Qwen3Config(
        vocab_size=64,
        hidden_size=32,
        intermediate_size=48,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        head_dim=16,  # ≠ hidden/heads, as in Qwen3-0.6B
        max_position_embeddings=64,
        rms_norm_eps=1e-6,
        rope_parameters={"rope_type": "default", "rope_theta": 10000.0},
        tie_word_embeddings=True,
        attention_bias=False,
    )
    model = Qwen3ForCausalLM(cfg).eval()
    randomize(model, gen)
    model.tie_weights()
    d = os.path.join(OUT, "qwen3_tiny")
    model.save_pretrained(d, safe_serialization=True)
    ids = torch.randint(0, cfg.vocab_size, (2, 11), generator=gen)
    with torch.no_grad():
        out = model(input_ids=ids, output_hidden_states=True)
    io = {
        "input_ids": ids.to(torch.int64).contiguous(),
        "last_hidden_state": out.hidden_states[-1].contiguous(),
        "logits": out.logits.contiguous(),
    }
    save_file(io, os.path.join(OUT, "qwen3_tiny_io.safetensors"))


def dinov2(gen):
    cfg = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=2,
        num_attention_heads=4,
        mlp_ratio=4,
        image_size=56,  # a 4×4 position grid
        patch_size=14,
        layer_norm_eps=1e-6,
        use_mask_token=False,
        layerscale_value=0.5,
    )
    model = Dinov2Model(cfg).eval()
    randomize(model, gen)
    d = os.path.join(OUT, "dinov2_tiny")
    model.save_pretrained(d, safe_serialization=True)
    io = {}
    # Native 56×56 grid, an upsampled 4×6 grid and a downsampled 3×4 grid with remainder pixels.
    for key, (h, w) in {"": (56, 56), "_wide": (56, 84), "_small": (45, 60)}.items():
        px = torch.randn((2, 3, h, w), generator=gen)
        with torch.no_grad():
            out = model(pixel_values=px)
        io["pixel_values" + key] = px.contiguous()
        io["last_hidden_state" + key] = out.last_hidden_state.contiguous()
    save_file(io, os.path.join(OUT, "dinov2_tiny_io.safetensors"))


def main():
    os.makedirs(OUT, exist_ok=True)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1234)
    qwen3(gen)
    dinov2(gen)
    meta = {"torch": torch.__version__, "transformers": transformers.__version__, "python": sys.version.split()[0]}
    with open(os.path.join(OUT, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print("wrote", os.path.abspath(OUT), meta)


if __name__ == "__main__":
    main()
