//! Text-CoT model tests on a tiny VLA: every trainable parameter learns from the text SFT loss,
//! right-padding changes nothing, cached generation equals teacher forcing.
use candle_core::{Device, Tensor};
use candle_nn::VarMap;

use super::teacher::{target_logp, teacher_forward, TextSeq};
use crate::data::fixtures::toy_clip;
use crate::data::Clip;
use crate::model::inputs::{ego_batch, image_batch};
use crate::model::vla::{Vla, VlaConfig, VlaSpec};

pub(crate) const TEXT_VOCAB: usize = 7;

pub(crate) struct Tiny {
    pub varmap: VarMap,
    pub vla: Vla,
    pub clips: Vec<Clip>,
}

pub(crate) fn tiny() -> Tiny {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let vb = crate::train::seeded_varbuilder(&varmap, 5, &dev);
    let mut decoder = crate::model::tests::tiny_decoder_cfg();
    decoder.max_position_embeddings = 256;
    let spec = VlaSpec {
        vla: VlaConfig { image_merge: 2, ego_tokens: 4, k: 2, b: 1, lwm_head_hidden: 8, max_branches: 2 },
        decoder,
        vit: crate::model::tests::tiny_vit_cfg(),
        codes: 16,
        d_lwm: 8,
        m: 2,
        images_per_clip: 2,
        image_hw: (16, 16),
        text_vocab: TEXT_VOCAB,
    };
    let vla = Vla::new(&spec, vb).unwrap();
    let clips = vec![toy_clip("a", 6.0, 0.0, Some((1, 16, 16))), toy_clip("b", 3.0, 0.1, Some((1, 16, 16)))];
    Tiny { varmap, vla, clips }
}

pub(crate) fn prefix(t: &Tiny, clips: &[&Clip]) -> Tensor {
    let dev = Device::Cpu;
    let images = image_batch(clips, &dev).unwrap();
    let ego = ego_batch(clips, 4, &dev).unwrap();
    t.vla.embed_prefix(&images, &ego).unwrap()
}

fn codes(seed: u32) -> Vec<u32> {
    (0..64).map(|i| (i * 7 + seed) % 16).collect()
}

/// The text SFT loss (CE over text + [/TXT] + actions) reaches every parameter the text variant
/// trains: everything but the LWM input/head, which the text layout never uses.
#[test]
fn text_sft_reaches_every_parameter() {
    let t = tiny();
    let clips: Vec<&Clip> = t.clips.iter().collect();
    let (c0, c1) = (codes(1), codes(2));
    let rows = [
        TextSeq { text: &[0, 3, 6, 2], ended: true, codes: &c0 },
        TextSeq { text: &[5], ended: false, codes: &c1 },
    ];
    let f = teacher_forward(&t.vla, &prefix(&t, &clips), &rows).unwrap();
    // 4 words + [/TXT] for the first row; the cut second row has no [/TXT] target.
    assert_eq!(f.text_targets, vec![0, 3, 6, 2, TEXT_VOCAB as u32, 5]);
    assert_eq!(f.text_row, vec![0, 0, 0, 0, 0, 1]);
    let lp = target_logp(&t.vla, &f, &[&c0, &c1], 1.0).unwrap();
    let loss = (lp.codes.mean_all().unwrap() + lp.text.unwrap().mean_all().unwrap()).unwrap().neg().unwrap();
    let grads = loss.backward().unwrap();
    let params: Vec<_> = crate::train::sorted_params(&t.varmap)
        .into_iter()
        .filter(|(n, _)| !n.starts_with("vla.lwm_"))
        .collect();
    assert!(params.len() > 30, "{} params", params.len());
    let missing: Vec<&String> = params
        .iter()
        .filter(|(_, v)| {
            !grads
                .get(v.as_tensor())
                .is_some_and(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0)
        })
        .map(|(n, _)| n)
        .collect();
    assert!(missing.is_empty(), "no gradient reaches: {missing:?}");
}

/// A row's log-probs do not depend on what it is batched with (its padding is causal-masked).
#[test]
fn padding_changes_nothing() {
    let t = tiny();
    let (c0, c1) = (codes(3), codes(4));
    let short = TextSeq { text: &[1], ended: true, codes: &c0 };
    let long = TextSeq { text: &[2, 2, 4, 0, 1, 6], ended: true, codes: &c1 };
    let both: Vec<&Clip> = t.clips.iter().collect();
    let f = teacher_forward(&t.vla, &prefix(&t, &both), &[short, long]).unwrap();
    assert_eq!(f.lengths[1] - f.lengths[0], 5);
    let lp = target_logp(&t.vla, &f, &[&c0, &c1], 1.0).unwrap();
    let alone = teacher_forward(&t.vla, &prefix(&t, &both[..1]), &[short]).unwrap();
    let la = target_logp(&t.vla, &alone, &[&c0], 1.0).unwrap();
    let batched: Vec<Vec<f32>> = lp.codes.to_vec2().unwrap();
    let single: Vec<Vec<f32>> = la.codes.to_vec2().unwrap();
    let diff = batched[0].iter().zip(&single[0]).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(diff < 1e-5, "padded vs alone: {diff}");
    let tb: Vec<f32> = lp.text.unwrap().to_vec1().unwrap();
    let ta: Vec<f32> = la.text.unwrap().to_vec1().unwrap();
    assert!((tb[0] - ta[0]).abs() < 1e-5 && (tb[1] - ta[1]).abs() < 1e-5);
}
