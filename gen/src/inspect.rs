//! `depthgen inspect`: the pictures of thesis fig. 2.8 (RGB with the collision box and the 4 x 7
//! grid with its values beside the colourised depth), label histograms, and top-down maps of each
//! world with the flown path and the collision.

use std::path::{Path, PathBuf};

use depthgen_datasets::manifest::{Histogram, SequenceRecord};
use depthgen_datasets::viz::{self, Canvas, Rgb};
use depthgen_datasets::{Frame, Manifest};
use depthgen_plot::{self as plot, BarChart, Layout, MapChart, Marker, MarkerShape, Panel, Series};

use crate::GenError;
use crate::config::GenConfig;
use crate::fly::FlyConfig;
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
    let worlds = Worlds::of(&manifest, dir)?;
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
    let (panels, layout) = histograms(&manifest);
    plot::save_png(&hist, &panels, &layout)?;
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
        let Some(world) = worlds.world(&entry.record)? else {
            continue;
        };
        let path_xy: Vec<([f64; 3], f64)> = reader
            .states()?
            .into_iter()
            .map(|(_, s)| (s.p, s.v.iter().map(|v| v * v).sum::<f64>().sqrt()))
            .collect();
        let map = out.join(format!("map-seq-{index:05}.png"));
        let chart = world_map(&world, &path_xy, entry.record.ended_by_contact, index);
        plot::save_png(&map, &[Panel::Map(chart)], &map_layout(&world))?;
        written.push(map);
    }
    Ok(written)
}

/// Where a dataset's worlds come from, to draw its maps.
enum Worlds {
    /// `depthgen gen`: the generator's world settings.
    Generated(Box<GenConfig>),
    /// `depthgen fly --record`: the flights' worlds.
    Recorded(Box<FlyConfig>),
    /// Imported real data: no simulated world.
    None,
}

impl Worlds {
    /// From the manifest's config: a recording names itself (`recorded_by`), imported data has
    /// only imported sequences, anything else must be a generator config.
    fn of(manifest: &Manifest, dir: &Path) -> Result<Self, GenError> {
        let bad = |e: serde_json::Error| {
            GenError::Plan(format!("{}: config in the manifest: {e}", dir.display()))
        };
        if manifest.sequences.iter().all(|s| s.record.import.is_some()) {
            return Ok(Self::None);
        }
        if manifest.config.get("recorded_by").is_some() {
            let fly = manifest.config.get("fly").cloned().unwrap_or_default();
            return Ok(Self::Recorded(Box::new(
                serde_json::from_value(fly).map_err(bad)?,
            )));
        }
        let cfg = serde_json::from_value(manifest.config.clone()).map_err(bad)?;
        Ok(Self::Generated(Box::new(cfg)))
    }

    /// The world of one sequence (None for imported data).
    fn world(&self, record: &SequenceRecord) -> Result<Option<World>, GenError> {
        if record.import.is_some() {
            return Ok(None);
        }
        let family: Family = record.family.parse().map_err(GenError::Plan)?;
        Ok(match self {
            Self::Generated(cfg) => Some(World::generate(record.world_seed, family, &cfg.world)),
            Self::Recorded(fly) if fly.family == family => {
                Some(crate::fly::world_of_seed(fly, record.world_seed))
            }
            Self::Recorded(_) | Self::None => None,
        })
    }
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

/// One histogram panel of the label distributions.
fn histogram_panel(title: &str, x_label: &str, hist: &Histogram) -> Panel {
    Panel::Bar(BarChart {
        title: format!("{title}, {} frames", hist.total()),
        x_label: x_label.into(),
        y_label: "frames".into(),
        edges: hist.edges.clone(),
        counts: hist.counts.clone(),
        colour: plot::BLUE,
        shares: true,
    })
}

/// Histograms of d, speed and c of the whole dataset, side by side.
pub fn histograms(manifest: &Manifest) -> (Vec<Panel>, Layout) {
    let s = &manifest.stats;
    let panels = vec![
        histogram_panel(
            "d: minimum depth in the corridor",
            "lower bin edge (m)",
            &s.distance_m,
        ),
        histogram_panel("forward speed", "lower bin edge (m/s)", &s.speed_mps),
        histogram_panel(
            "c: collision probability",
            "lower bin edge (-)",
            &s.collision_probability,
        ),
    ];
    let layout = Layout {
        panel_width: 600,
        panel_height: 340,
        columns: 3,
    };
    (panels, layout)
}

/// The world from above as a map: floor, obstacles below 1.8 m (darker = taller; lintels and
/// ceilings the drone flies under are left out). Callers add paths and markers.
pub fn obstacle_map(world: &World, title: String) -> MapChart {
    let [lx, ly, lz] = world.size;
    let mut rects = vec![([0.0, 0.0, lx, ly], [240, 240, 232])];
    let mut discs = Vec::new();
    for o in &world.obstacles {
        if o.name.starts_with("ceiling") {
            continue;
        }
        let (bottom, top) = match o.shape {
            Shape::Box { center, half } => (center[2] - half[2], center[2] + half[2]),
            Shape::Cylinder { z_min, z_max, .. } => (z_min, z_max),
        };
        if bottom > 1.8 {
            continue;
        }
        let shade = (180.0 - 130.0 * (top / lz).clamp(0.0, 1.0)) as u8;
        match o.shape {
            Shape::Box { .. } => {
                let fp = o.shape.footprint();
                rects.push(([fp[0], fp[1], fp[2], fp[3]], [shade; 3]));
            }
            Shape::Cylinder { center, radius, .. } => {
                discs.push(([center[0], center[1]], radius, [shade; 3]));
            }
        }
    }
    MapChart {
        title,
        extent: [0.0, lx, 0.0, ly],
        rects,
        discs,
        paths: Vec::new(),
        markers: Vec::new(),
    }
}

/// Top-down map of one sequence: obstacles, the flown path coloured by speed (turbo over
/// 0..3 m/s), start, end or collision.
pub fn world_map(
    world: &World,
    path: &[([f64; 3], f64)],
    collided: bool,
    sequence: u32,
) -> MapChart {
    let [lx, ly, lz] = world.size;
    let mut map = obstacle_map(
        world,
        format!(
            "seq {sequence}: {} {lx:.1} x {ly:.1} x {lz:.1} m, path coloured by speed (0 blue .. 3 m/s red)",
            world.family.name()
        ),
    );
    map.paths.push(Series {
        point_colours: path.iter().map(|(_, v)| viz::turbo(v / 3.0)).collect(),
        ..Series::line(
            "flown path",
            viz::turbo(0.5),
            path.iter().map(|(p, _)| (p[0], p[1])).collect(),
        )
    });
    if let (Some(first), Some(last)) = (path.first(), path.last()) {
        map.markers.push(Marker {
            name: "start".into(),
            at: [first.0[0], first.0[1]],
            colour: plot::GREEN,
            shape: MarkerShape::Square,
        });
        map.markers.push(if collided {
            Marker {
                name: "collision".into(),
                at: [last.0[0], last.0[1]],
                colour: plot::RED,
                shape: MarkerShape::Cross,
            }
        } else {
            Marker {
                name: "end".into(),
                at: [last.0[0], last.0[1]],
                colour: plot::BLUE,
                shape: MarkerShape::Square,
            }
        });
    }
    map
}

/// A map figure sized to the world's aspect (about 900 px on its long side).
pub fn map_layout(world: &World) -> Layout {
    let [lx, ly, _] = world.size;
    let px_per_m = (900.0 / lx.max(ly)).min(80.0);
    Layout {
        panel_width: (lx * px_per_m) as u32 + 120,
        panel_height: (ly * px_per_m) as u32 + 130,
        columns: 1,
    }
}
