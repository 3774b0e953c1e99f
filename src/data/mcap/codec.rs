//! Image bytes <-> RGB8 / mono8 pixels: PNG and JPEG for `foxglove.CompressedImage`,
//! rgb8 / bgr8 / mono8 for `foxglove.RawImage`.
use image::{ExtendedColorType, ImageEncoder};

/// How camera images are stored by the writer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageFormat {
    /// Lossless (exact round trip).
    Png,
    /// Lossy, much smaller for real images; quality 1..=100.
    Jpeg { quality: u8 },
}

impl ImageFormat {
    pub fn name(&self) -> &'static str {
        match self {
            ImageFormat::Png => "png",
            ImageFormat::Jpeg { .. } => "jpeg",
        }
    }
}

pub struct Decoded {
    pub width: u32,
    pub height: u32,
    /// RGB8 for images, one byte per pixel for masks.
    pub pixels: Vec<u8>,
}

pub fn encode_rgb(rgb: &[u8], w: u32, h: u32, fmt: ImageFormat) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    match fmt {
        ImageFormat::Png => image::codecs::png::PngEncoder::new_with_quality(
            &mut out,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::Adaptive,
        )
        .write_image(rgb, w, h, ExtendedColorType::Rgb8),
        ImageFormat::Jpeg { quality } => image::codecs::jpeg::JpegEncoder::new_with_quality(
            &mut out, quality,
        )
        .write_image(rgb, w, h, ExtendedColorType::Rgb8),
    }
    .map_err(|e| format!("encode {}: {e}", fmt.name()))?;
    Ok(out)
}

/// A mono8 PNG of the mask bits (lossless, so bit k survives).
pub fn encode_mask(bits: &[u8], w: u32, h: u32) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(bits, w, h, ExtendedColorType::L8)
        .map_err(|e| format!("encode mask png: {e}"))?;
    Ok(out)
}

fn compressed_kind(format: &str) -> Option<image::ImageFormat> {
    let f = format.to_ascii_lowercase();
    if f.contains("png") {
        Some(image::ImageFormat::Png)
    } else if f.contains("jpeg") || f.contains("jpg") {
        Some(image::ImageFormat::Jpeg)
    } else {
        None
    }
}

/// Decode a `foxglove.CompressedImage` payload to RGB8 (`mono = false`) or mono8.
pub fn decode_compressed(data: &[u8], format: &str, mono: bool) -> Result<Decoded, String> {
    let kind = compressed_kind(format).ok_or_else(|| {
        format!("unknown image encoding '{format}' (CompressedImage supports jpeg, png)")
    })?;
    let img = image::load_from_memory_with_format(data, kind)
        .map_err(|e| format!("cannot decode {format} image: {e}"))?;
    let (width, height) = (img.width(), img.height());
    let pixels = if mono {
        match img {
            image::DynamicImage::ImageLuma8(g) => g.into_raw(),
            other => other.to_luma8().into_raw(),
        }
    } else {
        match img {
            image::DynamicImage::ImageRgb8(g) => g.into_raw(),
            other => other.to_rgb8().into_raw(),
        }
    };
    Ok(Decoded {
        width,
        height,
        pixels,
    })
}

/// Decode a `foxglove.RawImage` (rgb8, bgr8 or mono8, rows `step` bytes apart) to RGB8.
pub fn decode_raw(
    data: &[u8],
    w: u32,
    h: u32,
    encoding: &str,
    step: u32,
) -> Result<Decoded, String> {
    let bpp = match encoding {
        "rgb8" | "bgr8" => 3,
        "mono8" | "8UC1" => 1,
        _ => {
            return Err(format!(
                "unknown image encoding '{encoding}' (RawImage supports rgb8, bgr8, mono8)"
            ))
        }
    };
    let (wu, hu, step) = (w as usize, h as usize, step as usize);
    if step < wu * bpp || data.len() < step * hu.saturating_sub(1) + wu * bpp {
        return Err(format!(
            "RawImage {w}x{h} {encoding} step {step} needs more than the {} data bytes",
            data.len()
        ));
    }
    let mut rgb = Vec::with_capacity(wu * hu * 3);
    for row in 0..hu {
        let line = &data[row * step..row * step + wu * bpp];
        match encoding {
            "rgb8" => rgb.extend_from_slice(line),
            "bgr8" => line
                .chunks_exact(3)
                .for_each(|p| rgb.extend([p[2], p[1], p[0]])),
            _ => line.iter().for_each(|&g| rgb.extend([g, g, g])),
        }
    }
    Ok(Decoded {
        width: w,
        height: h,
        pixels: rgb,
    })
}
