//! Random augmentation policies with torchvision's parameter distributions, drawn from a seeded
//! RNG. Each draw returns [`AugmentParams`], which say exactly how a frame was made and replay
//! through [`AugmentParams::apply`].

use rand::Rng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::{AugmentError, RgbImage, ops};

/// The parameters one augmentation was made with (recorded per frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
pub enum AugmentParams {
    GaussianBlur {
        kernel_size: usize,
        sigma: f64,
    },
    /// `value` per channel; a failed search (no region fits) erases nothing, unlike torchvision's
    /// whole-image fallback with value None, which needs normal noise and applies to p = 1 only.
    Erase {
        top: u32,
        left: u32,
        height: u32,
        width: u32,
        value: [f64; 3],
    },
    /// Factors, applied in `order` (0 brightness, 1 contrast, 2 saturation, 3 hue).
    ColorJitter {
        order: [u8; 4],
        brightness: f64,
        contrast: f64,
        saturation: f64,
        hue: f64,
    },
    Grayscale,
    Identity,
}

impl AugmentParams {
    /// Applies the recorded op.
    pub fn apply(&self, img: &RgbImage) -> Result<RgbImage, AugmentError> {
        match *self {
            AugmentParams::GaussianBlur { kernel_size, sigma } => {
                ops::gaussian_blur(img, kernel_size, sigma)
            }
            AugmentParams::Erase {
                top,
                left,
                height,
                width,
                value,
            } => ops::erase(img, top, left, height, width, value),
            AugmentParams::ColorJitter {
                order,
                brightness,
                contrast,
                saturation,
                hue,
            } => {
                let mut out = img.clone();
                for fn_id in order {
                    out = match fn_id {
                        0 => ops::adjust_brightness(&out, brightness)?,
                        1 => ops::adjust_contrast(&out, contrast)?,
                        2 => ops::adjust_saturation(&out, saturation)?,
                        _ => ops::adjust_hue(&out, hue)?,
                    };
                }
                Ok(out)
            }
            AugmentParams::Grayscale => Ok(ops::rgb_to_grayscale(img)),
            AugmentParams::Identity => Ok(img.clone()),
        }
    }
}

/// A random augmentation; the defaults are the thesis' (ch. 2.3.3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
pub enum Policy {
    /// GaussianBlur(kernel_size, sigma ~ U(sigma_min, sigma_max)).
    Blur {
        kernel_size: usize,
        sigma: (f64, f64),
    },
    /// RandomErasing(p, scale, ratio, value): up to ten tries of an area fraction ~ U(scale) and
    /// a log-uniform aspect ratio, as torchvision.
    Erase {
        p: f64,
        scale: (f64, f64),
        ratio: (f64, f64),
        value: f64,
    },
    /// ColorJitter(brightness, contrast, saturation, hue): factors ~ U(1 -+ x) (hue ~ U(-h, h)),
    /// applied in a random permutation.
    Jitter {
        brightness: f64,
        contrast: f64,
        saturation: f64,
        hue: f64,
    },
    /// Grayscale(num_output_channels=3).
    Gray,
}

impl Policy {
    /// GaussianBlur(kernel_size=3, sigma=(0.1, 2.0)).
    pub fn thesis_blur() -> Self {
        Policy::Blur {
            kernel_size: 3,
            sigma: (0.1, 2.0),
        }
    }

    /// RandomErasing(p=1.0, scale=(0.001, 0.01), ratio=(0.3, 3.3), value=0).
    pub fn thesis_erase() -> Self {
        Policy::Erase {
            p: 1.0,
            scale: (0.001, 0.01),
            ratio: (0.3, 3.3),
            value: 0.0,
        }
    }

    /// ColorJitter(brightness=0.2, contrast=0.2, saturation=0.2, hue=0.1).
    pub fn thesis_jitter() -> Self {
        Policy::Jitter {
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            hue: 0.1,
        }
    }

    /// Short name used on the command line and in dataset records.
    pub fn name(&self) -> &'static str {
        match self {
            Policy::Blur { .. } => "blur",
            Policy::Erase { .. } => "erase",
            Policy::Jitter { .. } => "jitter",
            Policy::Gray => "gray",
        }
    }

    /// The thesis policy of a name (`blur`, `erase`, `jitter`, `gray`).
    pub fn by_name(name: &str) -> Option<Self> {
        match name {
            "blur" => Some(Self::thesis_blur()),
            "erase" => Some(Self::thesis_erase()),
            "jitter" => Some(Self::thesis_jitter()),
            "gray" => Some(Policy::Gray),
            _ => None,
        }
    }

    /// Draws the parameters for an image of `width` x `height`.
    pub fn sample(&self, rng: &mut impl Rng, width: u32, height: u32) -> AugmentParams {
        match *self {
            Policy::Blur { kernel_size, sigma } => AugmentParams::GaussianBlur {
                kernel_size,
                sigma: uniform(rng, sigma.0, sigma.1),
            },
            Policy::Erase {
                p,
                scale,
                ratio,
                value,
            } => {
                if rng.random::<f64>() >= p {
                    return AugmentParams::Identity;
                }
                let area = f64::from(width) * f64::from(height);
                let (lr0, lr1) = (ratio.0.ln(), ratio.1.ln());
                for _ in 0..10 {
                    let erase_area = area * uniform(rng, scale.0, scale.1);
                    let aspect = uniform(rng, lr0, lr1).exp();
                    let h = (erase_area * aspect).sqrt().round() as u32;
                    let w = (erase_area / aspect).sqrt().round() as u32;
                    if !(h < height && w < width) {
                        continue;
                    }
                    let top = rng.random_range(0..=height - h);
                    let left = rng.random_range(0..=width - w);
                    return AugmentParams::Erase {
                        top,
                        left,
                        height: h,
                        width: w,
                        value: [value; 3],
                    };
                }
                AugmentParams::Identity
            }
            Policy::Jitter {
                brightness,
                contrast,
                saturation,
                hue,
            } => {
                let mut order = [0u8, 1, 2, 3];
                order.shuffle(rng);
                AugmentParams::ColorJitter {
                    order,
                    brightness: uniform(rng, (1.0 - brightness).max(0.0), 1.0 + brightness),
                    contrast: uniform(rng, (1.0 - contrast).max(0.0), 1.0 + contrast),
                    saturation: uniform(rng, (1.0 - saturation).max(0.0), 1.0 + saturation),
                    hue: uniform(rng, -hue, hue),
                }
            }
            Policy::Gray => AugmentParams::Grayscale,
        }
    }
}

fn uniform(rng: &mut impl Rng, lo: f64, hi: f64) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn erasing_draws_follow_the_scale_and_ratio_ranges() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let policy = Policy::thesis_erase();
        let (w, h) = (960u32, 544u32);
        for _ in 0..2000 {
            let AugmentParams::Erase {
                top,
                left,
                height,
                width,
                value,
            } = policy.sample(&mut rng, w, h)
            else {
                panic!("p = 1 and small areas always fit");
            };
            let frac = f64::from(height * width) / f64::from(w * h);
            assert!((0.0007..0.012).contains(&frac), "area fraction {frac}");
            let ratio = f64::from(height) / f64::from(width);
            assert!((0.25..3.7).contains(&ratio), "ratio {ratio}");
            assert!(top + height <= h && left + width <= w);
            assert_eq!(value, [0.0; 3]);
        }
    }

    #[test]
    fn jitter_factors_and_permutation() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut seen_orders = std::collections::BTreeSet::new();
        for _ in 0..500 {
            let AugmentParams::ColorJitter {
                order,
                brightness,
                contrast,
                saturation,
                hue,
            } = Policy::thesis_jitter().sample(&mut rng, 10, 10)
            else {
                panic!()
            };
            let mut sorted = order;
            sorted.sort_unstable();
            assert_eq!(sorted, [0, 1, 2, 3]);
            seen_orders.insert(order);
            for f in [brightness, contrast, saturation] {
                assert!((0.8..1.2).contains(&f));
            }
            assert!((-0.1..0.1).contains(&hue));
        }
        assert_eq!(seen_orders.len(), 24, "every permutation occurs");
    }

    #[test]
    fn params_round_trip_through_json() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for policy in [
            Policy::thesis_blur(),
            Policy::thesis_erase(),
            Policy::thesis_jitter(),
            Policy::Gray,
        ] {
            let p = policy.sample(&mut rng, 64, 48);
            let back: AugmentParams =
                serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
            assert_eq!(back, p);
        }
    }
}
