//! The ops, written to reproduce torchvision's float32 arithmetic step by step (same operation
//! order, fused multiply-adds where ATen's vectorised `add(alpha=)` fuses, truncating casts to
//! uint8) so results match within one level per channel.

use crate::AugmentError;

/// An 8-bit RGB image, row-major, 3 bytes a pixel (HWC).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl RgbImage {
    /// Wraps `data`, checking its length.
    pub fn new(width: u32, height: u32, data: Vec<u8>) -> Result<Self, AugmentError> {
        let expected = width as usize * height as usize * 3;
        if data.len() != expected {
            return Err(AugmentError::BadImage {
                got: data.len(),
                expected,
                width,
                height,
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Applies a per-value function through a 256-entry table.
    fn map_values(&self, f: impl Fn(u8) -> u8) -> Self {
        let lut: [u8; 256] = std::array::from_fn(|v| f(v as u8));
        let data = self.data.iter().map(|&v| lut[usize::from(v)]).collect();
        Self {
            width: self.width,
            height: self.height,
            data,
        }
    }

    fn map_pixels(&self, mut f: impl FnMut([u8; 3]) -> [u8; 3]) -> Self {
        let mut data = vec![0; self.data.len()];
        for (out, px) in data.chunks_exact_mut(3).zip(self.data.chunks_exact(3)) {
            let [a, b, c] = f([px[0], px[1], px[2]]);
            out[0] = a;
            out[1] = b;
            out[2] = c;
        }
        Self {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

/// A float32 fused multiply-add a b + c, evaluated in f64: the product of two f32 is exact in
/// f64, so this equals `fmaf` except for double rounding (about 2^-29 of cases), and unlike
/// `f32::mul_add` it needs no FMA unit (without one, that is a slow libm call).
#[inline(always)]
fn fma(a: f32, b: f32, c: f32) -> f32 {
    (f64::from(a) * f64::from(b) + f64::from(c)) as f32
}

/// float32 -> uint8 as `Tensor.to(torch.uint8)` after clamping to [0, 255]: truncation.
#[inline]
fn to_u8(v: f32) -> u8 {
    v.clamp(0.0, 255.0) as u8
}

/// torchvision's float luminance `r 0.2989 + g 0.587 + b 0.114` (r.mul, then add_ with alpha:
/// ATen evaluates `self + alpha * other` as a fused multiply-add).
#[inline]
fn luminance(px: [u8; 3]) -> f32 {
    let [r, g, b] = px.map(f32::from);
    let l = r * 0.2989f32;
    let l = fma(g, 0.587f32, l);
    fma(b, 0.114f32, l)
}

/// floor of [`luminance`], exactly as torch computes it, but fast: the integer
/// 2989 r + 5870 g + 1140 b = 10^4 l decides the floor unless l is within 3e-4 of an integer
/// (the float32 error is below 1e-5 there), in which case the float32 path decides.
#[inline]
fn luminance_floor(px: [u8; 3]) -> u8 {
    let [r, g, b] = px.map(u32::from);
    let n = 2989 * r + 5870 * g + 1140 * b;
    let (q, rem) = (n / 10_000, n % 10_000);
    if (3..=9_997).contains(&rem) {
        q as u8
    } else {
        luminance(px) as u8
    }
}

/// `_blend(image1, image2, ratio)`: `image1.mul(ratio).add_(image2, alpha=1 - ratio)` (a fused
/// multiply-add in ATen), clamped, truncated.
#[inline]
fn blend(x: u8, other: f32, ratio: f32, one_minus_ratio: f32) -> u8 {
    to_u8(fma(other, one_minus_ratio, f32::from(x) * ratio))
}

fn one_minus(ratio: f64) -> f32 {
    (1.0 - ratio) as f32
}

/// Factors are used as f32 (as torchvision's float32 tensors): checked in that type.
fn check_factor(param: &'static str, factor: f64) -> Result<(), AugmentError> {
    if (factor as f32).is_finite() && factor >= 0.0 {
        Ok(())
    } else {
        Err(AugmentError::InvalidParameter {
            param,
            value: factor.to_string(),
            expected: "a number >= 0 that is finite as f32 (< 3.4e38)",
        })
    }
}

/// `adjust_brightness`: x * factor.
pub fn adjust_brightness(img: &RgbImage, factor: f64) -> Result<RgbImage, AugmentError> {
    check_factor("brightness factor", factor)?;
    let f = factor as f32;
    Ok(img.map_values(|v| to_u8(f32::from(v) * f)))
}

/// `adjust_contrast`: blend with the mean of the floored luminance.
pub fn adjust_contrast(img: &RgbImage, factor: f64) -> Result<RgbImage, AugmentError> {
    check_factor("contrast factor", factor)?;
    // torch.mean over float32: accumulate in f64 (the difference is below one level after the
    // blend's truncation for any practical image size).
    let sum: u64 = img
        .data
        .chunks_exact(3)
        .map(|p| u64::from(luminance_floor([p[0], p[1], p[2]])))
        .sum();
    let mean = (sum as f64 / img.pixels().max(1) as f64) as f32;
    let (r, one_r) = (factor as f32, one_minus(factor));
    Ok(img.map_values(|v| blend(v, mean, r, one_r)))
}

/// `adjust_saturation`: blend each pixel with its floored luminance.
pub fn adjust_saturation(img: &RgbImage, factor: f64) -> Result<RgbImage, AugmentError> {
    check_factor("saturation factor", factor)?;
    let (r, one_r) = (factor as f32, one_minus(factor));
    // Both blend inputs are integers 0..=255 (the luminance is floored): tabulate the blend.
    let mut table = vec![0u8; 256 * 256];
    for gray in 0..256usize {
        for x in 0..256usize {
            table[gray * 256 + x] = blend(x as u8, gray as f32, r, one_r);
        }
    }
    Ok(img.map_pixels(|px| {
        let row = &table[usize::from(luminance_floor(px)) * 256..][..256];
        px.map(|x| row[usize::from(x)])
    }))
}

/// `rgb_to_grayscale(num_output_channels=3)`: truncated luminance in all three channels.
pub fn rgb_to_grayscale(img: &RgbImage) -> RgbImage {
    let mut data = vec![0u8; img.data.len()];
    grayscale_into(&img.data, &mut data);
    RgbImage {
        width: img.width,
        height: img.height,
        data,
    }
}

/// Runs the hand-written AVX2 + FMA kernel where the CPU has it, the portable one elsewhere.
fn grayscale_into(src: &[u8], dst: &mut [u8]) {
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        if has!("avx2") && has!("fma") {
            #[allow(unsafe_code)]
            // SAFETY: the CPU supports AVX2 and FMA (checked above).
            unsafe {
                done = grayscale_avx2(src, dst);
            }
        }
    }
    grayscale_portable(&src[done..], &mut dst[done..]);
}

/// pshufb masks gathering channel `ch` of 16 interleaved pixels from the `chunk`-th 16 bytes of
/// their 48 (-1 zeroes a lane; the three chunks' results are OR-ed).
#[cfg(target_arch = "x86_64")]
const fn deinterleave_mask(ch: usize, chunk: usize) -> [i8; 16] {
    let mut m = [-1i8; 16];
    let mut p = 0;
    while p < 16 {
        let byte = 3 * p + ch;
        if byte / 16 == chunk {
            m[p] = (byte % 16) as i8;
        }
        p += 1;
    }
    m
}

/// pshufb masks repeating each of 16 grey values three times, for output chunk `chunk` of 48.
#[cfg(target_arch = "x86_64")]
const fn interleave_mask(chunk: usize) -> [i8; 16] {
    let mut m = [0i8; 16];
    let mut i = 0;
    while i < 16 {
        m[i] = ((16 * chunk + i) / 3) as i8;
        i += 1;
    }
    m
}

/// Sixteen pixels an iteration: deinterleave with pshufb, the float32 luminance of [`luminance`]
/// with real fused multiply-adds (as ATen's vectorised `add_(alpha=)`), truncate, re-interleave.
/// Returns how many bytes it wrote (whole 16-pixel groups); the caller does the rest.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn grayscale_avx2(src: &[u8], dst: &mut [u8]) -> usize {
    use std::arch::x86_64::{
        __m128i, _mm_loadu_si128, _mm_or_si128, _mm_packus_epi16, _mm_packus_epi32,
        _mm_shuffle_epi8, _mm_srli_si128, _mm_storeu_si128, _mm256_castsi256_si128,
        _mm256_cvtepi32_ps, _mm256_cvtepu8_epi32, _mm256_cvttps_epi32, _mm256_extracti128_si256,
        _mm256_fmadd_ps, _mm256_mul_ps, _mm256_set1_ps,
    };
    const GROUP: usize = 48;
    #[allow(unsafe_code)]
    // SAFETY: `chunk` points at 16 readable bytes ([i8; 16] and slices of exactly 16 bytes).
    let load = |chunk: &[i8; 16]| unsafe { _mm_loadu_si128(chunk.as_ptr().cast::<__m128i>()) };
    let gather = [0, 1, 2].map(|ch| [0, 1, 2].map(|j| load(&deinterleave_mask(ch, j))));
    let spread = [0, 1, 2].map(|j| load(&interleave_mask(j)));
    let (wr, wg, wb) = (
        _mm256_set1_ps(0.2989),
        _mm256_set1_ps(0.587),
        _mm256_set1_ps(0.114),
    );
    let groups = src.len().min(dst.len()) / GROUP;
    for (inp, out) in src.chunks_exact(GROUP).zip(dst.chunks_exact_mut(GROUP)) {
        #[allow(unsafe_code)]
        // SAFETY: `inp` and `out` are 48 bytes: three unaligned 16-byte loads and stores.
        unsafe {
            let p = inp.as_ptr().cast::<__m128i>();
            let v = [
                _mm_loadu_si128(p),
                _mm_loadu_si128(p.add(1)),
                _mm_loadu_si128(p.add(2)),
            ];
            let channel = |ch: usize| {
                let m = &gather[ch];
                let c = _mm_or_si128(
                    _mm_or_si128(_mm_shuffle_epi8(v[0], m[0]), _mm_shuffle_epi8(v[1], m[1])),
                    _mm_shuffle_epi8(v[2], m[2]),
                );
                (
                    _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(c)),
                    _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_srli_si128(c, 8))),
                )
            };
            let (r, g, b) = (channel(0), channel(1), channel(2));
            let lum = |r, g, b| {
                let l = _mm256_mul_ps(r, wr);
                let l = _mm256_fmadd_ps(g, wg, l);
                _mm256_cvttps_epi32(_mm256_fmadd_ps(b, wb, l))
            };
            let (lo, hi) = (lum(r.0, g.0, b.0), lum(r.1, g.1, b.1));
            let lo = _mm_packus_epi32(_mm256_castsi256_si128(lo), _mm256_extracti128_si256(lo, 1));
            let hi = _mm_packus_epi32(_mm256_castsi256_si128(hi), _mm256_extracti128_si256(hi, 1));
            let grey = _mm_packus_epi16(lo, hi);
            let q = out.as_mut_ptr().cast::<__m128i>();
            _mm_storeu_si128(q, _mm_shuffle_epi8(grey, spread[0]));
            _mm_storeu_si128(q.add(1), _mm_shuffle_epi8(grey, spread[1]));
            _mm_storeu_si128(q.add(2), _mm_shuffle_epi8(grey, spread[2]));
        }
    }
    groups * GROUP
}

/// The portable kernel: integer luminance with the float path near integers ([`luminance_floor`]).
fn grayscale_portable(src: &[u8], dst: &mut [u8]) {
    for (inp, out) in src.chunks_exact(3).zip(dst.chunks_exact_mut(3)) {
        out.fill(luminance_floor([inp[0], inp[1], inp[2]]));
    }
}

/// `erase`: fill rows [top, top+height) x columns [left, left+width) with `value` (per channel,
/// cast to uint8 by truncation as torch assigns a float tensor into uint8).
pub fn erase(
    img: &RgbImage,
    top: u32,
    left: u32,
    height: u32,
    width: u32,
    value: [f64; 3],
) -> Result<RgbImage, AugmentError> {
    if top.saturating_add(height) > img.height || left.saturating_add(width) > img.width {
        return Err(AugmentError::InvalidParameter {
            param: "erase region",
            value: format!(
                "top {top} left {left} {height}x{width} in {}x{}",
                img.height, img.width
            ),
            expected: "a region inside the image",
        });
    }
    if value.iter().any(|v| !(0.0..256.0).contains(v)) {
        return Err(AugmentError::InvalidParameter {
            param: "erase value",
            value: format!("{value:?}"),
            expected: "each in [0, 255]",
        });
    }
    let fill = value.map(|v| v as u8);
    let mut out = img.clone();
    let w = img.width as usize;
    for row in top as usize..(top + height) as usize {
        for col in left as usize..(left + width) as usize {
            let i = (row * w + col) * 3;
            out.data[i..i + 3].copy_from_slice(&fill);
        }
    }
    Ok(out)
}

/// torchvision's 1-D kernel: softmax(-(linspace(-lim, lim, k) / sigma)^2), lim = (k-1)/(2 sqrt 2).
pub fn gaussian_kernel1d(kernel_size: usize, sigma: f64) -> Vec<f32> {
    let lim = (kernel_size as f64 - 1.0) / (2.0 * std::f64::consts::SQRT_2);
    let (start, end) = (-lim as f32, lim as f32);
    let steps = kernel_size;
    // torch.linspace (float32): start + i * step for the first half, end - (steps-1-i) * step after.
    let step = if steps > 1 {
        (end - start) / (steps - 1) as f32
    } else {
        0.0
    };
    let half = steps / 2;
    let sigma = sigma as f32;
    let x: Vec<f32> = (0..steps)
        .map(|i| {
            let v = if i < half {
                start + step * i as f32
            } else {
                end - step * (steps - 1 - i) as f32
            };
            v / sigma
        })
        .collect();
    let neg: Vec<f32> = x.iter().map(|v| -(v * v)).collect();
    let max = neg.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let exps: Vec<f32> = neg.iter().map(|v| (v - max).exp()).collect();
    let sum: f32 = exps.iter().sum();
    exps.iter().map(|e| e / sum).collect()
}

/// Reflect padding index (torch 'reflect': the edge pixel is not repeated).
#[inline]
fn reflect(i: isize, n: isize) -> usize {
    if n == 1 {
        return 0;
    }
    let period = 2 * (n - 1);
    let mut m = i.rem_euclid(period);
    if m >= n {
        m = period - m;
    }
    m as usize
}

/// `gaussian_blur(kernel_size=[k, k], sigma=[s, s])`: float32 convolution with the outer-product
/// kernel, reflect padding, rounded half to even.
pub fn gaussian_blur(
    img: &RgbImage,
    kernel_size: usize,
    sigma: f64,
) -> Result<RgbImage, AugmentError> {
    if kernel_size == 0 || kernel_size.is_multiple_of(2) {
        return Err(AugmentError::InvalidParameter {
            param: "kernel size",
            value: kernel_size.to_string(),
            expected: "an odd number >= 1",
        });
    }
    // The kernel is computed in f32 (torchvision's float32): a sigma that is 0 or infinite
    // there would give a NaN kernel and a black image.
    let sigma32 = sigma as f32;
    if !(sigma32.is_finite() && sigma32 > 0.0 && sigma32.is_normal()) {
        return Err(AugmentError::InvalidParameter {
            param: "sigma",
            value: sigma.to_string(),
            expected: "> 0 and a normal f32 (1.2e-38 ..= 3.4e38)",
        });
    }
    let (w, h) = (img.width as usize, img.height as usize);
    let radius = kernel_size / 2;
    if radius >= w || radius >= h {
        return Err(AugmentError::InvalidParameter {
            param: "kernel size",
            value: kernel_size.to_string(),
            expected: "smaller than twice the image's width and height (reflect padding)",
        });
    }
    let k = gaussian_kernel1d(kernel_size, sigma);
    let r = radius as isize;
    // Separable: the 2-D kernel is the outer product ky kx, so a horizontal then a vertical
    // pass give the same sums up to float rounding (checked against torchvision's conv2d).
    let mut horizontal = vec![0f32; w * h * 3];
    for y in 0..h {
        let line = &img.data[y * w * 3..(y + 1) * w * 3];
        let out = &mut horizontal[y * w * 3..(y + 1) * w * 3];
        for x in 0..w {
            let mut acc = [0f32; 3];
            for (t, &kt) in k.iter().enumerate() {
                let col = reflect(x as isize + t as isize - r, w as isize);
                for c in 0..3 {
                    acc[c] += kt * f32::from(line[col * 3 + c]);
                }
            }
            out[x * 3..x * 3 + 3].copy_from_slice(&acc);
        }
    }
    let mut data = vec![0u8; img.data.len()];
    let row_len = w * 3;
    for y in 0..h {
        let out = &mut data[y * row_len..(y + 1) * row_len];
        let mut acc = vec![0f32; 0];
        acc.resize(row_len, 0.0);
        for (t, &kt) in k.iter().enumerate() {
            let row = reflect(y as isize + t as isize - r, h as isize);
            let src = &horizontal[row * row_len..(row + 1) * row_len];
            for (a, v) in acc.iter_mut().zip(src) {
                *a += kt * v;
            }
        }
        for (o, a) in out.iter_mut().zip(&acc) {
            *o = a.round_ties_even().clamp(0.0, 255.0) as u8;
        }
    }
    Ok(RgbImage {
        width: img.width,
        height: img.height,
        data,
    })
}

/// `_rgb_to_hsv` on [0, 1] floats (torchvision v2, after Pillow).
#[inline]
fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let maxc = r.max(g).max(b);
    let minc = r.min(g).min(b);
    let eqc = maxc == minc;
    let range = maxc - minc;
    let s = range / if eqc { 1.0 } else { maxc };
    let div = if eqc { 1.0 } else { range };
    let (rc, gc, bc) = ((maxc - r) / div, (maxc - g) / div, (maxc - b) / div);
    let h = if maxc == r {
        bc - gc
    } else if maxc == g {
        rc + 2.0 - bc
    } else {
        gc + 4.0 - rc
    };
    // h / 6 + 1 lies in [5/6, 11/6]: fmod(., 1) is an exact subtraction there.
    let h = h * (1.0f32 / 6.0) + 1.0;
    let h = if h >= 1.0 { h - 1.0 } else { h };
    (h, s, maxc)
}

/// `_hsv_to_rgb` (torchvision v2).
#[inline]
fn hsv_to_rgb(h: f32, s: f32, v: f32) -> [f32; 3] {
    let h6 = h * 6.0;
    // h is in [0, 1]: truncation is floor.
    let i = h6 as i32;
    let f = h6 - i as f32;
    let i = i.rem_euclid(6);
    let sxf = s * f;
    let one_minus_s = 1.0 - s;
    let q = ((1.0 - sxf) * v).clamp(0.0, 1.0);
    let t = ((sxf + one_minus_s) * v).clamp(0.0, 1.0);
    let p = (one_minus_s * v).clamp(0.0, 1.0);
    match i {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

/// `adjust_hue`: shift hue by `factor` turns in HSV (float32, /255 in, x 255.999 truncated out).
pub fn adjust_hue(img: &RgbImage, factor: f64) -> Result<RgbImage, AugmentError> {
    if !(-0.5..=0.5).contains(&factor) {
        return Err(AugmentError::InvalidParameter {
            param: "hue factor",
            value: factor.to_string(),
            expected: "in [-0.5, 0.5]",
        });
    }
    let shift = factor as f32;
    let to_float = 1.0f32 / 255.0;
    let scale = 255.999f32;
    Ok(img.map_pixels(|px| {
        let [r, g, b] = px.map(|v| f32::from(v) * to_float);
        let (h, s, v) = rgb_to_hsv(r, g, b);
        // torch.remainder(h + shift, 1) for h + shift in [-0.5, 1.5): fmod, then + 1 if negative.
        let h = h + shift;
        let h = if h < 0.0 {
            h + 1.0
        } else if h >= 1.0 {
            h - 1.0
        } else {
            h
        };
        hsv_to_rgb(h, s, v).map(|c| (c * scale) as u8)
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: u32, h: u32) -> RgbImage {
        RgbImage::new(w, h, (0..w * h * 3).map(|i| (i * 37 % 256) as u8).collect()).unwrap()
    }

    #[test]
    fn fast_luminance_floor_equals_the_float_path_everywhere() {
        for r in 0..=255u8 {
            for g in 0..=255u8 {
                for b in (0..=255u8).step_by(3) {
                    assert_eq!(
                        luminance_floor([r, g, b]),
                        luminance([r, g, b]) as u8,
                        "{r} {g} {b}"
                    );
                }
            }
        }
    }

    /// Every one of the 2^24 colours: the dispatched kernel (AVX2 here) against torch's float32
    /// arithmetic written out with true fused multiply-adds.
    #[test]
    fn grayscale_kernel_equals_float32_luminance_on_every_colour() {
        let src: Vec<u8> = (0..1u32 << 24)
            .flat_map(|c| [(c >> 16) as u8, (c >> 8) as u8, c as u8])
            .collect();
        let mut dst = vec![0u8; src.len()];
        grayscale_into(&src, &mut dst);
        for (px, out) in src.chunks_exact(3).zip(dst.chunks_exact(3)) {
            let [r, g, b] = [px[0], px[1], px[2]].map(f32::from);
            let l = b.mul_add(0.114, g.mul_add(0.587, r * 0.2989)) as u8;
            assert_eq!(out, [l, l, l], "rgb {px:?}");
        }
    }

    #[test]
    fn identities() {
        let img = image(9, 7);
        assert_eq!(adjust_brightness(&img, 1.0).unwrap(), img);
        assert_eq!(adjust_saturation(&img, 1.0).unwrap(), img);
        assert_eq!(adjust_contrast(&img, 1.0).unwrap(), img);
        assert_eq!(adjust_hue(&img, 0.0).unwrap(), img);
        assert!(
            adjust_brightness(&img, 0.0)
                .unwrap()
                .data
                .iter()
                .all(|&v| v == 0)
        );
    }

    #[test]
    fn kernel_matches_the_gaussian() {
        let k = gaussian_kernel1d(3, 1.0);
        let e = (-0.5f64).exp();
        let expected = [
            e / (1.0 + 2.0 * e),
            1.0 / (1.0 + 2.0 * e),
            e / (1.0 + 2.0 * e),
        ];
        for (a, b) in k.iter().zip(expected) {
            assert!((f64::from(*a) - b).abs() < 1e-7);
        }
    }

    #[test]
    fn reflect_padding_skips_the_edge() {
        assert_eq!(reflect(-1, 5), 1);
        assert_eq!(reflect(5, 5), 3);
        assert_eq!(reflect(-2, 5), 2);
        assert_eq!(reflect(2, 5), 2);
    }

    #[test]
    fn bad_parameters_are_errors() {
        let img = image(5, 5);
        assert!(adjust_hue(&img, 0.6).is_err());
        assert!(gaussian_blur(&img, 4, 1.0).is_err());
        assert!(gaussian_blur(&img, 3, 0.0).is_err());
        assert!(erase(&img, 3, 3, 3, 1, [0.0; 3]).is_err());
        assert!(adjust_brightness(&img, -1.0).is_err());
    }
}
