//! Clip → model inputs: normalised camera tensors and egomotion-history features.

use candle_core::{Device, Result, Tensor};

use crate::data::clip::{Clip, EGO_HIST_FEATS, HIST};

/// ImageNet statistics (DINOv2 was trained with them).
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Camera frames of a batch as `(B · cams · frames, 3, H, W)`, ImageNet-normalised, the order
/// camera-major then frame (oldest first). Every clip must have the same camera shape.
pub fn image_batch(clips: &[&Clip], device: &Device) -> Result<Tensor> {
    let first = clips
        .first()
        .and_then(|c| c.cameras.as_ref())
        .ok_or_else(|| candle_core::Error::Msg("image_batch: the first clip has no camera frames".into()))?;
    let (cams, frames, h, w) = (first.cameras, first.frames, first.height, first.width);
    let per = cams * frames;
    let mut data = vec![0f32; clips.len() * per * 3 * h * w];
    for (ci, clip) in clips.iter().enumerate() {
        let cam = clip.cameras.as_ref().ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "clip {}: field camera: missing (the model needs camera frames)",
                clip.id
            ))
        })?;
        if (cam.cameras, cam.frames, cam.height, cam.width) != (cams, frames, h, w) {
            return Err(candle_core::Error::Msg(format!(
                "clip {}: field camera: shape {}×{}×{}×{} differs from the batch's {cams}×{frames}×{h}×{w}",
                clip.id, cam.cameras, cam.frames, cam.height, cam.width
            )));
        }
        for img in 0..per {
            let src = &cam.pixels[img * h * w * 3..(img + 1) * h * w * 3];
            let base = (ci * per + img) * 3 * h * w;
            for (p, px) in src.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    data[base + c * h * w + p] = (px[c] as f32 / 255.0 - MEAN[c]) / STD[c];
                }
            }
        }
    }
    Tensor::from_vec(data, (clips.len() * per, 3, h, w), device)
}

/// Features per history sample, scaled to O(1): x/10, y/10, yaw, speed/10, yaw-rate, accel/3.
fn scaled(row: &[f32; EGO_HIST_FEATS]) -> [f32; EGO_HIST_FEATS] {
    [row[0] / 10.0, row[1] / 10.0, row[2], row[3] / 10.0, row[4], row[5] / 3.0]
}

/// Egomotion history as `(B, ego_tokens, (HIST / ego_tokens) · 6)`: consecutive history samples
/// grouped into `ego_tokens` tokens (speed, yaw rate, acceleration and past motion).
pub fn ego_batch(clips: &[&Clip], ego_tokens: usize, device: &Device) -> Result<Tensor> {
    assert!(ego_tokens > 0 && HIST % ego_tokens == 0, "ego_tokens must divide {HIST}");
    let mut data = Vec::with_capacity(clips.len() * HIST * EGO_HIST_FEATS);
    for c in clips {
        for row in &c.ego_hist {
            data.extend(scaled(row));
        }
    }
    Tensor::from_vec(data, (clips.len(), ego_tokens, HIST / ego_tokens * EGO_HIST_FEATS), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fixtures::toy_clip;

    #[test]
    fn shapes_and_normalisation() {
        let a = toy_clip("a", 8.0, 0.0, Some((2, 4, 6)));
        let b = toy_clip("b", 4.0, 0.1, Some((2, 4, 6)));
        let t = image_batch(&[&a, &b], &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[2 * 2 * 2, 3, 4, 6]);
        // Pixel (0,0) of clip b, camera 0, frame 0, red channel.
        let v: f32 = t.get(4).unwrap().get(0).unwrap().get(0).unwrap().get(0).unwrap().to_scalar().unwrap();
        let raw = b.cameras.as_ref().unwrap().pixels[0] as f32;
        assert!((v - (raw / 255.0 - 0.485) / 0.229).abs() < 1e-6);
        let e = ego_batch(&[&a, &b], 4, &Device::Cpu).unwrap();
        assert_eq!(e.dims(), &[2, 4, 24]);
        // Last sample of clip a is t0: origin, speed 8 → 0.8 at feature index 3 of the last group.
        let last: Vec<f32> = e.get(0).unwrap().get(3).unwrap().to_vec1().unwrap();
        assert_eq!(&last[18..24], &[0.0, 0.0, 0.0, 0.8, 0.0, 0.0]);
    }

    #[test]
    fn missing_camera_names_the_clip() {
        let a = toy_clip("a", 8.0, 0.0, Some((2, 4, 6)));
        let b = toy_clip("nocam", 4.0, 0.1, None);
        let msg = image_batch(&[&a, &b], &Device::Cpu).unwrap_err().to_string();
        assert!(msg.contains("nocam") && msg.contains("camera"), "{msg}");
    }
}
