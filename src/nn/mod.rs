//! Differentiable fused ops: RMSNorm, LayerNorm, RoPE, SwiGLU and (masked) attention, plus the
//! one-node ops of the decoder's training path (linear, packed q/k/v attention, whole SwiGLU
//! MLP, cross-entropy): candle's backward allocates and adds a gradient buffer for every edge
//! of the graph, so fewer, larger nodes train faster.
//!
//! candle's own fused versions (`ops::rms_norm`, `softmax_last_dim`, `rotary_emb::rope`, CPU
//! `flash_attn`) have no backward and drop gradients silently. Each op here is a `CustomOp` with
//! a fused CPU f32 kernel and an analytic backward; on other devices or dtypes the same function
//! falls back to a composition of differentiable candle ops (`*_reference`, also what the tests
//! compare the kernels against).
//!
//! Layouts: activations are `(B, T, H, D)` ("heads last") so that projections reshape into heads
//! without transposes; attention reads K/V with any batch stride so a KV-cache view (a narrow of
//! a preallocated buffer) is used in place.
//!
//! One file per concern: [`norm`] (RMSNorm, LayerNorm), [`rope`], [`mlp`] (SiLU-gate, the
//! whole SwiGLU MLP, GELU), [`linear`] (the one `Linear` layer), [`broadcast`] (adding or
//! scaling by a tensor repeated over leading dims: biases, layer scales, embeddings),
//! [`attention`] (masked and packed q/k/v attention), [`loss`] (cross-entropy); [`simd`] and [`kernel`] hold what the
//! CPU kernels share (vectorised exp, row maps, strided gemm). [`params`] is the parameter store.

// First: its `simd_fn!` macro is used by the kernels below.
#[macro_use]
mod simd;
pub mod attention;
pub mod broadcast;
mod kernel;
pub mod linear;
pub mod loss;
pub mod mlp;
pub mod norm;
pub mod params;
pub mod rope;
#[cfg(test)]
mod tests;

pub use attention::{
    attention, attention_masked, attention_masked_reference, attention_reference, qkv_attention,
    qkv_attention_reference,
};
pub use broadcast::{broadcast_add, broadcast_add_reference, broadcast_mul, broadcast_mul_reference};
pub use kernel::{keep_freed_memory, on_pool, set_composite_only};
pub use linear::{linear, linear_bias, linear_bias_reference, linear_reference, Linear};
pub use loss::{cross_entropy, cross_entropy_reference};
pub use mlp::{gelu, relu, silu_mul, silu_mul_reference, swiglu_mlp, swiglu_mlp_reference};
pub use norm::{layer_norm, layer_norm_reference, rms_norm, rms_norm_reference};
pub use rope::{rope, rope_reference};
