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
}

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
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info()?;
    let info = reader.info();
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
