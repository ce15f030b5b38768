//! Real frames seen through another pinhole camera (the same optical centre and axes): a
//! sensor's frames resampled to a generated dataset's camera, so the two train together. Colour
//! is sampled bilinearly at each target pixel's centre; depth (z along the shared optical axis,
//! unchanged by the resampling) is the minimum over the source pixels whose centres fall in the
//! target pixel's footprint, so a cell's minimum, the label, survives the downscale.

use depthgen_deploy::PinholeCamera;

use super::RgbdFrame;

/// The source pixel range `[lo, hi)` whose centres fall in the target pixel `i`'s footprint on
/// one axis (`f`, `c` of each camera), at least the pixel under the target centre.
fn footprint(i: usize, target: (f64, f64), source: (f64, f64), size: usize) -> (usize, usize) {
    let to_source = |t: f64| (t - target.1) / target.0 * source.0 + source.1;
    let (a, b) = (to_source(i as f64), to_source(i as f64 + 1.0));
    let centre = to_source(i as f64 + 0.5).floor();
    // Centres k + 0.5 in [a, b): k from ceil(a - 0.5) to ceil(b - 0.5).
    let mut lo = (a - 0.5).ceil();
    let mut hi = (b - 0.5).ceil();
    if hi <= lo {
        (lo, hi) = (centre, centre + 1.0);
    }
    let clamp = |v: f64| v.clamp(0.0, size as f64) as usize;
    (clamp(lo), clamp(hi))
}

/// Whether every target pixel's centre projects inside the source image (the target's field of
/// view lies within the source's).
pub fn covers(source: &PinholeCamera, target: &PinholeCamera) -> bool {
    let inside = |t: f64, tf: f64, tc: f64, sf: f64, sc: f64, size: u32| {
        let s = (t - tc) / tf * sf + sc;
        (0.0..=f64::from(size)).contains(&s)
    };
    [0.5, f64::from(target.width) - 0.5]
        .iter()
        .all(|&u| inside(u, target.fx, target.cx, source.fx, source.cx, source.width))
        && [0.5, f64::from(target.height) - 0.5]
            .iter()
            .all(|&v| inside(v, target.fy, target.cy, source.fy, source.cy, source.height))
}

/// `frame` (seen by `source`) as `target` sees it.
pub fn resample(frame: &RgbdFrame, source: &PinholeCamera, target: &PinholeCamera) -> RgbdFrame {
    let (tw, th) = (target.width as usize, target.height as usize);
    let (sw, sh) = (frame.width, frame.height);
    let cols: Vec<(usize, usize)> = (0..tw)
        .map(|u| footprint(u, (target.fx, target.cx), (source.fx, source.cx), sw))
        .collect();
    let mut rgb = Vec::with_capacity(tw * th * 3);
    let mut depth = Vec::with_capacity(tw * th);
    for v in 0..th {
        let (r0, r1) = footprint(v, (target.fy, target.cy), (source.fy, source.cy), sh);
        let ys = (v as f64 + 0.5 - target.cy) / target.fy * source.fy + source.cy - 0.5;
        for (u, &(c0, c1)) in cols.iter().enumerate() {
            let xs = (u as f64 + 0.5 - target.cx) / target.fx * source.fx + source.cx - 0.5;
            rgb.extend_from_slice(&bilinear(frame, xs, ys));
            let mut z = f32::INFINITY;
            for r in r0..r1 {
                for &d in &frame.depth[r * sw + c0..r * sw + c1] {
                    z = z.min(d);
                }
            }
            depth.push(z);
        }
    }
    RgbdFrame {
        width: tw,
        height: th,
        rgb,
        depth,
        motion: frame.motion,
    }
}

/// The colour at continuous pixel coordinates (x, y) (pixel centres at integers here), edges
/// clamped.
fn bilinear(frame: &RgbdFrame, x: f64, y: f64) -> [u8; 3] {
    let (w, h) = (frame.width, frame.height);
    let x = x.clamp(0.0, (w - 1) as f64);
    let y = y.clamp(0.0, (h - 1) as f64);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let px = |x: usize, y: usize, c: usize| f64::from(frame.rgb[(y * w + x) * 3 + c]);
    std::array::from_fn(|c| {
        let top = px(x0, y0, c) * (1.0 - fx) + px(x1, y0, c) * fx;
        let bottom = px(x0, y1, c) * (1.0 - fx) + px(x1, y1, c) * fx;
        (top * (1.0 - fy) + bottom * fy).round().clamp(0.0, 255.0) as u8
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(width: u32, height: u32, f: f64) -> PinholeCamera {
        PinholeCamera {
            width,
            height,
            fx: f,
            fy: f,
            cx: f64::from(width) / 2.0,
            cy: f64::from(height) / 2.0,
        }
    }

    fn frame(w: usize, h: usize, depth: impl Fn(usize, usize) -> f32) -> RgbdFrame {
        RgbdFrame {
            width: w,
            height: h,
            rgb: (0..w * h)
                .flat_map(|i| [(i % w) as u8, (i / w) as u8, 7])
                .collect(),
            depth: (0..w * h).map(|i| depth(i % w, i / w)).collect(),
            motion: None,
        }
    }

    #[test]
    fn halving_the_size_and_focal_length_min_pools_two_by_two() {
        let (source, target) = (camera(8, 4, 8.0), camera(4, 2, 4.0));
        let f = frame(8, 4, |x, y| (10 * y + x) as f32 + 1.0);
        let out = resample(&f, &source, &target);
        assert_eq!((out.width, out.height), (4, 2));
        // Target pixel (1, 1) covers source columns 2..4 and rows 2..4: min at (2, 2).
        assert_eq!(out.depth[4 + 1], 23.0);
        assert_eq!(out.depth[0], 1.0);
        // Colour at the target centre (1.5, 0.5) is the source's (3.0, 1.0) - 0.5: between
        // columns 2 and 3, rows 0 and 1: the red channel is x, the green y.
        assert_eq!(&out.rgb[3..5], &[3, 1]);
    }

    #[test]
    fn a_centred_crop_at_the_same_focal_length_copies_the_pixels() {
        let (source, target) = (camera(8, 6, 5.0), camera(4, 2, 5.0));
        let f = frame(8, 6, |x, y| (10 * y + x) as f32);
        let out = resample(&f, &source, &target);
        // Target column 0 is source column 2, target row 0 is source row 2.
        assert_eq!(
            out.depth,
            vec![22.0, 23.0, 24.0, 25.0, 32.0, 33.0, 34.0, 35.0]
        );
        assert_eq!(&out.rgb[..3], &[2, 2, 7]);
        assert!(covers(&source, &target));
        assert!(
            !covers(&target, &source),
            "a wider view is not inside a narrower one"
        );
    }

    #[test]
    fn holes_stay_holes_only_where_the_whole_footprint_is_empty() {
        let (source, target) = (camera(4, 2, 4.0), camera(2, 1, 2.0));
        let f = frame(4, 2, |x, _| {
            if x < 2 {
                f32::INFINITY
            } else if x == 2 {
                3.0
            } else {
                f32::INFINITY
            }
        });
        let out = resample(&f, &source, &target);
        assert_eq!(out.depth, vec![f32::INFINITY, 3.0]);
    }
}
