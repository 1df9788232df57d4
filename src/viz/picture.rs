//! The clip picture: both camera views (t0 frame, or every frame) next to the BEV plot, with a
//! title line naming the clip, its scenario and rationale.
use std::path::Path;

use anyhow::{bail, Result};

use super::bev::{bev_plot, Trajectory};
use super::canvas::{text_width, Canvas};
use crate::data::{Clip, Dataset};

const PAD: usize = 8;
const LABEL_H: usize = 14;
const TITLE_H: usize = 30;

/// Compose the picture of one clip. `camera_names` labels the camera rows.
pub fn clip_picture(
    clip: &Clip,
    camera_names: &[String],
    overlays: &[Trajectory],
    all_frames: bool,
) -> Canvas {
    // Camera column: one row per camera, its frames side by side, upscaled to ~384 px wide.
    let (mut col_w, mut col_h, mut scale, mut shown) = (0, 0, 1, 0);
    if let Some(cams) = &clip.cameras {
        scale = (384 / cams.width).max(1);
        shown = if all_frames { cams.frames } else { 1 };
        col_w = shown * cams.width * scale + (shown - 1) * 4;
        col_h = cams.cameras * (LABEL_H + cams.height * scale + PAD);
    }
    let bev_side = col_h.saturating_sub(PAD).max(420);
    let width = PAD + if col_w > 0 { col_w + PAD } else { 0 } + bev_side + PAD;
    let height = TITLE_H + bev_side + PAD;
    let mut c = Canvas::new(width, height, [250, 250, 250]);
    let ink = [30, 30, 34];
    let title = format!("clip {}  |  {}", clip.id, clip.scenario.name());
    c.text(PAD as i64, 6, &title, 1, ink);
    if let Some(r) = &clip.rationale {
        // Truncate to the picture width (the font is 6 px per character).
        let max = (width - 2 * PAD) / 6;
        let r: String = r.chars().take(max).collect();
        c.text(PAD as i64, 17, &r, 1, [90, 90, 96]);
    }
    if let Some(cams) = &clip.cameras {
        let first = cams.frames - shown;
        for cam in 0..cams.cameras {
            let y = TITLE_H + cam * (LABEL_H + cams.height * scale + PAD);
            let name = camera_names.get(cam).cloned().unwrap_or_else(|| format!("camera {cam}"));
            let frames = if shown == 1 {
                "t0".to_string()
            } else {
                format!("t0-{:.1} s ... t0", 0.1 * (shown - 1) as f64)
            };
            let label = format!("{name}  ({frames})");
            c.text(PAD as i64, y as i64 + 2, &label, 1, ink);
            for (k, frame) in (first..cams.frames).enumerate() {
                let x = PAD + k * (cams.width * scale + 4);
                c.blit(cams.frame(cam, frame), cams.width, cams.height, x, y + LABEL_H, scale);
            }
        }
    } else {
        let msg = "no camera frames in this clip";
        c.text((width - PAD - text_width(msg, 1) as usize) as i64, 17, msg, 1, [160, 40, 40]);
    }
    let (bev, _) = bev_plot(clip, overlays, bev_side, bev_side);
    let bx = if col_w > 0 { PAD + col_w + PAD } else { PAD };
    c.blit(&bev.pixels, bev.width, bev.height, bx, TITLE_H, 1);
    c
}

/// `lcdrive viz clip`: find clip `id` in `split` of the dataset at `dir` and write its picture.
pub fn viz_clip(dir: &Path, split: crate::data::Split, id: &str, out: &Path, all_frames: bool) -> Result<()> {
    let ds = Dataset::open(dir)?;
    let info = ds.split_info(split.name())?;
    for shard in &info.shards {
        // Read shard by shard and stop at the clip: large splits never sit in memory at once.
        if let Some(clip) = ds.read_shard(split.name(), shard)?.into_iter().find(|c| c.id == id) {
            let pic = clip_picture(&clip, &ds.manifest.camera_names, &[], all_frames);
            pic.write_png(out)?;
            println!("wrote {} ({}×{}, clip {id}, {})", out.display(), pic.width, pic.height, clip.scenario);
            return Ok(());
        }
    }
    bail!("{}: split `{split}` has no clip with id `{id}` ({} clips)", dir.display(), info.clips)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::fixtures::toy_clip;
    use crate::data::{Manifest, ShardWriter};
    use crate::viz::decode_png;

    #[test]
    fn viz_clip_writes_a_decodable_picture_with_both_cameras() {
        let d = tempfile::tempdir().unwrap();
        let clips: Vec<Clip> =
            (0..3).map(|i| toy_clip(&format!("c{i}"), 5.0, 0.0, Some((2, 20, 32)))).collect();
        let mut m = Manifest::new("test", 0, serde_json::json!({}), vec!["wide".into(), "tele".into()]);
        let mut w = ShardWriter::new(d.path(), "val");
        w.write(&clips[..2]).unwrap();
        w.write(&clips[2..]).unwrap();
        let (name, info) = w.finish();
        m.splits.insert(name, info);
        m.write(d.path()).unwrap();
        let out = d.path().join("pic.png");
        viz_clip(d.path(), crate::data::Split::Val, "c2", &out, true).unwrap();
        let (w, h, px) = decode_png(&std::fs::read(&out).unwrap()).unwrap();
        let pic = clip_picture(&clips[2], &["wide".into(), "tele".into()], &[], true);
        assert_eq!((w, h), (pic.width, pic.height));
        assert_eq!(px, pic.pixels);
        // The tele camera's last frame is blitted at 12× below the wide row.
        let cams = clips[2].cameras.as_ref().unwrap();
        let (x, y) = (PAD + 32 * 12 + 4, TITLE_H + (LABEL_H + 20 * 12 + PAD) + LABEL_H);
        assert_eq!(pic.get(x + 5 * 12, y + 3 * 12), {
            let f = cams.frame(1, 1);
            let o = (3 * 32 + 5) * 3;
            [f[o], f[o + 1], f[o + 2]]
        });
        let err =
            format!("{:#}", viz_clip(d.path(), crate::data::Split::Val, "nope", &out, false).unwrap_err());
        assert!(err.contains("nope") && err.contains("val"), "{err}");
        assert!(viz_clip(d.path(), crate::data::Split::Train, "c0", &out, false).is_err());
    }
}
