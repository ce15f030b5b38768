//! Conformance with torchvision.transforms.v2.functional on committed fixtures
//! (tests/fixtures/make_fixtures.py): every pixel within 1 per channel; hue within 1 on at least
//! 99.9% of values and 2 at most.

use depthgen_augment::{RgbImage, ops};
use serde_json::Value;

fn fixtures() -> (Value, Vec<u8>) {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures");
    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{dir}/cases.json")).unwrap())
            .unwrap();
    (meta, std::fs::read(format!("{dir}/cases.bin")).unwrap())
}

fn apply(op: &str, p: &Value, img: &RgbImage) -> RgbImage {
    let f = |k: &str| p[k].as_f64().unwrap();
    let u = |k: &str| p[k].as_u64().unwrap() as u32;
    match op {
        "brightness" => ops::adjust_brightness(img, f("factor")).unwrap(),
        "contrast" => ops::adjust_contrast(img, f("factor")).unwrap(),
        "saturation" => ops::adjust_saturation(img, f("factor")).unwrap(),
        "hue" => ops::adjust_hue(img, f("factor")).unwrap(),
        "gaussian-blur" => {
            ops::gaussian_blur(img, p["kernel"].as_u64().unwrap() as usize, f("sigma")).unwrap()
        }
        "erase" => ops::erase(
            img,
            u("top"),
            u("left"),
            u("height"),
            u("width"),
            [f("value"); 3],
        )
        .unwrap(),
        "grayscale" => ops::rgb_to_grayscale(img),
        other => panic!("unknown op {other}"),
    }
}

#[test]
fn every_op_matches_torchvision() {
    let (meta, blob) = fixtures();
    let cases = meta["cases"].as_array().unwrap();
    assert!(cases.len() >= 100);
    let mut exact = 0usize;
    let mut total = 0usize;
    for case in cases {
        let (w, h) = (
            case["width"].as_u64().unwrap() as u32,
            case["height"].as_u64().unwrap() as u32,
        );
        let n = (w * h * 3) as usize;
        let at = |k: &str| case[k].as_u64().unwrap() as usize;
        let input = RgbImage::new(
            w,
            h,
            blob[at("input_offset")..at("input_offset") + n].to_vec(),
        )
        .unwrap();
        let expected = &blob[at("output_offset")..at("output_offset") + n];
        let op = case["op"].as_str().unwrap();
        let ours = apply(op, &case["params"], &input);
        let diffs: Vec<u8> = ours
            .data
            .iter()
            .zip(expected)
            .map(|(a, b)| a.abs_diff(*b))
            .collect();
        let max = diffs.iter().copied().max().unwrap_or(0);
        let off_by_more = diffs.iter().filter(|&&d| d > 1).count();
        let label = format!("{op} {} on {}", case["params"], case["input"]);
        if op == "hue" {
            assert!(max <= 2, "{label}: max difference {max}");
            assert!(
                off_by_more as f64 <= 0.001 * n as f64,
                "{label}: {off_by_more} values off by 2"
            );
        } else {
            assert!(max <= 1, "{label}: max difference {max}");
        }
        exact += diffs.iter().filter(|&&d| d == 0).count();
        total += n;
    }
    let share = exact as f64 / total as f64;
    eprintln!(
        "torchvision conformance: {} cases, {:.4}% of values identical",
        cases.len(),
        100.0 * share
    );
    assert!(share > 0.99, "only {share} identical");
}
