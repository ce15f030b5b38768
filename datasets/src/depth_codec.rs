//! Lossless coding of f32 depth images for `/camera/depth_exact`.
//!
//! Raw f32 depth barely compresses (zstd level 1 keeps ~75% of a rendered frame: the low
//! mantissa bits are noise), and compressing it dominated the writer's time. Surfaces are
//! smooth, so each pixel's IEEE bit pattern is predicted from its neighbours with the gradient
//! predictor `left + up - up_left` (wrapping u32 arithmetic, zero outside the image), the residual
//! is zigzag-mapped to small unsigned numbers and split into four byte planes (least significant
//! first). The planes are nearly constant where the prediction is good, so the MCAP chunk
//! compressor (zstd) keeps about a fifth of the raw size and runs several times faster. Wrapping
//! arithmetic makes the transform a bijection on bit patterns: every f32, +inf and NaN included,
//! comes back bit for bit.

/// `RawImage.encoding` of a depth image coded here (Foxglove shows the message, not the image).
pub const ENCODING: &str = "x-depthgen-32FC1-gradient-planes";

/// Why a coded depth image cannot be decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DepthCodecError {
    #[error("coded depth has {got} bytes, expected 4 x {width} x {height} = {expected}")]
    Length {
        got: usize,
        expected: usize,
        width: usize,
        height: usize,
    },
}

/// Zigzag: 0, -1, 1, -2, ... -> 0, 1, 2, 3, ...
fn zigzag(r: u32) -> u32 {
    let r = r as i32;
    ((r << 1) ^ (r >> 31)) as u32
}

fn unzigzag(z: u32) -> u32 {
    (z >> 1) ^ (z & 1).wrapping_neg()
}

/// Codes the row-major `width x height` image `depth` into `out` (replaced): 4 planes of
/// `width * height` bytes.
pub fn encode(depth: &[f32], width: usize, height: usize, out: &mut Vec<u8>) {
    out.clear();
    out.resize(4 * width * height, 0);
    encode_into(depth, width, height, out);
}

/// [`encode`] into `out`, which holds exactly `4 x width x height` bytes (every one is written).
pub fn encode_into(depth: &[f32], width: usize, height: usize, out: &mut [u8]) {
    let n = width * height;
    assert_eq!(depth.len(), n, "depth is width x height");
    assert_eq!(out.len(), 4 * n, "the coded image is 4 bytes a pixel");
    let (p0, rest) = out.split_at_mut(n);
    let (p1, rest) = rest.split_at_mut(n);
    let (p2, p3) = rest.split_at_mut(n);
    let mut put = |i: usize, z: u32| {
        let [b0, b1, b2, b3] = z.to_le_bytes();
        p0[i] = b0;
        p1[i] = b1;
        p2[i] = b2;
        p3[i] = b3;
    };
    for y in 0..height {
        let row = &depth[y * width..(y + 1) * width];
        let i0 = y * width;
        if y == 0 {
            let mut left = 0u32;
            for (x, d) in row.iter().enumerate() {
                let b = d.to_bits();
                put(i0 + x, zigzag(b.wrapping_sub(left)));
                left = b;
            }
            continue;
        }
        let above = &depth[(y - 1) * width..y * width];
        let (mut left, mut up_left) = (0u32, 0u32);
        for (x, (d, u)) in row.iter().zip(above).enumerate() {
            let (b, up) = (d.to_bits(), u.to_bits());
            let predicted = left.wrapping_add(up).wrapping_sub(up_left);
            put(i0 + x, zigzag(b.wrapping_sub(predicted)));
            left = b;
            up_left = up;
        }
    }
}

/// Decodes what [`encode`] wrote for a `width x height` image.
pub fn decode(data: &[u8], width: usize, height: usize) -> Result<Vec<f32>, DepthCodecError> {
    let n = width * height;
    if data.len() != 4 * n {
        return Err(DepthCodecError::Length {
            got: data.len(),
            expected: 4 * n,
            width,
            height,
        });
    }
    let (p0, rest) = data.split_at(n);
    let (p1, rest) = rest.split_at(n);
    let (p2, p3) = rest.split_at(n);
    let residual = |i: usize| unzigzag(u32::from_le_bytes([p0[i], p1[i], p2[i], p3[i]]));
    let mut bits = vec![0u32; n];
    for y in 0..height {
        let i0 = y * width;
        if y == 0 {
            let mut left = 0u32;
            for (x, b) in bits[..width].iter_mut().enumerate() {
                left = left.wrapping_add(residual(x));
                *b = left;
            }
            continue;
        }
        let (done, todo) = bits.split_at_mut(i0);
        let above = &done[i0 - width..];
        let row = &mut todo[..width];
        let (mut left, mut up_left) = (0u32, 0u32);
        for (x, (b, &up)) in row.iter_mut().zip(above).enumerate() {
            let predicted = left.wrapping_add(up).wrapping_sub(up_left);
            left = predicted.wrapping_add(residual(i0 + x));
            *b = left;
            up_left = up;
        }
    }
    Ok(bits.into_iter().map(f32::from_bits).collect())
}

/// Millimetres for the Foxglove preview on `/camera/depth` (16UC1): rounded half up, 0 where
/// there is no return (the ROS depth convention), saturated at 65535 (65.535 m).
pub fn millimetres(depth: &[f32], out: &mut Vec<u8>) {
    out.clear();
    out.resize(depth.len() * 2, 0);
    millimetres_into(depth, out);
}

/// [`millimetres`] into `out`, which holds exactly 2 bytes a pixel.
pub fn millimetres_into(depth: &[f32], out: &mut [u8]) {
    assert_eq!(out.len(), 2 * depth.len(), "the preview is 2 bytes a pixel");
    let (pairs, _) = out.as_chunks_mut::<2>();
    for (mm, &d) in pairs.iter_mut().zip(depth) {
        // NaN and +inf take the `else`; `as` saturates (negative -> 0, > 65535 -> 65535).
        let scaled = if d < f32::INFINITY {
            d * 1000.0 + 0.5
        } else {
            0.0
        };
        *mm = (scaled as u16).to_le_bytes();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip(depth: &[f32], w: usize, h: usize) -> Vec<u8> {
        let mut coded = Vec::new();
        encode(depth, w, h, &mut coded);
        let back = decode(&coded, w, h).unwrap();
        let (a, b): (Vec<u32>, Vec<u32>) = (
            depth.iter().map(|d| d.to_bits()).collect(),
            back.iter().map(|d| d.to_bits()).collect(),
        );
        assert_eq!(a, b, "{w}x{h}");
        coded
    }

    #[test]
    fn every_bit_pattern_comes_back() {
        // A scramble of all 32-bit patterns' neighbourhoods: NaNs, infinities, -0, subnormals.
        let mut state = 0x9E37_79B9u32;
        let depth: Vec<f32> = (0..37 * 23)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                f32::from_bits(state)
            })
            .chain([
                f32::NAN,
                f32::INFINITY,
                -0.0,
                f32::MIN_POSITIVE / 2.0,
                f32::MAX,
            ])
            .collect();
        roundtrip(&depth[..37 * 23], 37, 23);
        roundtrip(&depth[depth.len() - 5..], 5, 1);
        roundtrip(&depth[..7], 1, 7);
        roundtrip(&[], 0, 0);
    }

    #[test]
    fn a_plane_in_bit_space_codes_to_zero_residuals() {
        // Bit patterns affine in (x, y) within one exponent: the gradient predictor is exact
        // everywhere but the first row and column.
        let (w, h) = (16usize, 8usize);
        let base = 2.0f32.to_bits();
        let depth: Vec<f32> = (0..w * h)
            .map(|i| f32::from_bits(base + 3 * (i % w) as u32 + 5 * (i / w) as u32))
            .collect();
        let coded = roundtrip(&depth, w, h);
        let n = w * h;
        for y in 1..h {
            for x in 1..w {
                let i = y * w + x;
                let z = [coded[i], coded[n + i], coded[2 * n + i], coded[3 * n + i]];
                assert_eq!(z, [0; 4], "pixel ({x}, {y})");
            }
        }
        // (1, 0): residual +3 -> zigzag 6; (0, 1): +5 -> 10.
        assert_eq!(coded[1], 6);
        assert_eq!(coded[w], 10);
    }

    #[test]
    fn zigzag_orders_small_residuals_first() {
        let pairs = [
            (0u32, 0u32),
            (u32::MAX, 1),
            (1, 2),
            (u32::MAX - 1, 3),
            (2, 4),
        ];
        for (r, z) in pairs {
            assert_eq!(zigzag(r), z);
            assert_eq!(unzigzag(z), r);
        }
    }

    #[test]
    fn a_wrong_length_is_an_error() {
        assert_eq!(
            decode(&[0; 7], 1, 2),
            Err(DepthCodecError::Length {
                got: 7,
                expected: 8,
                width: 1,
                height: 2
            })
        );
    }

    #[test]
    fn millimetres_round_and_mark_missing_as_zero() {
        let mut out = Vec::new();
        millimetres(
            &[1.0004, 1.0006, f32::INFINITY, 70.0, f32::NAN, 0.0],
            &mut out,
        );
        let mm: Vec<u16> = out
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        assert_eq!(mm, [1000, 1001, 0, 65535, 0, 0]);
    }
}
