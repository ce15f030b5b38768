//! The image payloads of a bag as pixels: `sensor_msgs/Image` (raw encodings) and
//! `sensor_msgs/CompressedImage` (JPEG / PNG colour as `compressed_image_transport` writes it;
//! `compressedDepth` PNG depth as `compressed_depth_image_transport` writes it: a 12-byte
//! config header, then a 16-bit PNG of millimetres (16UC1) or of quantised inverse depth (32FC1)).
//! Every size is checked against the CameraInfo's before anything of it is allocated.

use serde::Deserialize;

use crate::import::sensor_depth;
use crate::rosbag::msgs::Header;
pub(super) use crate::rosbag::msgs::Image;

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Deserialize)]
pub(super) struct CompressedImage {
    _header: Header,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// One image message of either type.
#[derive(Debug)]
pub(super) enum ImageMsg {
    Raw(Image),
    Compressed(CompressedImage),
}

/// Frame sizes, (width, height).
type Size = (u32, u32);

/// Interleaved RGB of a colour message at `size`.
pub(super) fn color_rgb(msg: &ImageMsg, size: Size) -> Result<Vec<u8>, String> {
    match msg {
        ImageMsg::Raw(img) => {
            raw_size(img, size)?;
            raw_color_rgb(img)
        }
        ImageMsg::Compressed(c) => {
            let decoded = decode_bounded(&c.data, size, &c.format)?;
            Ok(decoded.to_rgb8().into_raw())
        }
    }
}

/// Metric depth of a depth message at `size` (16-bit units x `scale`; 32FC1 in m); 0, NaN and
/// inf are no depth.
pub(super) fn depth_m(msg: &ImageMsg, scale: f64, size: Size) -> Result<Vec<f32>, String> {
    match msg {
        ImageMsg::Raw(img) => {
            raw_size(img, size)?;
            raw_depth_m(img, scale)
        }
        ImageMsg::Compressed(c) if c.format.contains("compressedDepth") => {
            compressed_depth_m(c, scale, size)
        }
        ImageMsg::Compressed(c) => {
            let units = decode_luma16(&c.data, size, &c.format)?;
            Ok(units_to_m(&units, scale))
        }
    }
}

fn raw_size(img: &Image, size: Size) -> Result<(), String> {
    if (img.width, img.height) != size {
        return Err(format!(
            "a {}x{} image, the CameraInfo says {}x{} (depth must be aligned to colour)",
            img.width, img.height, size.0, size.1
        ));
    }
    Ok(())
}

/// The rows of a raw image, checked: `step` covers a row of `width` pixels of `bytes` each and
/// the data holds `height` rows.
fn rows(img: &Image, bytes: usize) -> Result<impl Iterator<Item = &[u8]>, String> {
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    if step < w.saturating_mul(bytes) || img.data.len() < step.saturating_mul(h) {
        return Err(format!(
            "step {step} / {} bytes for {w}x{h} {}",
            img.data.len(),
            img.encoding
        ));
    }
    Ok(img
        .data
        .chunks(step.max(1))
        .take(h)
        .map(move |row| &row[..w * bytes]))
}

/// Interleaved RGB from a raw colour Image (rgb8, bgr8, rgba8, bgra8, mono8).
fn raw_color_rgb(img: &Image) -> Result<Vec<u8>, String> {
    let ch = match img.encoding.as_str() {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" => 1,
        e => {
            return Err(format!(
                "colour encoding {e:?}: expected rgb8, bgr8, rgba8, bgra8 or mono8"
            ));
        }
    };
    let bgr = img.encoding.starts_with("bgr");
    let mut rgb = Vec::with_capacity(img.width as usize * img.height as usize * 3);
    for row in rows(img, ch)? {
        for px in row.chunks_exact(ch) {
            match ch {
                1 => rgb.extend_from_slice(&[px[0]; 3]),
                _ if bgr => rgb.extend_from_slice(&[px[2], px[1], px[0]]),
                _ => rgb.extend_from_slice(&px[..3]),
            }
        }
    }
    Ok(rgb)
}

/// Metric depth from a raw depth Image (16UC1 / mono16 x `scale`, 32FC1 m).
fn raw_depth_m(img: &Image, scale: f64) -> Result<Vec<f32>, String> {
    let bytes = match img.encoding.as_str() {
        "16UC1" | "mono16" => 2,
        "32FC1" => 4,
        e => {
            return Err(format!(
                "depth encoding {e:?}: expected 16UC1 (x --depth-scale m) or 32FC1 (m)"
            ));
        }
    };
    let big = img.is_bigendian != 0;
    let mut out = Vec::with_capacity(img.width as usize * img.height as usize);
    for row in rows(img, bytes)? {
        for px in row.chunks_exact(bytes) {
            let v = if bytes == 2 {
                let raw = if big {
                    u16::from_be_bytes([px[0], px[1]])
                } else {
                    u16::from_le_bytes([px[0], px[1]])
                };
                unit_to_m(raw, scale)
            } else {
                let b = [px[0], px[1], px[2], px[3]];
                if big {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            };
            out.push(sensor_depth(v));
        }
    }
    Ok(out)
}

fn unit_to_m(raw: u16, scale: f64) -> f32 {
    if raw == 0 {
        f32::INFINITY
    } else {
        (f64::from(raw) * scale) as f32
    }
}

fn units_to_m(units: &[u16], scale: f64) -> Vec<f32> {
    units
        .iter()
        .map(|&u| sensor_depth(unit_to_m(u, scale)))
        .collect()
}

/// The JPEG or PNG in `data`, decoded only if its header declares exactly `size` and within an
/// allocation of that size.
fn decode_bounded(data: &[u8], size: Size, format: &str) -> Result<image::DynamicImage, String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(data))
        .with_guessed_format()
        .map_err(|e| format!("CompressedImage {format:?}: {e}"))?;
    match reader.format() {
        Some(image::ImageFormat::Jpeg | image::ImageFormat::Png) => {}
        other => {
            return Err(format!(
                "CompressedImage {format:?}: {} data, expected JPEG or PNG",
                other.map_or("unrecognised".to_string(), |f| format!("{f:?}"))
            ));
        }
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(size.0);
    limits.max_image_height = Some(size.1);
    limits.max_alloc = Some(u64::from(size.0) * u64::from(size.1) * 8 + (1 << 20));
    reader.limits(limits);
    let decoded = reader.decode().map_err(|e| {
        format!(
            "CompressedImage {format:?} (expected {}x{}): {e}",
            size.0, size.1
        )
    })?;
    if (decoded.width(), decoded.height()) != size {
        return Err(format!(
            "CompressedImage {format:?}: {}x{}, the CameraInfo says {}x{}",
            decoded.width(),
            decoded.height(),
            size.0,
            size.1
        ));
    }
    Ok(decoded)
}

/// A 16-bit single-channel PNG of `size` as its values.
fn decode_luma16(data: &[u8], size: Size, format: &str) -> Result<Vec<u16>, String> {
    match decode_bounded(data, size, format)? {
        image::DynamicImage::ImageLuma16(img) => Ok(img.into_raw()),
        other => Err(format!(
            "CompressedImage {format:?}: {:?} pixels, expected a 16-bit single-channel depth PNG",
            other.color()
        )),
    }
}

/// `compressed_depth_image_transport`'s config header: a 4-byte compression enum, then the
/// inverse-depth quantisation parameters (depthQuantA, depthQuantB), little-endian f32.
const DEPTH_HEADER_BYTES: usize = 12;

/// Depth from a `compressedDepth` message: format `"<16UC1|32FC1>; compressedDepth [png]"`.
fn compressed_depth_m(c: &CompressedImage, scale: f64, size: Size) -> Result<Vec<f32>, String> {
    let encoding = c.format.split(';').next().unwrap_or("").trim();
    if let Some(codec) = c.format.split_whitespace().last()
        && codec != "png"
        && codec != "compressedDepth"
    {
        return Err(format!(
            "CompressedImage {:?}: the {codec} codec, expected png (compressed_depth_image_transport's default)",
            c.format
        ));
    }
    if c.data.len() <= DEPTH_HEADER_BYTES {
        return Err(format!(
            "compressedDepth: {} bytes, shorter than its {DEPTH_HEADER_BYTES}-byte header",
            c.data.len()
        ));
    }
    let param = |at: usize| {
        f32::from_le_bytes([c.data[at], c.data[at + 1], c.data[at + 2], c.data[at + 3]])
    };
    let (quant_a, quant_b) = (param(4), param(8));
    let units = decode_luma16(&c.data[DEPTH_HEADER_BYTES..], size, &c.format)?;
    match encoding {
        "16UC1" | "mono16" => Ok(units_to_m(&units, scale)),
        "32FC1" => {
            if !(quant_a.is_finite() && quant_b.is_finite()) {
                return Err("compressedDepth 32FC1: quantisation parameters not finite".into());
            }
            Ok(units
                .iter()
                .map(|&u| match u {
                    0 => f32::INFINITY,
                    u => sensor_depth(quant_a / (f32::from(u) - quant_b)),
                })
                .collect())
        }
        e => Err(format!("compressedDepth of {e:?}: expected 16UC1 or 32FC1")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png16(values: &[u16], w: u32, h: u32) -> Vec<u8> {
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, values.to_vec())
            .expect("size");
        let mut out = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .expect("png");
        out
    }

    fn compressed(format: &str, data: Vec<u8>) -> ImageMsg {
        ImageMsg::Compressed(CompressedImage {
            _header: Header {
                stamp: super::super::Time { sec: 0, nanosec: 0 },
                frame_id: String::new(),
            },
            format: format.into(),
            data,
        })
    }

    #[test]
    fn compressed_depth_16uc1_is_millimetres_after_the_header() {
        let mut data = vec![0u8; DEPTH_HEADER_BYTES];
        data.extend(png16(&[0, 1000, 2500, 65535], 2, 2));
        let d = depth_m(
            &compressed("16UC1; compressedDepth png", data),
            0.001,
            (2, 2),
        )
        .expect("decodes");
        assert!(d[0].is_infinite());
        assert_eq!(&d[1..3], &[1.0, 2.5]);
    }

    #[test]
    fn compressed_depth_32fc1_inverts_the_quantisation() {
        // compressed_depth_image_transport's encoder: A = q (q + 1), B = 1 - A / max,
        // inv = A / z + B; the decoder gives z = A / (inv - B).
        let (q, max) = (100.0f32, 10.0f32);
        let (a, b) = (q * (q + 1.0), 1.0 - q * (q + 1.0) / max);
        let z = [0.5f32, 2.0, 7.5];
        let inv: Vec<u16> = z.iter().map(|z| (a / z + b) as u16).chain([0]).collect();
        let mut data = vec![0u8; 4];
        data.extend(a.to_le_bytes());
        data.extend(b.to_le_bytes());
        data.extend(png16(&inv, 2, 2));
        let d =
            depth_m(&compressed("32FC1; compressedDepth", data), 0.001, (2, 2)).expect("decodes");
        for (got, want) in d.iter().zip(z) {
            assert!((got - want).abs() < 0.02 * want * want, "{got} vs {want}");
        }
        assert!(d[3].is_infinite());
    }

    #[test]
    fn a_compressed_image_of_another_size_is_refused_before_it_is_decoded() {
        let data = png16(&[1; 6], 3, 2);
        let err = depth_m(
            &compressed("16UC1; compressedDepth png", [vec![0; 12], data].concat()),
            0.001,
            (2, 2),
        )
        .expect_err("3x2 is not 2x2");
        assert!(err.contains("2x2") || err.contains("limit"), "{err}");
        let err = color_rgb(&compressed("jpeg", b"GIF89a....".to_vec()), (2, 2)).expect_err("gif");
        assert!(err.contains("expected JPEG or PNG"), "{err}");
    }
}
