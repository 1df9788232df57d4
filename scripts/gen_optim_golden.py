"""Golden AdamW trajectory for src/train/optim.rs, from optax (an independent, well-kept
implementation of decoupled-weight-decay Adam), in float64.

    pip install optax && python scripts/gen_optim_golden.py > src/train/testdata/adamw_golden.json

Two parameters: a bias `b` [3] (no weight decay) and a matrix `w` [3, 2] (decayed); several steps
with a changing learning rate and global-norm clipping (some steps clip, some do not).
"""
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax

jax.config.update("jax_enable_x64", True)

rng = np.random.default_rng(0)
b1, b2, eps, wd, max_norm = 0.9, 0.95, 1e-8, 0.1, 1.0
f32 = lambda a: np.float32(a).astype(np.float64)  # values the Rust side can hold exactly
params = {"b": jnp.asarray(f32(rng.normal(size=3))), "w": jnp.asarray(f32(rng.normal(size=(3, 2))))}
out = {
    "beta1": b1, "beta2": b2, "eps": eps, "weight_decay": wd, "max_norm": max_norm,
    "b0": np.asarray(params["b"]).tolist(), "w0": np.asarray(params["w"]).ravel().tolist(), "steps": [],
}
tx = optax.chain(
    optax.clip_by_global_norm(max_norm),
    optax.inject_hyperparams(optax.adamw)(
        learning_rate=0.0, b1=b1, b2=b2, eps=eps, weight_decay=wd, mask={"b": False, "w": True}
    ),
)
state = tx.init(params)
for step, (lr, gscale) in enumerate([(0.01, 0.3), (0.02, 2.0), (0.05, 0.1), (0.03, 5.0), (0.001, 1.0)]):
    g = {k: f32(rng.normal(size=v.shape) * gscale) for k, v in params.items()}
    state[1].hyperparams["learning_rate"] = jnp.asarray(lr)
    upd, state = tx.update({k: jnp.asarray(v) for k, v in g.items()}, state, params)
    params = optax.apply_updates(params, upd)
    out["steps"].append({
        "lr": lr,
        "gb": g["b"].ravel().tolist(), "gw": g["w"].ravel().tolist(),
        "b": np.asarray(params["b"]).ravel().tolist(), "w": np.asarray(params["w"]).ravel().tolist(),
    })
print(json.dumps(out, indent=1))
