//! Every fused op against its reference composition, in value and in gradient.
use super::simd::*;
use super::*;
use candle_core::Tensor;
use candle_core::{DType, Device, Var};

fn randn(shape: &[usize], seed: u64) -> Tensor {
    use rand::Rng;
    let mut r = crate::rng::rng_for(seed, "ops-test", 0);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| r.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

/// Compare the fused op and its reference in value and in the gradient of a random
/// projection of the output w.r.t. every input.
fn check(inputs: &[Tensor], f: impl Fn(&[Tensor]) -> Tensor, r: impl Fn(&[Tensor]) -> Tensor) {
    let vars: Vec<Var> = inputs.iter().map(|t| Var::from_tensor(t).unwrap()).collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let yf = f(&ts);
    let yr = r(&ts);
    assert!(max_diff(&yf, &yr) < 1e-5, "forward differs by {}", max_diff(&yf, &yr));
    let proj = randn(yf.dims(), 99);
    let gf = (yf * &proj).unwrap().sum_all().unwrap().backward().unwrap();
    let gr = (yr * &proj).unwrap().sum_all().unwrap().backward().unwrap();
    for (i, t) in ts.iter().enumerate() {
        let a = gf.get(t).expect("fused op gives a gradient");
        let b = gr.get(t).expect("reference gives a gradient");
        let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(scale > 0.0, "input {i}: zero reference gradient");
        assert!(max_diff(a, b) < 1e-4 * scale.max(1.0), "input {i}: grad differs by {}", max_diff(a, b));
    }
}

#[test]
fn rms_norm_matches_reference() {
    let x = randn(&[3, 5, 16], 1);
    let w = (randn(&[16], 2) + 1.0).unwrap();
    check(
        &[x, w],
        |t| rms_norm(&t[0], &t[1], 1e-6).unwrap(),
        |t| rms_norm_reference(&t[0], &t[1], 1e-6).unwrap(),
    );
}

#[test]
fn layer_norm_matches_reference() {
    let x = randn(&[4, 7, 24], 3);
    let w = (randn(&[24], 4) + 1.0).unwrap();
    let b = randn(&[24], 5);
    check(
        &[x, w, b],
        |t| layer_norm(&t[0], &t[1], &t[2], 1e-6).unwrap(),
        |t| layer_norm_reference(&t[0], &t[1], &t[2], 1e-6).unwrap(),
    );
}

#[test]
fn layer_norm_statistics_in_row_blocks_are_the_serial_ones() {
    // 8-row interleaved chains against one row at a time, bit for bit: 29 rows (a partial block),
    // one of them all −0.0 (the sums fold from −0.0).
    let d = 24;
    let mut x: Vec<f32> = randn(&[29, d], 8).flatten_all().unwrap().to_vec1().unwrap();
    x[5 * d..6 * d].fill(-0.0);
    let mut blocked = vec![(0f32, 0f32); 29];
    super::norm::ln_stats_into(&x, d, 1e-6, &mut blocked);
    for (i, (xr, &(m, r))) in x.chunks(d).zip(&blocked).enumerate() {
        let (m0, r0) = super::norm::ln_stats(xr, 1e-6);
        assert_eq!((m.to_bits(), r.to_bits()), (m0.to_bits(), r0.to_bits()), "row {i}");
    }
}

#[test]
fn gelu_lanes_are_the_one_value_formulation() {
    // 32-lane steps against one value at a time, bit for bit, over [−12, 12] and a ragged tail.
    use super::mlp::{erf, gelu_bwd_row, gelu_row};
    let x: Vec<f32> = (0..1000).map(|i| -12.0 + i as f32 * 0.024 + 1e-4 * (i % 7) as f32).collect();
    let g: Vec<f32> = (0..1000).map(|i| ((i * 31) % 17) as f32 * 0.1 - 0.8).collect();
    let (mut o, mut e, mut dx) = (vec![0f32; 1000], vec![0f32; 1000], vec![0f32; 1000]);
    gelu_row(&x, &mut o, &mut e);
    gelu_bwd_row(&x, &e, &g, &mut dx);
    let c = 0.5 * std::f32::consts::FRAC_2_SQRT_PI * std::f32::consts::FRAC_1_SQRT_2;
    for i in 0..x.len() {
        let v = x[i];
        let e0 = 1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2);
        let o0 = 0.5 * v * e0;
        let d0 = g[i] * (0.5 * e0 + v * c * exp_cephes(-0.5 * v * v));
        assert_eq!(
            (o[i].to_bits(), e[i].to_bits(), dx[i].to_bits()),
            (o0.to_bits(), e0.to_bits(), d0.to_bits()),
            "x = {v}"
        );
    }
}

#[test]
fn rope_matches_reference() {
    let x = randn(&[2, 6, 3, 8], 6);
    let ang = randn(&[6, 4], 7);
    let (c, s) = (ang.cos().unwrap(), ang.sin().unwrap());
    let (c2, s2) = (c.clone(), s.clone());
    check(&[x], move |t| rope(&t[0], &c, &s).unwrap(), move |t| rope_reference(&t[0], &c2, &s2).unwrap());
}

#[test]
fn gelu_matches_candle_erf_gelu() {
    let x = (randn(&[6, 50], 12) * 4.0).unwrap();
    check(&[x], |t| gelu(&t[0]).unwrap(), |t| t[0].gelu_erf().unwrap());
    // Pointwise over [−10, 10], and the tails: the f32 erf stays within a few ulps of candle's.
    let x = Tensor::arange(-100_000i64, 100_001, &Device::Cpu).unwrap().to_dtype(DType::F32).unwrap();
    let x = (x * 1e-4).unwrap();
    let (ours, theirs) = (gelu(&x).unwrap(), x.gelu_erf().unwrap());
    let err = ((&ours - &theirs).unwrap().abs().unwrap() / (x.abs().unwrap() + 1.0).unwrap()).unwrap();
    let worst = err.max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(worst < 1e-6, "gelu differs from candle's erf gelu by {worst} (relative to 1 + |x|)");
}

#[test]
fn relu_matches_candle_relu() {
    // Exact zeros included: candle's gradient there is 1.
    let x = Tensor::cat(&[randn(&[6, 50], 13), Tensor::zeros((1, 50), DType::F32, &Device::Cpu).unwrap()], 0)
        .unwrap();
    check(&[x], |t| relu(&t[0]).unwrap(), |t| t[0].relu().unwrap());
}

#[test]
fn silu_mul_matches_reference() {
    let g = (randn(&[5, 40], 8) * 3.0).unwrap();
    let u = randn(&[5, 40], 9);
    check(&[g, u], |t| silu_mul(&t[0], &t[1]).unwrap(), |t| silu_mul_reference(&t[0], &t[1]).unwrap());
}

#[test]
fn attention_matches_reference_causal_gqa_and_blocks() {
    // Tq > Q_BLOCK exercises the causal block split; 4 q heads over 2 kv heads.
    for &(tq, tk, causal) in &[(70usize, 70usize, true), (3, 9, true), (5, 11, false), (1, 6, true)] {
        let q = randn(&[2, tq, 4, 8], 10 + tq as u64);
        let k = randn(&[2, tk, 2, 8], 20 + tk as u64);
        let v = randn(&[2, tk, 2, 8], 30);
        check(
            &[q, k, v],
            |t| attention(&t[0], &t[1], &t[2], causal, 0.3).unwrap(),
            |t| attention_reference(&t[0], &t[1], &t[2], causal, 0.3).unwrap(),
        );
    }
}

#[test]
fn attention_masked_matches_reference() {
    // Batch row 0 keeps keys 0, 2, 3; row 1 keeps none (uniform over all, as the −1e9 bias
    // gives); row 2 keeps all. One query (the LWM's pooling) and several (the compressor).
    let mask = Tensor::from_vec(
        vec![1f32, 0., 1., 1., 0., 0., 0., 0., 0., 0., 1., 1., 1., 1., 1.],
        (3, 5),
        &Device::Cpu,
    )
    .unwrap();
    for tq in [1usize, 3] {
        let q = randn(&[3, tq, 4, 8], 40 + tq as u64);
        let k = randn(&[3, 5, 4, 8], 41);
        let v = randn(&[3, 5, 4, 8], 42);
        let (m1, m2) = (mask.clone(), mask.clone());
        check(
            &[q, k, v],
            move |t| attention_masked(&t[0], &t[1], &t[2], &m1, 0.35).unwrap(),
            move |t| attention_masked_reference(&t[0], &t[1], &t[2], &m2, 0.35).unwrap(),
        );
    }
    // A masked key's value has no effect and receives no gradient.
    let q = randn(&[3, 1, 4, 8], 43);
    let k = randn(&[3, 5, 4, 8], 44);
    let v = Var::from_tensor(&randn(&[3, 5, 4, 8], 45)).unwrap();
    let y = attention_masked(&q, &k, v.as_tensor(), &mask, 0.35).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    let dv = g.get(v.as_tensor()).unwrap().reshape((3, 5, 32)).unwrap().to_vec3::<f32>().unwrap();
    assert!(dv[0][1].iter().all(|&x| x == 0.0), "masked key 1 of row 0 got a gradient");
    assert!(dv[0][0].iter().any(|&x| x != 0.0));
}

#[test]
fn fast_exp_and_softmax_match_std() {
    let xs: Vec<f32> = (0..20001).map(|i| -86.0 + i as f32 * (174.0 / 20000.0)).collect();
    for &x in &xs {
        let (a, b) = (exp_cephes(x), x.exp());
        assert!(((a - b) / b).abs() < 5e-7, "exp({x}) = {a}, std {b}");
    }
    assert!(exp_cephes(-1e4) < 1e-37 && exp_cephes(f32::NEG_INFINITY) < 1e-37);
    // Lengths around the 16-lane split.
    for n in [1usize, 15, 16, 17, 70] {
        let mut row: Vec<f32> = (0..n).map(|i| ((i * 37) % 11) as f32 - 5.0).collect();
        let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let sum: f32 = row.iter().map(|v| (v - mx).exp()).sum();
        let want: Vec<f32> = row.iter().map(|v| (v - mx).exp() / sum).collect();
        softmax_inplace(&mut row);
        for (a, b) in row.iter().zip(&want) {
            assert!((a - b).abs() < 1e-6, "softmax over {n}: {a} vs {b}");
        }
    }
    // Bit for bit the one-value-at-a-time formulation: 16 lanes of partial sums, then the tail in
    // order (the vectorised tail must not move a trained model's last bits).
    for n in [1usize, 9, 16, 25, 41, 47, 64] {
        let row: Vec<f32> = (0..n).map(|i| (((i * 53) % 29) as f32 - 14.0) * 0.37).collect();
        let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let full = n / 16 * 16;
        let mut e: Vec<f32> = row.iter().map(|&v| exp_cephes(v - mx)).collect();
        let mut lanes = [0f32; 16];
        for (i, &v) in e[..full].iter().enumerate() {
            lanes[i % 16] += v;
        }
        let mut sum = lanes.iter().sum::<f32>();
        for &v in &e[full..] {
            sum += v;
        }
        let inv = 1.0 / sum;
        e.iter_mut().for_each(|v| *v *= inv);
        let mut got = row.clone();
        softmax_inplace(&mut got);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&e), "softmax over {n}");
    }
}

#[test]
fn cross_entropy_matches_reference() {
    let x = (randn(&[37, 70], 56) * 4.0).unwrap();
    let t =
        Tensor::from_vec((0..37u32).map(|i| (i * 13) % 70).collect::<Vec<_>>(), 37, &Device::Cpu).unwrap();
    let t2 = t.clone();
    check(
        &[x],
        move |a| (cross_entropy(&a[0], &t).unwrap() * 3.0).unwrap(),
        move |a| (cross_entropy_reference(&a[0], &t2).unwrap() * 3.0).unwrap(),
    );
}

#[test]
fn swiglu_mlp_matches_reference() {
    let x = randn(&[2, 5, 16], 57);
    let wgu = (randn(&[24, 16], 58) * 0.5).unwrap();
    let wd = (randn(&[16, 12], 59) * 0.5).unwrap();
    check(
        &[x, wgu, wd],
        |t| swiglu_mlp(&t[0], &t[1], &t[2]).unwrap(),
        |t| swiglu_mlp_reference(&t[0], &t[1], &t[2]).unwrap(),
    );
}

#[test]
fn linear_matches_reference() {
    let x = randn(&[3, 5, 16], 50);
    let w = randn(&[7, 16], 51);
    check(&[x, w], |t| linear(&t[0], &t[1]).unwrap(), |t| linear_reference(&t[0], &t[1]).unwrap());
}

#[test]
fn linear_bias_matches_reference() {
    let x = randn(&[3, 5, 16], 61);
    let w = randn(&[7, 16], 62);
    let b = randn(&[7], 63);
    check(
        &[x.clone(), w.clone(), b.clone()],
        |t| linear_bias(&t[0], &t[1], &t[2]).unwrap(),
        |t| linear_bias_reference(&t[0], &t[1], &t[2]).unwrap(),
    );
    // The same numbers as the product and a separate bias add.
    let sep = broadcast_add(&linear(&x, &w).unwrap(), &b).unwrap();
    assert_eq!(max_diff(&linear_bias(&x, &w, &b).unwrap(), &sep), 0.0);
}

#[test]
fn qkv_attention_matches_reference() {
    // T > Q_BLOCK (causal block split), 4 q heads over 2 kv heads of 8.
    let (t, hq, hkv, d) = (70usize, 4usize, 2usize, 8usize);
    let qkv = randn(&[2, t, (hq + 2 * hkv) * d], 53);
    let nw = (randn(&[2 * d], 54) + 1.0).unwrap();
    let ang = (randn(&[t, d / 2], 55) * 3.0).unwrap();
    let tab = Tensor::cat(&[ang.cos().unwrap(), ang.sin().unwrap()], 1).unwrap();
    let tab2 = tab.clone();
    let wo = (randn(&[12, hq * d], 60) * 0.5).unwrap();
    check(
        &[qkv, nw, wo],
        move |x| qkv_attention(&x[0], &x[1], &tab, &x[2], hq, hkv, 1e-6, 0.3).unwrap(),
        move |x| qkv_attention_reference(&x[0], &x[1], &tab2, &x[2], hq, hkv, 1e-6, 0.3).unwrap(),
    );
}

#[test]
fn attention_reads_strided_cache_views() {
    let q = randn(&[2, 2, 4, 8], 40);
    let buf = randn(&[2, 10, 2, 8], 41);
    let k = buf.narrow(1, 0, 7).unwrap();
    let v = (buf.narrow(1, 0, 7).unwrap() * 0.5).unwrap();
    let a = attention(&q, &k, &v, true, 0.35).unwrap();
    let b = attention_reference(&q, &k.contiguous().unwrap(), &v, true, 0.35).unwrap();
    assert!(max_diff(&a, &b) < 1e-5);
}

#[test]
fn broadcast_add_and_mul_match_reference() {
    // A bias, a (T, d) table over leading dims, a per-(B, N) embedding over T, a per-row scalar,
    // two repeated runs (a slot embedding over batch and tokens), no repeat at all; rows past one
    // summation block and past the parallel threshold.
    let cases: &[(&[usize], &[usize])] = &[
        (&[3, 5, 16], &[16]),
        (&[4, 3, 10, 8], &[10, 8]),
        (&[4, 3, 10, 8], &[4, 3, 1, 8]),
        (&[6, 7], &[6, 1]),
        (&[2, 3, 4, 5], &[1, 3, 1, 5]),
        (&[2, 1, 4], &[1, 1, 4]),
        (&[3, 4], &[3, 4]),
        (&[300, 8], &[8]),
        (&[5000, 8], &[8]),
        (&[40, 130, 8], &[40, 1, 8]),
    ];
    for (i, &(xs, ys)) in cases.iter().enumerate() {
        let x = randn(xs, 70 + i as u64);
        let y = (randn(ys, 80 + i as u64) + 0.5).unwrap();
        check(
            &[x.clone(), y.clone()],
            |t| broadcast_add(&t[0], &t[1]).unwrap(),
            |t| broadcast_add_reference(&t[0], &t[1]).unwrap(),
        );
        check(
            &[x, y],
            |t| broadcast_mul(&t[0], &t[1]).unwrap(),
            |t| broadcast_mul_reference(&t[0], &t[1]).unwrap(),
        );
    }
}

#[test]
fn broadcast_forward_is_candles_op() {
    // The forward is the same elementwise add / multiply: equal to the bit.
    let x = randn(&[4, 3, 10, 8], 90);
    let y = randn(&[4, 3, 1, 8], 91);
    assert_eq!(max_diff(&broadcast_add(&x, &y).unwrap(), &x.broadcast_add(&y).unwrap()), 0.0);
    assert_eq!(max_diff(&broadcast_mul(&x, &y).unwrap(), &x.broadcast_mul(&y).unwrap()), 0.0);
    // Shapes that do not broadcast into x's go to candle (which broadcasts both sides or fails).
    let z = randn(&[1, 8], 92);
    let w = randn(&[5, 1], 93);
    assert_eq!(broadcast_add(&z, &w).unwrap().dims(), &[5, 8]);
    assert!(broadcast_add(&z, &randn(&[3], 94)).is_err());
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect()
}

/// A row's output is the same, bit for bit, whatever else is in the batch: gemm's thin-product
/// paths (m·n ≤ 256 with k-contiguous operands, m or n = 1, k ≤ 2) round differently from its
/// blocked kernel, so without care a clip's result would move with the batch's size.
#[test]
fn product_rows_do_not_depend_on_the_batch() {
    let shapes = [(16, 32), (32, 32), (32, 64), (64, 32), (2, 32), (8, 1), (96, 288), (288, 96), (600, 40)];
    for (i, &(n_in, n_out)) in shapes.iter().enumerate() {
        let x = randn(&[300, n_in], 300 + i as u64);
        let w = randn(&[n_out, n_in], 400 + i as u64);
        let b = randn(&[n_out], 500 + i as u64);
        let all = (bits(&linear(&x, &w).unwrap()), bits(&linear_bias(&x, &w, &b).unwrap()));
        for m in [1usize, 2, 3, 5, 8, 9, 17, 64, 200] {
            for off in [0usize, 7] {
                let xs = x.narrow(0, off, m).unwrap();
                let at = off * n_out..(off + m) * n_out;
                assert_eq!(
                    bits(&linear(&xs, &w).unwrap()),
                    all.0[at.clone()],
                    "linear {n_in}→{n_out}, {m} rows at {off}"
                );
                assert_eq!(
                    bits(&linear_bias(&xs, &w, &b).unwrap()),
                    all.1[at],
                    "linear_bias {n_in}→{n_out}, {m} rows"
                );
            }
        }
    }
    // The decoder's MLP, one row (a batch-1 decoding step) against many.
    let x = randn(&[40, 96], 600);
    let (wgu, wd) = ((randn(&[384, 96], 601) * 0.1).unwrap(), (randn(&[96, 192], 602) * 0.1).unwrap());
    let all = bits(&swiglu_mlp(&x, &wgu, &wd).unwrap());
    for m in [1usize, 2, 3, 16] {
        assert_eq!(
            bits(&swiglu_mlp(&x.narrow(0, 0, m).unwrap(), &wgu, &wd).unwrap()),
            all[..m * 96],
            "mlp, {m} rows"
        );
    }
    // Masked attention: padded keys (the batch's other rows have more) change nothing.
    for (valid, tq) in [(1usize, 2usize), (2, 2), (3, 1), (5, 4)] {
        let q = randn(&[1, tq, 4, 8], 610);
        let k = randn(&[1, 12, 4, 8], 611);
        let v = randn(&[1, 12, 4, 8], 612);
        let run = |keys: usize| {
            let m: Vec<f32> = (0..keys).map(|j| if j < valid { 1.0 } else { 0.0 }).collect();
            let mask = Tensor::from_vec(m, (1, keys), &Device::Cpu).unwrap();
            let (k, v) = (k.narrow(1, 0, keys).unwrap(), v.narrow(1, 0, keys).unwrap());
            bits(&attention_masked(&q, &k, &v, &mask, 0.35).unwrap())
        };
        let alone = run(valid);
        for keys in valid + 1..=12 {
            assert_eq!(run(keys), alone, "{valid} valid keys of {keys}, {tq} queries");
        }
    }
}
