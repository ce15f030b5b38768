//! `depthgen inspect`: the pictures of thesis fig. 2.8 (RGB with the collision box and the 4 x 7
//! grid with its values beside the colourised depth), label histograms, and top-down maps of each
//! world with the flown path and the collision.

use std::path::{Path, PathBuf};

use depthgen_datasets::manifest::Histogram;
use depthgen_datasets::viz::{self, Canvas, Rgb};
use depthgen_datasets::{Frame, Manifest};

use crate::GenError;
use crate::config::GenConfig;
use crate::world::{Family, Shape, World};

/// What to draw.
#[derive(Debug, Clone, Default)]
pub struct InspectOptions {
    /// Sequence indices; all when empty.
    pub sequences: Vec<u32>,
    /// Frame range [start, end); when None, `frames_per_sequence` evenly spaced frames.
    pub frames: Option<(usize, usize)>,
    pub frames_per_sequence: usize,
}

const NEAR_M: f64 = 0.1;
const FAR_M: f64 = 10.0;

/// Writes the pictures of `dir` into `out`; returns their paths.
pub fn inspect(dir: &Path, out: &Path, opts: &InspectOptions) -> Result<Vec<PathBuf>, GenError> {
    let manifest = Manifest::read(&dir.join("manifest.json"))?;
    let cfg: GenConfig = serde_json::from_value(manifest.config.clone())
        .map_err(|e| GenError::Plan(format!("{}: config in the manifest: {e}", dir.display())))?;
    let known: Vec<u32> = manifest.sequences.iter().map(|s| s.record.index).collect();
    if let Some(unknown) = opts.sequences.iter().find(|i| !known.contains(i)) {
        return Err(GenError::Plan(format!(
            "--seq {unknown}: {} has no such sequence (it holds {} sequences, indices {}..={})",
            dir.display(),
            known.len(),
            known.iter().min().copied().unwrap_or(0),
            known.iter().max().copied().unwrap_or(0)
        )));
    }
    if opts.frames_per_sequence == 0 {
        return Err(GenError::Plan("--per-sequence must be at least 1".into()));
    }
    std::fs::create_dir_all(out).map_err(|e| GenError::io(out, e))?;
    let mut written = Vec::new();
    let hist = out.join("histograms.png");
    histograms(&manifest).save(&hist)?;
    written.push(hist);
    for entry in &manifest.sequences {
        let index = entry.record.index;
        if !opts.sequences.is_empty() && !opts.sequences.contains(&index) {
            continue;
        }
        let mut reader = entry.open_verified(dir)?;
        let frames: Vec<usize> = match opts.frames {
            Some((a, _)) if a >= reader.len() => {
                return Err(GenError::Plan(format!(
                    "--frames {a}..: sequence {index} has {} frames",
                    reader.len()
                )));
            }
            Some((a, b)) => (a..b.min(reader.len())).collect(),
            None => {
                let n = opts.frames_per_sequence.max(1).min(reader.len());
                (0..n)
                    .map(|k| k * reader.len() / n + reader.len() / (2 * n))
                    .collect()
            }
        };
        for k in frames {
            let frame = reader.frame(k)?;
            let path = out.join(format!("seq-{index:05}-frame-{k:05}.png"));
            frame_panel(&frame, index).save(&path)?;
            written.push(path);
        }
        let family: Family = entry.record.family.parse().map_err(GenError::Plan)?;
        let world = World::generate(entry.record.world_seed, family, &cfg.world);
        let path_xy: Vec<([f64; 3], f64)> = reader
            .states()?
            .into_iter()
            .map(|(_, s)| (s.p, s.v.iter().map(|v| v * v).sum::<f64>().sqrt()))
            .collect();
        let map = out.join(format!("map-seq-{index:05}.png"));
        world_map(&world, &path_xy, entry.record.ended_by_contact, index).save(&map)?;
        written.push(map);
    }
    Ok(written)
}

fn box_colour(c: f64) -> Rgb {
    if c > 0.5 {
        viz::RED
    } else if c > 0.1 {
        viz::YELLOW
    } else {
        viz::GREEN
    }
}

/// RGB with grid and corridor box | depth with colour bar, and a caption (thesis fig. 2.8).
pub fn frame_panel(frame: &Frame, sequence: u32) -> Canvas {
    let (w, h) = (frame.width as usize, frame.height as usize);
    let s = (h as i64 / 272).max(1);
    let bar = 70 * s as usize;
    let caption = 12 * s as usize;
    let mut c = Canvas::new(2 * w + bar, h + caption, [30, 30, 30]);
    c.blit(&frame.rgb, w, h, 0, 0);
    let l = &frame.labels;
    let (rows, cols) = (l.grid_rows as usize, l.grid_cols as usize);
    for r in 1..rows {
        let y = (r * h / rows) as i64;
        for x in 0..w as i64 {
            c.blend(x, y, viz::WHITE, 0.6);
        }
    }
    for k in 1..cols {
        let x = (k * w / cols) as i64;
        for y in 0..h as i64 {
            c.blend(x, y, viz::WHITE, 0.6);
        }
    }
    for (i, g) in l.grid_m.iter().enumerate() {
        let (r, k) = (i / cols, i % cols);
        c.label(
            (k * w / cols) as i64 + 3 * s,
            ((r + 1) * h / rows) as i64 - 10 * s,
            s,
            viz::WHITE,
            &format!("{g:.2}"),
        );
    }
    let [u0, v0, u1, v1] = l.box_px.map(|v| v.round() as i64);
    c.rect(u0, v0, u1, v1, 2 * s, box_colour(l.c));

    // Depth, log-coloured, with a colour bar.
    let mut depth_rgb = Vec::with_capacity(w * h * 3);
    for &d in &frame.depth {
        depth_rgb.extend_from_slice(&viz::depth_colour(f64::from(d), NEAR_M, FAR_M));
    }
    c.blit(&depth_rgb, w, h, w, 0);
    c.rect(u0 + w as i64, v0, u1 + w as i64, v1, 2 * s, viz::WHITE);
    let x0 = (2 * w + 8 * s as usize) as i64;
    for y in 0..h as i64 {
        let t = y as f64 / (h - 1) as f64;
        let d = (NEAR_M.ln() + t * (FAR_M.ln() - NEAR_M.ln())).exp();
        let colour = viz::depth_colour(d, NEAR_M, FAR_M);
        c.fill_rect(x0, y, x0 + 12 * s, y + 1, colour);
    }
    for tick in [0.1, 0.3, 1.0, 3.0, 10.0] {
        let t = (f64::ln(tick) - NEAR_M.ln()) / (FAR_M.ln() - NEAR_M.ln());
        let y = (t * (h - 1) as f64) as i64;
        c.fill_rect(x0 + 12 * s, y, x0 + 16 * s, y + s, viz::WHITE);
        c.text(
            x0 + 18 * s,
            (y - 3 * s).clamp(0, h as i64 - 8 * s),
            s,
            viz::WHITE,
            &format!("{tick}"),
        );
    }
    let ttc = l
        .ttc_s
        .map_or_else(|| "INF".to_string(), |t| format!("{t:.2}S"));
    let text = format!(
        "SEQ {sequence} FRAME {} T={:.2}S  D={:.2}M  TTC={ttc}  C={:.2}  VFWD={:.2}M/S  PITCH={:.1}DEG   DEPTH IN M",
        frame.index,
        frame.time_ns as f64 * 1e-9,
        l.d_m,
        l.c,
        l.forward_speed_mps,
        l.pitch_rad.to_degrees()
    );
    c.text(4 * s, (h + 2 * s as usize) as i64, s, viz::WHITE, &text);
    c
}

fn histogram_panel(c: &mut Canvas, x: i64, y: i64, w: i64, h: i64, title: &str, hist: &Histogram) {
    c.fill_rect(x, y, x + w, y + h, [245, 245, 245]);
    c.text(x + 8, y + 6, 2, viz::BLACK, title);
    let (left, bottom, top) = (x + 50, y + h - 50, y + 34);
    let n = hist.counts.len().max(1) as i64;
    let bar_w = (w - 70) / n;
    let max = hist.counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    let total = hist.total().max(1) as f64;
    for (i, &count) in hist.counts.iter().enumerate() {
        let bx = left + i as i64 * bar_w;
        let bh = ((bottom - top) as f64 * count as f64 / max) as i64;
        c.fill_rect(bx + 2, bottom - bh, bx + bar_w - 2, bottom, viz::BLUE);
        c.text(
            bx + 2,
            bottom - bh - 10,
            1,
            viz::BLACK,
            &format!("{:.0}%", 100.0 * count as f64 / total),
        );
        c.text(bx, bottom + 6, 1, viz::BLACK, &format!("{}", hist.edges[i]));
    }
    c.line(left, bottom, left + n * bar_w, bottom, viz::BLACK);
    c.line(left, bottom, left, top, viz::BLACK);
    c.text(
        left,
        bottom + 22,
        1,
        viz::BLACK,
        &format!("LOWER BIN EDGE, {} FRAMES", hist.total()),
    );
}

/// Histograms of d, speed and c of the whole dataset.
pub fn histograms(manifest: &Manifest) -> Canvas {
    let (w, h) = (560, 320);
    let mut c = Canvas::new(3 * w as usize, h as usize, viz::WHITE);
    let s = &manifest.stats;
    histogram_panel(
        &mut c,
        0,
        0,
        w - 8,
        h,
        "D: MIN DEPTH IN CORRIDOR (M)",
        &s.distance_m,
    );
    histogram_panel(&mut c, w, 0, w - 8, h, "FORWARD SPEED (M/S)", &s.speed_mps);
    histogram_panel(
        &mut c,
        2 * w,
        0,
        w - 8,
        h,
        "C: COLLISION PROBABILITY",
        &s.collision_probability,
    );
    c
}

/// Top-down map: obstacles (darker = taller), the flown path coloured by speed (turbo over
/// 0..3 m/s), start (green), end (blue) or collision (red X), and a 1 m scale bar.
pub fn world_map(world: &World, path: &[([f64; 3], f64)], collided: bool, sequence: u32) -> Canvas {
    let [lx, ly, lz] = world.size;
    let px_per_m = (900.0 / lx.max(ly)).min(80.0);
    let margin = 30.0;
    let (w, h) = (
        (lx * px_per_m + 2.0 * margin) as usize,
        (ly * px_per_m + 2.0 * margin + 30.0) as usize,
    );
    let mut c = Canvas::new(w, h, viz::WHITE);
    let to_px = |x: f64, y: f64| -> (i64, i64) {
        (
            (margin + x * px_per_m) as i64,
            (margin + (ly - y) * px_per_m) as i64,
        )
    };
    let (x0, y0) = to_px(0.0, ly);
    let (x1, y1) = to_px(lx, 0.0);
    c.fill_rect(x0, y0, x1, y1, [235, 235, 225]);
    for o in &world.obstacles {
        if o.name.starts_with("ceiling") {
            continue;
        }
        let (bottom, top) = match o.shape {
            Shape::Box { center, half } => (center[2] - half[2], center[2] + half[2]),
            Shape::Cylinder { z_min, z_max, .. } => (z_min, z_max),
        };
        if bottom > 1.8 {
            // Overhead (lintels): the drone flies under them.
            continue;
        }
        let shade = (200.0 - 150.0 * (top / lz).min(1.0)) as u8;
        match o.shape {
            Shape::Box { .. } => {
                let fp = o.shape.footprint();
                let (ax, ay) = to_px(fp[0], fp[3]);
                let (bx, by) = to_px(fp[2], fp[1]);
                c.fill_rect(ax, ay, bx.max(ax + 1), by.max(ay + 1), [shade; 3]);
            }
            Shape::Cylinder { center, radius, .. } => {
                let (cx, cy) = to_px(center[0], center[1]);
                let r = (radius * px_per_m).max(1.0) as i64;
                for dy in -r..=r {
                    for dx in -r..=r {
                        if dx * dx + dy * dy <= r * r {
                            c.set(cx + dx, cy + dy, [shade; 3]);
                        }
                    }
                }
            }
        }
    }
    for pair in path.windows(2) {
        let (a, b) = (
            to_px(pair[0].0[0], pair[0].0[1]),
            to_px(pair[1].0[0], pair[1].0[1]),
        );
        let colour = viz::turbo(pair[1].1 / 3.0);
        for (ox, oy) in [(0, 0), (1, 0), (0, 1)] {
            c.line(a.0 + ox, a.1 + oy, b.0 + ox, b.1 + oy, colour);
        }
    }
    if let (Some(first), Some(last)) = (path.first(), path.last()) {
        let (sx, sy) = to_px(first.0[0], first.0[1]);
        c.fill_rect(sx - 5, sy - 5, sx + 5, sy + 5, viz::GREEN);
        let (ex, ey) = to_px(last.0[0], last.0[1]);
        if collided {
            for t in -2..=2 {
                c.line(ex - 9, ey - 9 + t, ex + 9, ey + 9 + t, viz::RED);
                c.line(ex - 9, ey + 9 + t, ex + 9, ey - 9 + t, viz::RED);
            }
        } else {
            c.fill_rect(ex - 5, ey - 5, ex + 5, ey + 5, viz::BLUE);
        }
    }
    let (bx, by) = to_px(0.0, 0.0);
    c.fill_rect(bx, by + 8, bx + px_per_m as i64, by + 12, viz::BLACK);
    c.text(bx + px_per_m as i64 + 6, by + 6, 1, viz::BLACK, "1 M");
    c.text(
        bx + px_per_m as i64 + 50,
        by + 6,
        1,
        viz::BLACK,
        &format!(
            "SEQ {sequence} {} {:.1} X {:.1} X {:.1} M  PATH COLOUR = SPEED 0..3 M/S{}",
            world.family.name(),
            lx,
            ly,
            lz,
            if collided { "  X = COLLISION" } else { "" }
        ),
    );
    c
}
