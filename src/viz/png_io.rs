//! PNG encoding and decoding of 8-bit RGB images.
use std::io::Cursor;
use std::path::Path;

use anyhow::{bail, Context, Result};

/// Encode `rgb` (`height × width × 3`, row-major) as a PNG.
pub fn encode_png(width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>> {
    if rgb.len() != width * height * 3 || width == 0 || height == 0 {
        bail!("encode_png: {} bytes is not a {width}×{height} RGB image", rgb.len());
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::High);
        let mut w = enc.write_header().context("encode_png: header")?;
        w.write_image_data(rgb).context("encode_png: image data")?;
        w.finish().context("encode_png: finish")?;
    }
    Ok(out)
}

/// Decode an 8-bit RGB PNG into (width, height, pixels).
pub fn decode_png(bytes: &[u8]) -> Result<(usize, usize, Vec<u8>)> {
    let mut reader = png::Decoder::new(Cursor::new(bytes)).read_info().context("decode_png: header")?;
    let mut buf = vec![0; reader.output_buffer_size().context("decode_png: image too large")?];
    let info = reader.next_frame(&mut buf).context("decode_png: image data")?;
    if info.color_type != png::ColorType::Rgb || info.bit_depth != png::BitDepth::Eight {
        bail!("decode_png: expected 8-bit RGB, got {:?} {:?}", info.color_type, info.bit_depth);
    }
    buf.truncate(info.buffer_size());
    Ok((info.width as usize, info.height as usize, buf))
}

/// Write an RGB image as a PNG file, atomically.
pub fn write_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<()> {
    let bytes = encode_png(width, height, rgb).with_context(|| format!("writing {}", path.display()))?;
    crate::fsutil::atomic_write(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip() {
        let (w, h) = (37, 11);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 31 % 256) as u8).collect();
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("x.png");
        write_png(&p, w, h, &rgb).unwrap();
        let (w2, h2, back) = decode_png(&std::fs::read(&p).unwrap()).unwrap();
        assert_eq!((w2, h2), (w, h));
        assert_eq!(back, rgb);
        assert!(encode_png(w, h, &rgb[1..]).is_err());
        assert!(decode_png(b"not a png").is_err());
    }
}
