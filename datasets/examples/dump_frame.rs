//! Writes frame K of a sequence as `OUT-rgb.png` and `OUT-depth.png` (depth as grey, near = white).
//! `cargo run -p depthgen-datasets --example dump_frame -- seq-00000.mcap 10 /tmp/frame`

use depthgen_datasets::SequenceReader;
use depthgen_datasets::image::{PngLevel, encode_png_rgb};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, path, index, out] = args.as_slice() else {
        return Err("usage: dump_frame SEQ.mcap INDEX OUT_PREFIX".into());
    };
    let mut reader = SequenceReader::open(std::path::Path::new(path))?;
    let frame = reader.frame(index.parse()?)?;
    let mut png = Vec::new();
    encode_png_rgb(
        &frame.rgb,
        frame.width,
        frame.height,
        PngLevel::Balanced,
        &mut png,
    )?;
    std::fs::write(format!("{out}-rgb.png"), &png)?;
    let grey: Vec<u8> = frame
        .depth
        .iter()
        .flat_map(|&d| {
            let v = (255.0 * (1.0 - (d / 10.0).min(1.0))) as u8;
            [v, v, v]
        })
        .collect();
    encode_png_rgb(
        &grey,
        frame.width,
        frame.height,
        PngLevel::Balanced,
        &mut png,
    )?;
    std::fs::write(format!("{out}-depth.png"), &png)?;
    println!("t = {} ns, state = {:?}", frame.time_ns, frame.state);
    Ok(())
}
