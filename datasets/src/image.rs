use thiserror::Error;

/// PNG encode/decode failures.
#[derive(Debug, Error)]
pub enum PngError {
    #[error("PNG encoding failed: {0}")]
    Encode(#[from] png::EncodingError),
    #[error("PNG decoding failed: {0}")]
    Decode(#[from] png::DecodingError),
    #[error("expected an 8-bit RGB PNG, got {0}")]
    Format(String),
    #[error("a {0} x {1} PNG: expected 1 to {MAX_IMAGE_PIXELS} pixels")]
    Size(u32, u32),
}

/// The largest image any reader decodes (32 Mpx, 96 MiB as RGB): a declared size beyond it is
/// refused before anything is allocated.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 25;

/// PNG speed/size trade-off for camera frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PngLevel {
    /// Fastest lossless setting (fdeflate, Paeth filter): what generation uses by default. On
    /// rendered frames Paeth costs 7% more encoding time than Up but gives 24% smaller files,
    /// which the MCAP chunk compressor then passes 45% faster (`cargo bench -p depthgen-gen
    /// --bench writer`).
    Fast,
    /// Balanced deflate with adaptive filters.
    Balanced,
    /// Smallest files, slow.
    High,
}

/// Encodes an 8-bit RGB image (row-major, 3 bytes a pixel) as PNG into `out`.
pub fn encode_png_rgb(
    rgb: &[u8],
    width: u32,
    height: u32,
    level: PngLevel,
    out: &mut Vec<u8>,
) -> Result<(), PngError> {
    out.clear();
    let mut encoder = png::Encoder::new(&mut *out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    match level {
        PngLevel::Fast => {
            encoder.set_compression(png::Compression::Fastest);
            encoder.set_filter(png::Filter::Paeth);
        }
        PngLevel::Balanced => {
            encoder.set_compression(png::Compression::Balanced);
            encoder.set_filter(png::Filter::Adaptive);
        }
        PngLevel::High => {
            encoder.set_compression(png::Compression::High);
            encoder.set_filter(png::Filter::Adaptive);
        }
    }
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(())
}

/// Decodes an 8-bit RGB PNG into (width, height, pixels).
pub fn decode_png_rgb(bytes: &[u8]) -> Result<(u32, u32, Vec<u8>), PngError> {
    let limits = png::Limits {
        bytes: (3 * MAX_IMAGE_PIXELS) as usize,
    };
    let decoder = png::Decoder::new_with_limits(std::io::Cursor::new(bytes), limits);
    let mut reader = decoder.read_info()?;
    let info = reader.info();
    let pixels = u64::from(info.width) * u64::from(info.height);
    if pixels == 0 || pixels > MAX_IMAGE_PIXELS {
        return Err(PngError::Size(info.width, info.height));
    }
    if info.color_type != png::ColorType::Rgb || info.bit_depth != png::BitDepth::Eight {
        return Err(PngError::Format(format!(
            "{:?} {:?}",
            info.color_type, info.bit_depth
        )));
    }
    let (width, height) = (info.width, info.height);
    let mut pixels = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let frame = reader.next_frame(&mut pixels)?;
    pixels.truncate(frame.buffer_size());
    Ok((width, height, pixels))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CRC-32 (IEEE, reflected), as PNG chunks carry it.
    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &b in bytes {
            crc ^= u32::from(b);
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }

    /// A valid 2 x 2 PNG whose header then declares `w` x `h` (CRC fixed): a few bytes that
    /// claim a huge image.
    fn declaring(w: u32, h: u32) -> Vec<u8> {
        let mut png = Vec::new();
        encode_png_rgb(&[7u8; 12], 2, 2, PngLevel::Fast, &mut png).unwrap();
        // Signature (8), IHDR length (4), "IHDR" (4), width, height, ..., CRC after 13 bytes.
        png[16..20].copy_from_slice(&w.to_be_bytes());
        png[20..24].copy_from_slice(&h.to_be_bytes());
        let crc = crc32(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        png
    }

    #[test]
    fn a_declared_size_beyond_the_limit_is_refused_before_decoding() {
        let (w, h, rgb) = decode_png_rgb(&declaring(2, 2)).unwrap();
        assert_eq!((w, h, rgb.len()), (2, 2, 12));
        let err = decode_png_rgb(&declaring(20_000, 20_000)).unwrap_err();
        assert!(matches!(err, PngError::Size(20_000, 20_000)), "{err}");
        assert!(err.to_string().contains("20000 x 20000"), "{err}");
    }
}
