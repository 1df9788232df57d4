//! Clip → model inputs: normalised camera tensors and egomotion-history features.

use candle_core::{Device, Result, Tensor};

use crate::config::VlaConfig;
use crate::data::clip::{Clip, RouteCommand, EGO_HIST_FEATS, HIST};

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

/// Features of one ego token: its history samples' features, then the command one-hot.
pub fn ego_token_features(vla: &VlaConfig) -> usize {
    HIST / vla.ego_tokens * EGO_HIST_FEATS + if vla.route_command { RouteCommand::COUNT } else { 0 }
}

/// Egomotion history as `(B, ego_tokens, ego_token_features(vla))`: consecutive history
/// samples grouped into `ego_tokens` tokens (speed, yaw rate, acceleration and past motion),
/// each followed by the route command one-hot when `vla.route_command` is on.
pub fn ego_batch(clips: &[&Clip], vla: &VlaConfig, device: &Device) -> Result<Tensor> {
    let tokens = vla.ego_tokens;
    assert!(tokens > 0 && HIST % tokens == 0, "ego_tokens must divide {HIST}");
    let per = HIST / tokens;
    let f = ego_token_features(vla);
    let mut data = Vec::with_capacity(clips.len() * tokens * f);
    for c in clips {
        let mut command = [0f32; RouteCommand::COUNT];
        command[c.route_command().index()] = 1.0;
        for group in c.ego_hist.chunks(per) {
            for row in group {
                data.extend(scaled(row));
            }
            if vla.route_command {
                data.extend(command);
            }
        }
    }
    Tensor::from_vec(data, (clips.len(), tokens, f), device)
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
        let e = ego_batch(&[&a, &b], &crate::config::VlaConfig::default(), &Device::Cpu).unwrap();
        assert_eq!(e.dims(), &[2, 4, 24]);
        // Last sample of clip a is t0: origin, speed 8 → 0.8 at feature index 3 of the last group.
        let last: Vec<f32> = e.get(0).unwrap().get(3).unwrap().to_vec1().unwrap();
        assert_eq!(&last[18..24], &[0.0, 0.0, 0.0, 0.8, 0.0, 0.0]);
        // With the route command every token ends with the one-hot; the history is unchanged.
        let route = VlaConfig { route_command: true, ..VlaConfig::default() };
        let mut left = a.clone();
        left.ego_future.last_mut().unwrap()[1] = 2.5;
        let r = ego_batch(&[&a, &left], &route, &Device::Cpu).unwrap();
        assert_eq!(r.dims(), &[2, 4, 27]);
        for (clip, want) in [(0, [0.0, 1.0, 0.0]), (1, [1.0, 0.0, 0.0])] {
            for tok in 0..4 {
                let v: Vec<f32> = r.get(clip).unwrap().get(tok).unwrap().to_vec1().unwrap();
                assert_eq!(&v[24..], &want, "clip {clip} token {tok}");
            }
        }
        let v: Vec<f32> = r.get(0).unwrap().get(3).unwrap().to_vec1().unwrap();
        assert_eq!(&v[..24], &last[..]);
    }

    #[test]
    fn route_command_from_the_horizon_offset() {
        let mut c = toy_clip("a", 8.0, 0.0, None);
        for (y, want) in
            [(0.0, RouteCommand::Straight), (2.1, RouteCommand::Left), (-2.1, RouteCommand::Right)]
        {
            c.ego_future.last_mut().unwrap()[1] = y;
            assert_eq!(c.route_command(), want, "y = {y}");
        }
        c.ego_future.last_mut().unwrap()[1] = 1.9;
        assert_eq!(c.route_command(), RouteCommand::Straight);
    }

    #[test]
    fn missing_camera_names_the_clip() {
        let a = toy_clip("a", 8.0, 0.0, Some((2, 4, 6)));
        let b = toy_clip("nocam", 4.0, 0.1, None);
        let msg = image_batch(&[&a, &b], &Device::Cpu).unwrap_err().to_string();
        assert!(msg.contains("nocam") && msg.contains("camera"), "{msg}");
    }
}
