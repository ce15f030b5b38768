use std::fmt::Write as _;

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::config::WorldConfig;

/// A family of procedural indoor worlds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Family {
    /// A long narrow hall with doorways, side boxes, pillars and thin poles.
    Corridor,
    /// A room (sometimes split by a partition with a door) with tables, shelves, boxes, poles.
    Room,
    /// A tall hall with shelf rows, a pillar grid, box piles and poles.
    Warehouse,
    /// A flight-test obstacle field: a long hall with poles and boxes of 0.2-0.5 m radius placed
    /// by Poisson-disc sampling (after the NTNU rmf_gz benchmark), a clear start and goal.
    Forest,
}

/// Settings of the forest family.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ForestConfig {
    /// Smallest distance between obstacle centres, m (1.5-3 in the benchmark).
    pub spacing_m: f64,
    /// Hall length and width, m.
    pub length_m: f64,
    pub width_m: f64,
    /// Obstacle-free depth at the start (x < clear_start_m) and the end, m.
    pub clear_start_m: f64,
    pub clear_end_m: f64,
}

impl Default for ForestConfig {
    fn default() -> Self {
        Self {
            spacing_m: 2.0,
            length_m: 28.0,
            width_m: 10.0,
            clear_start_m: 4.0,
            clear_end_m: 4.0,
        }
    }
}

impl Family {
    pub const ALL: [Family; 4] = [
        Family::Corridor,
        Family::Room,
        Family::Warehouse,
        Family::Forest,
    ];

    /// Lowercase name, as in configs and manifests.
    pub fn name(self) -> &'static str {
        match self {
            Family::Corridor => "corridor",
            Family::Room => "room",
            Family::Warehouse => "warehouse",
            Family::Forest => "forest",
        }
    }
}

impl std::str::FromStr for Family {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Family::ALL
            .into_iter()
            .find(|f| f.name() == s)
            .ok_or_else(|| {
                format!("unknown world family '{s}' (expected corridor, room, warehouse or forest)")
            })
    }
}

/// Geometry of one static obstacle (axis-aligned box or vertical cylinder).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Box {
        center: [f64; 3],
        half: [f64; 3],
    },
    Cylinder {
        center: [f64; 2],
        radius: f64,
        z_min: f64,
        z_max: f64,
    },
}

impl Shape {
    /// Signed distance from `p` to the surface (negative inside).
    pub fn sdf(&self, p: [f64; 3]) -> f64 {
        match *self {
            Shape::Box { center, half } => {
                let q: [f64; 3] = std::array::from_fn(|i| (p[i] - center[i]).abs() - half[i]);
                let outside = q.iter().map(|v| v.max(0.0).powi(2)).sum::<f64>().sqrt();
                let inside = q[0].max(q[1]).max(q[2]).min(0.0);
                outside + inside
            }
            Shape::Cylinder {
                center,
                radius,
                z_min,
                z_max,
            } => {
                let d_xy = (p[0] - center[0]).hypot(p[1] - center[1]) - radius;
                let z_mid = 0.5 * (z_min + z_max);
                let d_z = (p[2] - z_mid).abs() - 0.5 * (z_max - z_min);
                let outside = d_xy.max(0.0).hypot(d_z.max(0.0));
                outside + d_xy.max(d_z).min(0.0)
            }
        }
    }

    /// Floor footprint as (x_min, y_min, x_max, y_max).
    pub fn footprint(&self) -> [f64; 4] {
        match *self {
            Shape::Box { center, half } => [
                center[0] - half[0],
                center[1] - half[1],
                center[0] + half[0],
                center[1] + half[1],
            ],
            Shape::Cylinder { center, radius, .. } => [
                center[0] - radius,
                center[1] - radius,
                center[0] + radius,
                center[1] + radius,
            ],
        }
    }
}

/// A named static geom with its material.
#[derive(Debug, Clone, PartialEq)]
pub struct Obstacle {
    pub name: String,
    pub shape: Shape,
    pub material: usize,
}

/// A material with a MuJoCo builtin texture.
#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    pub builtin: &'static str,
    pub rgb1: [f64; 3],
    pub rgb2: [f64; 3],
    pub mark_rgb: [f64; 3],
    pub random: f64,
    pub texrepeat: [f64; 2],
    pub specular: f64,
}

/// A spot light on the ceiling.
#[derive(Debug, Clone, PartialEq)]
pub struct Light {
    pub pos: [f64; 3],
    pub diffuse: f64,
}

/// A procedural indoor world: a closed box of `size` (x, y, height) with obstacles inside.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    pub seed: u64,
    pub family: Family,
    pub size: [f64; 3],
    /// Walls, ceiling and obstacles (the floor is the plane z = 0).
    pub obstacles: Vec<Obstacle>,
    pub materials: Vec<Material>,
    pub floor_material: Material,
    pub lights: Vec<Light>,
    pub headlight_ambient: f64,
    pub headlight_diffuse: f64,
}

const WALL: f64 = 0.1; // half thickness of walls and ceiling

struct Builder {
    rng: ChaCha8Rng,
    world: World,
    /// Footprints that clutter must keep clear of (inflated when tested).
    keep_clear: Vec<[f64; 4]>,
    clutter: f64,
}

impl Builder {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        if hi <= lo {
            lo
        } else {
            self.rng.random_range(lo..hi)
        }
    }

    fn material(&mut self) -> usize {
        self.rng.random_range(0..self.world.materials.len())
    }

    fn push(&mut self, kind: &str, shape: Shape, material: usize) {
        let name = format!("{kind}{}", self.world.obstacles.len());
        self.world.obstacles.push(Obstacle {
            name,
            shape,
            material,
        });
    }

    fn push_box(&mut self, kind: &str, center: [f64; 3], half: [f64; 3], material: usize) {
        self.push(kind, Shape::Box { center, half }, material);
    }

    /// True when `fp`, inflated by `gap`, overlaps nothing kept clear.
    fn fits(&self, fp: [f64; 4], gap: f64) -> bool {
        let [lx, ly, _] = self.world.size;
        if fp[0] < 0.0 || fp[1] < 0.0 || fp[2] > lx || fp[3] > ly {
            return false;
        }
        self.keep_clear.iter().all(|o| {
            fp[2] + gap <= o[0] || o[2] + gap <= fp[0] || fp[3] + gap <= o[1] || o[3] + gap <= fp[1]
        })
    }

    /// Places an obstacle of footprint half sizes (hx, hy) somewhere free; returns its centre.
    fn place(&mut self, hx: f64, hy: f64, margin_to_walls: f64, gap: f64) -> Option<[f64; 2]> {
        let [lx, ly, _] = self.world.size;
        for _ in 0..40 {
            let x = self.uniform(hx + margin_to_walls, lx - hx - margin_to_walls);
            let y = self.uniform(hy + margin_to_walls, ly - hy - margin_to_walls);
            let fp = [x - hx, y - hy, x + hx, y + hy];
            if self.fits(fp, gap) {
                self.keep_clear.push(fp);
                return Some([x, y]);
            }
        }
        None
    }

    fn count(&mut self, per_m2: f64) -> usize {
        let [lx, ly, _] = self.world.size;
        let mean = per_m2 * lx * ly * self.clutter;
        let jitter = self.uniform(0.7, 1.3);
        (mean * jitter).round() as usize
    }

    fn shell(&mut self) {
        let [lx, ly, h] = self.world.size;
        let wall = self.material();
        let ceiling = self.material();
        let walls = [
            (
                [lx / 2.0, -WALL, h / 2.0],
                [lx / 2.0 + 2.0 * WALL, WALL, h / 2.0],
            ),
            (
                [lx / 2.0, ly + WALL, h / 2.0],
                [lx / 2.0 + 2.0 * WALL, WALL, h / 2.0],
            ),
            (
                [-WALL, ly / 2.0, h / 2.0],
                [WALL, ly / 2.0 + 2.0 * WALL, h / 2.0],
            ),
            (
                [lx + WALL, ly / 2.0, h / 2.0],
                [WALL, ly / 2.0 + 2.0 * WALL, h / 2.0],
            ),
        ];
        for (center, half) in walls {
            self.push_box("wall", center, half, wall);
        }
        self.push_box(
            "ceiling",
            [lx / 2.0, ly / 2.0, h + WALL],
            [lx / 2.0 + 2.0 * WALL, ly / 2.0 + 2.0 * WALL, WALL],
            ceiling,
        );
    }

    /// A wall across x = `x` (spanning y) with a door gap; the gap area is kept clear.
    fn cross_wall_with_door(&mut self, x: f64) {
        let [_, ly, h] = self.world.size;
        let material = self.material();
        let door_w = self.uniform(1.0, 1.6).min(ly - 0.4);
        let door_h = self.uniform(2.0, 2.3).min(h - 0.3);
        let y0 = self.uniform(0.2, ly - door_w - 0.2);
        let y1 = y0 + door_w;
        if y0 > 0.0 {
            self.push_box(
                "doorwall",
                [x, y0 / 2.0, h / 2.0],
                [WALL, y0 / 2.0, h / 2.0],
                material,
            );
        }
        if y1 < ly {
            self.push_box(
                "doorwall",
                [x, (y1 + ly) / 2.0, h / 2.0],
                [WALL, (ly - y1) / 2.0, h / 2.0],
                material,
            );
        }
        self.push_box(
            "lintel",
            [x, (y0 + y1) / 2.0, (door_h + h) / 2.0],
            [WALL, door_w / 2.0, (h - door_h) / 2.0],
            material,
        );
        // The wall itself and a flight lane through the door stay clear of clutter.
        self.keep_clear.push([x - WALL, 0.0, x + WALL, y0]);
        self.keep_clear.push([x - WALL, y1, x + WALL, ly]);
        self.keep_clear.push([x - 1.2, y0, x + 1.2, y1]);
    }

    fn pole(&mut self) {
        let h = self.world.size[2];
        let r = self.uniform(0.015, 0.05);
        if let Some([x, y]) = self.place(r, r, 0.4, 0.8) {
            let m = self.material();
            self.push(
                "pole",
                Shape::Cylinder {
                    center: [x, y],
                    radius: r,
                    z_min: 0.0,
                    z_max: h,
                },
                m,
            );
        }
    }

    fn pillar(&mut self, square: bool) {
        let h = self.world.size[2];
        let r = self.uniform(0.12, 0.35);
        if let Some([x, y]) = self.place(r, r, 0.0, 0.9) {
            let m = self.material();
            if square {
                self.push_box("pillar", [x, y, h / 2.0], [r, r, h / 2.0], m);
            } else {
                self.push(
                    "pillar",
                    Shape::Cylinder {
                        center: [x, y],
                        radius: r,
                        z_min: 0.0,
                        z_max: h,
                    },
                    m,
                );
            }
        }
    }

    fn boxes(&mut self) {
        let hx = self.uniform(0.15, 0.6);
        let hy = self.uniform(0.15, 0.6);
        if let Some([x, y]) = self.place(hx, hy, 0.0, 0.9) {
            let levels = self.rng.random_range(1..=3);
            let mut z = 0.0;
            for _ in 0..levels {
                let hz = self.uniform(0.15, 0.5);
                let shrink = self.uniform(0.6, 1.0);
                let m = self.material();
                self.push_box("box", [x, y, z + hz], [hx * shrink, hy * shrink, hz], m);
                z += 2.0 * hz;
            }
        }
    }

    fn table(&mut self) {
        let hx = self.uniform(0.4, 0.9);
        let hy = self.uniform(0.3, 0.5);
        let top = self.uniform(0.7, 0.78);
        if let Some([x, y]) = self.place(hx, hy, 0.0, 0.9) {
            let m = self.material();
            self.push_box("table", [x, y, top - 0.02], [hx, hy, 0.02], m);
            let leg = 0.025;
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                self.push_box(
                    "tableleg",
                    [x + sx * (hx - leg), y + sy * (hy - leg), (top - 0.04) / 2.0],
                    [leg, leg, (top - 0.04) / 2.0],
                    m,
                );
            }
        }
    }

    /// A shelf against a side wall (y = 0 or y = ly): a cabinet with open levels.
    fn wall_shelf(&mut self) {
        let [lx, ly, h] = self.world.size;
        let hx = self.uniform(0.4, 1.0);
        let depth = self.uniform(0.15, 0.25);
        let height = self.uniform(1.2, 2.2).min(h - 0.2);
        let x = self.uniform(hx + 0.1, lx - hx - 0.1);
        let y = if self.rng.random_bool(0.5) {
            depth
        } else {
            ly - depth
        };
        let fp = [x - hx, y - depth, x + hx, y + depth];
        if !self.fits(fp, 0.3) {
            return;
        }
        self.keep_clear.push(fp);
        self.shelf_unit([x, y], [hx, depth], height);
    }

    /// Side panels, back, top and planks of a shelf unit.
    fn shelf_unit(&mut self, c: [f64; 2], half: [f64; 2], height: f64) {
        let m = self.material();
        let t = 0.02;
        let [hx, hy] = half;
        let (long_x, n_levels) = (hx >= hy, self.rng.random_range(3..=5));
        // Back panel along the long side, side panels at the short ends.
        if long_x {
            self.push_box(
                "shelf",
                [c[0], c[1], height / 2.0],
                [hx, t, height / 2.0],
                m,
            );
            for s in [-1.0, 1.0] {
                self.push_box(
                    "shelf",
                    [c[0] + s * (hx - t), c[1], height / 2.0],
                    [t, hy, height / 2.0],
                    m,
                );
            }
        } else {
            self.push_box(
                "shelf",
                [c[0], c[1], height / 2.0],
                [t, hy, height / 2.0],
                m,
            );
            for s in [-1.0, 1.0] {
                self.push_box(
                    "shelf",
                    [c[0], c[1] + s * (hy - t), height / 2.0],
                    [hx, t, height / 2.0],
                    m,
                );
            }
        }
        for level in 0..=n_levels {
            let z = (height - t) * f64::from(level) / f64::from(n_levels) + t;
            self.push_box("shelf", [c[0], c[1], z], [hx, hy, t], m);
            // Goods on the plank below the top.
            if level < n_levels && self.rng.random_bool(0.7) {
                let gh = self.uniform(0.05, 0.8 * (height / f64::from(n_levels)) / 2.0);
                let gx = self.uniform(0.1, hx);
                let gy = self.uniform(0.05, hy);
                let mg = self.material();
                let gcx = c[0] + self.uniform(-hx + gx, hx - gx);
                let gcy = c[1] + self.uniform(-hy + gy, hy - gy);
                self.push_box(
                    "goods",
                    [gcx, gcy, z + t + gh],
                    [gx * 0.8, gy * 0.8, gh],
                    mg,
                );
            }
        }
    }

    fn corridor(&mut self) {
        let [lx, _, _] = self.world.size;
        let mut x = self.uniform(3.0, 6.0);
        while x < lx - 2.5 {
            if self.rng.random_bool(0.6) {
                self.cross_wall_with_door(x);
            }
            x += self.uniform(4.0, 8.0);
        }
        for _ in 0..self.count(0.12) {
            match self.rng.random_range(0..4) {
                0 => self.pole(),
                1 => {
                    let square = self.rng.random_bool(0.5);
                    self.pillar(square);
                }
                2 => self.wall_shelf(),
                _ => self.boxes(),
            }
        }
    }

    fn room(&mut self) {
        let [lx, _, _] = self.world.size;
        if lx > 8.0 && self.rng.random_bool(0.5) {
            let x = self.uniform(0.35 * lx, 0.65 * lx);
            self.cross_wall_with_door(x);
        }
        for _ in 0..self.count(0.08) {
            match self.rng.random_range(0..6) {
                0 => self.pole(),
                1 => {
                    let square = self.rng.random_bool(0.3);
                    self.pillar(square);
                }
                2 | 3 => self.table(),
                4 => self.wall_shelf(),
                _ => self.boxes(),
            }
        }
    }

    fn warehouse(&mut self) {
        let [lx, ly, h] = self.world.size;
        // Pillar grid.
        let spacing = self.uniform(6.0, 10.0);
        let r = self.uniform(0.15, 0.3);
        let m = self.material();
        let mut px = spacing;
        while px < lx - 1.0 {
            let mut py = spacing;
            while py < ly - 1.0 {
                let fp = [px - r, py - r, px + r, py + r];
                if self.fits(fp, 0.5) {
                    self.keep_clear.push(fp);
                    self.push_box("pillar", [px, py, h / 2.0], [r, r, h / 2.0], m);
                }
                py += spacing;
            }
            px += spacing;
        }
        // Shelf rows along x with aisles.
        let mut y = self.uniform(1.5, 3.0);
        while y < ly - 2.0 {
            let depth = self.uniform(0.4, 0.6);
            let height = self.uniform(2.5, 4.5).min(h - 0.5);
            let mut x = self.uniform(0.8, 3.0);
            while x < lx - 3.0 {
                let len = self.uniform(3.0, 10.0).min(lx - 1.0 - x);
                let fp = [x, y - depth, x + len, y + depth];
                if len > 1.5 && self.fits(fp, 0.9) {
                    self.keep_clear.push(fp);
                    self.shelf_unit([x + len / 2.0, y], [len / 2.0, depth], height);
                }
                x += len + self.uniform(1.5, 4.0);
            }
            y += 2.0 * depth + self.uniform(2.5, 4.5);
        }
        for _ in 0..self.count(0.03) {
            match self.rng.random_range(0..3) {
                0 => self.pole(),
                _ => self.boxes(),
            }
        }
    }
}

/// A random textured material; `builtins` are MuJoCo's texture generators to choose from
/// (gradient only looks right on 2D textures, so obstacles use checker and flat).
fn random_material(rng: &mut ChaCha8Rng, builtins: &[&'static str]) -> Material {
    let builtin = builtins[rng.random_range(0..builtins.len())];
    let base: [f64; 3] = std::array::from_fn(|_| rng.random_range(0.05..0.95));
    let scale = rng.random_range(0.3..0.9);
    let rgb2 = base.map(|c| (c * scale).clamp(0.0, 1.0));
    let mark_rgb: [f64; 3] = std::array::from_fn(|_| rng.random_range(0.0..1.0));
    // flat + random marks is speckle: dense enough to give every surface visual texture.
    let repeat = rng.random_range(0.5..4.0);
    Material {
        builtin,
        rgb1: base,
        rgb2,
        mark_rgb,
        random: rng.random_range(0.01..0.15),
        texrepeat: [repeat, repeat * rng.random_range(0.5..2.0)],
        specular: rng.random_range(0.0..0.4),
    }
}

impl World {
    /// Generates the world of `family` for `seed`: same seed, same world (forest: its defaults).
    pub fn generate(seed: u64, family: Family, cfg: &WorldConfig) -> Self {
        if family == Family::Forest {
            return Self::forest(seed, &ForestConfig::default(), cfg.clutter);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (lo, hi) = (cfg.size_min_m, cfg.size_max_m);
        let mut draw = |a: f64, b: f64| if b <= a { a } else { rng.random_range(a..b) };
        let size = match family {
            Family::Corridor => [
                draw(lo.max(8.0).min(hi), hi),
                draw(2.2, 4.0),
                draw(2.5, 3.5),
            ],
            Family::Room => {
                let hi_room = hi.min(15.0).max(lo);
                let long = draw(lo, hi_room);
                [long, draw(lo.min(long).max(4.0), long), draw(2.6, 3.5)]
            }
            Family::Warehouse => {
                let long = draw(lo.max(12.0).min(hi), hi);
                [long, draw(lo.max(10.0).min(long), long), draw(5.0, 8.0)]
            }
            Family::Forest => unreachable!("forest worlds are made by World::forest"),
        };
        let n_materials = rng.random_range(6..12);
        let materials = (0..n_materials)
            .map(|_| random_material(&mut rng, &["checker", "flat", "flat"]))
            .collect();
        let floor_material = random_material(&mut rng, &["checker", "gradient", "flat"]);
        let n_lights = rng.random_range(2..6);
        let lights = (0..n_lights)
            .map(|_| Light {
                pos: [
                    rng.random_range(0.1..0.9) * size[0],
                    rng.random_range(0.1..0.9) * size[1],
                    size[2] - 0.05,
                ],
                diffuse: rng.random_range(0.3..0.8),
            })
            .collect();
        let headlight_ambient = rng.random_range(0.25..0.5);
        let headlight_diffuse = rng.random_range(0.3..0.6);
        let world = World {
            seed,
            family,
            size,
            obstacles: Vec::new(),
            materials,
            floor_material,
            lights,
            headlight_ambient,
            headlight_diffuse,
        };
        let mut b = Builder {
            rng,
            world,
            keep_clear: Vec::new(),
            clutter: cfg.clutter,
        };
        b.shell();
        match family {
            Family::Corridor => b.corridor(),
            Family::Room => b.room(),
            Family::Warehouse => b.warehouse(),
            Family::Forest => {}
        }
        b.world
    }

    /// A forest world for `seed`: walls, floor and ceiling around a hall of `cfg`'s size, poles
    /// (vertical cylinders) and boxes of 0.2-0.5 m radius, floor to ceiling, at Poisson-disc
    /// positions at least `spacing_m` apart (dart throwing, 40 tries per point of the target
    /// density; `density` scales the tries).
    pub fn forest(seed: u64, cfg: &ForestConfig, density: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let size = [cfg.length_m, cfg.width_m, rng.random_range(3.0..4.0)];
        let n_materials = rng.random_range(6..12);
        let materials = (0..n_materials)
            .map(|_| random_material(&mut rng, &["checker", "flat", "flat"]))
            .collect();
        let floor_material = random_material(&mut rng, &["checker", "gradient", "flat"]);
        let lights = (0..4)
            .map(|i| Light {
                pos: [
                    (f64::from(i) + 0.5) / 4.0 * size[0],
                    size[1] / 2.0,
                    size[2] - 0.05,
                ],
                diffuse: rng.random_range(0.3..0.6),
            })
            .collect();
        let world = World {
            seed,
            family: Family::Forest,
            size,
            obstacles: Vec::new(),
            materials,
            floor_material,
            lights,
            headlight_ambient: rng.random_range(0.3..0.5),
            headlight_diffuse: rng.random_range(0.3..0.6),
        };
        let mut b = Builder {
            rng,
            world,
            keep_clear: Vec::new(),
            clutter: 1.0,
        };
        b.shell();
        let (x0, x1) = (cfg.clear_start_m, cfg.length_m - cfg.clear_end_m);
        let (y0, y1) = (0.3, cfg.width_m - 0.3);
        let area = (x1 - x0).max(0.0) * (y1 - y0).max(0.0);
        let spacing = cfg.spacing_m.max(0.5);
        let tries = (40.0 * density.max(0.0) * area / (spacing * spacing)).ceil() as usize;
        let mut centres: Vec<[f64; 2]> = Vec::new();
        let h = b.world.size[2];
        for _ in 0..tries {
            let c = [b.uniform(x0, x1), b.uniform(y0, y1)];
            let free = centres
                .iter()
                .all(|o| (o[0] - c[0]).hypot(o[1] - c[1]) >= spacing);
            if !free {
                continue;
            }
            centres.push(c);
            let r = b.uniform(0.2, 0.5);
            let m = b.material();
            if b.rng.random_bool(0.6) {
                b.push(
                    "pole",
                    Shape::Cylinder {
                        center: c,
                        radius: r,
                        z_min: 0.0,
                        z_max: h,
                    },
                    m,
                );
            } else {
                b.push_box("box", [c[0], c[1], h / 2.0], [r, r, h / 2.0], m);
            }
        }
        b.world
    }

    /// Signed distance from `p` to the nearest surface, floor included (negative inside).
    pub fn sdf(&self, p: [f64; 3]) -> f64 {
        self.obstacles
            .iter()
            .map(|o| o.shape.sdf(p))
            .fold(p[2], f64::min)
    }

    /// True when every point of segment a-b keeps `margin` from all surfaces.
    pub fn segment_is_free(&self, a: [f64; 3], b: [f64; 3], margin: f64) -> bool {
        let len = (0..3).map(|i| (b[i] - a[i]).powi(2)).sum::<f64>().sqrt();
        // Sphere tracing along the segment: skip ahead by the clearance beyond the margin.
        let mut s = 0.0;
        loop {
            let t = if len > 0.0 { (s / len).min(1.0) } else { 1.0 };
            let p = std::array::from_fn(|i| a[i] + t * (b[i] - a[i]));
            let d = self.sdf(p);
            if d < margin {
                return false;
            }
            if t >= 1.0 {
                return true;
            }
            s += (d - margin).max(0.02);
        }
    }

    /// Distance along unit direction `dir` from `p` to the first surface (sphere tracing).
    pub fn ray_distance(&self, p: [f64; 3], dir: [f64; 3], max: f64) -> f64 {
        let mut s = 0.0;
        while s < max {
            let q = std::array::from_fn(|i| p[i] + s * dir[i]);
            let d = self.sdf(q);
            if d < 1e-4 {
                return s;
            }
            s += d;
        }
        max
    }

    /// The world as MJCF (no drone): open it with MuJoCo's `simulate`.
    pub fn to_mjcf(&self) -> String {
        self.scene_mjcf(&SceneOptions::default())
    }

    /// World plus optional extra `<worldbody>` and top-level XML (the drone), with visual settings.
    pub fn scene_mjcf(&self, opts: &SceneOptions) -> String {
        let mut s = String::new();
        let [lx, ly, h] = self.size;
        let _ = writeln!(
            s,
            r#"<mujoco model="depthgen-{}-{}">"#,
            self.family.name(),
            self.seed
        );
        let _ = writeln!(s, r#"  <compiler angle="radian" autolimits="true"/>"#);
        let _ = writeln!(
            s,
            r#"  <option timestep="{}" gravity="0 0 -9.81"/>"#,
            opts.timestep_s
        );
        // extent = 1 makes znear/zfar metres; the scene is never viewed with a free camera's default.
        let _ = writeln!(
            s,
            r#"  <statistic extent="1" center="{} {} {}"/>"#,
            lx / 2.0,
            ly / 2.0,
            h / 2.0
        );
        let _ = writeln!(s, "  <visual>");
        let _ = writeln!(
            s,
            r#"    <global offwidth="{}" offheight="{}"/>"#,
            opts.offwidth, opts.offheight
        );
        let _ = writeln!(s, r#"    <quality shadowsize="0" offsamples="0"/>"#);
        let _ = writeln!(s, r#"    <map znear="{ZNEAR_M}" zfar="{ZFAR_M}"/>"#);
        let (a, d) = (self.headlight_ambient, self.headlight_diffuse);
        let _ = writeln!(
            s,
            r#"    <headlight ambient="{a} {a} {a}" diffuse="{d} {d} {d}" specular="0 0 0"/>"#
        );
        let _ = writeln!(s, "  </visual>");
        let _ = writeln!(s, "  <asset>");
        for (i, m) in self.materials.iter().enumerate() {
            write_material(&mut s, &format!("m{i}"), "2d", m);
        }
        write_material(&mut s, "floor", "2d", &self.floor_material);
        let _ = writeln!(s, "  </asset>");
        let _ = writeln!(s, "  <worldbody>");
        let _ = writeln!(
            s,
            r#"    <geom name="floor" type="plane" pos="{} {} 0" size="{} {} 0.1" material="floor"/>"#,
            lx / 2.0,
            ly / 2.0,
            lx / 2.0 + 0.3,
            ly / 2.0 + 0.3
        );
        for o in &self.obstacles {
            match o.shape {
                Shape::Box { center: c, half: e } => {
                    let _ = writeln!(
                        s,
                        r#"    <geom name="{}" type="box" pos="{} {} {}" size="{} {} {}" material="m{}"/>"#,
                        o.name, c[0], c[1], c[2], e[0], e[1], e[2], o.material
                    );
                }
                Shape::Cylinder {
                    center: c,
                    radius,
                    z_min,
                    z_max,
                } => {
                    let _ = writeln!(
                        s,
                        r#"    <geom name="{}" type="cylinder" pos="{} {} {}" size="{} {}" material="m{}"/>"#,
                        o.name,
                        c[0],
                        c[1],
                        0.5 * (z_min + z_max),
                        radius,
                        0.5 * (z_max - z_min),
                        o.material
                    );
                }
            }
        }
        for (i, l) in self.lights.iter().enumerate() {
            let d = l.diffuse;
            let _ = writeln!(
                s,
                r#"    <light name="light{i}" pos="{} {} {}" dir="0 0 -1" diffuse="{d} {d} {d}" specular="0.1 0.1 0.1" cutoff="85" exponent="2" castshadow="false"/>"#,
                l.pos[0], l.pos[1], l.pos[2]
            );
        }
        s.push_str(&opts.worldbody_extra);
        let _ = writeln!(s, "  </worldbody>");
        s.push_str(&opts.top_level_extra);
        let _ = writeln!(s, "</mujoco>");
        s
    }
}

/// Near and far clip planes of the renderer, m (statistic extent is 1).
pub const ZNEAR_M: f64 = 0.05;
pub const ZFAR_M: f64 = 100.0;

/// What goes into the scene besides the world.
#[derive(Debug, Clone)]
pub struct SceneOptions {
    pub timestep_s: f64,
    pub offwidth: u32,
    pub offheight: u32,
    pub worldbody_extra: String,
    pub top_level_extra: String,
}

impl Default for SceneOptions {
    fn default() -> Self {
        Self {
            timestep_s: 0.002,
            offwidth: 960,
            offheight: 544,
            worldbody_extra: String::new(),
            top_level_extra: String::new(),
        }
    }
}

fn write_material(s: &mut String, name: &str, kind: &str, m: &Material) {
    let [r1, g1, b1] = m.rgb1;
    let [r2, g2, b2] = m.rgb2;
    let [mr, mg, mb] = m.mark_rgb;
    let _ = writeln!(
        s,
        r#"    <texture name="t{name}" type="{kind}" builtin="{}" rgb1="{r1} {g1} {b1}" rgb2="{r2} {g2} {b2}" mark="random" random="{}" markrgb="{mr} {mg} {mb}" width="128" height="128"/>"#,
        m.builtin, m.random
    );
    let _ = writeln!(
        s,
        r#"    <material name="{name}" texture="t{name}" texrepeat="{} {}" texuniform="true" specular="{}" shininess="0.3"/>"#,
        m.texrepeat[0], m.texrepeat[1], m.specular
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_sdf_by_hand() {
        let b = Shape::Box {
            center: [0.0, 0.0, 0.0],
            half: [1.0, 2.0, 3.0],
        };
        assert!((b.sdf([3.0, 0.0, 0.0]) - 2.0).abs() < 1e-12);
        assert!((b.sdf([0.0, 0.0, 0.0]) + 1.0).abs() < 1e-12);
        assert!((b.sdf([4.0, 6.0, 0.0]) - 5.0).abs() < 1e-12);
        let c = Shape::Cylinder {
            center: [0.0, 0.0],
            radius: 0.5,
            z_min: 0.0,
            z_max: 2.0,
        };
        assert!((c.sdf([2.0, 0.0, 1.0]) - 1.5).abs() < 1e-12);
        assert!((c.sdf([0.0, 0.0, 3.0]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn same_seed_same_world_and_sizes_in_range() {
        let cfg = WorldConfig::default();
        for family in Family::ALL {
            for seed in 0..5 {
                let a = World::generate(seed, family, &cfg);
                assert_eq!(a, World::generate(seed, family, &cfg));
                let long = a.size[0].max(a.size[1]);
                assert!((5.0..=30.0).contains(&long), "{family:?} {:?}", a.size);
                assert!(a.obstacles.len() > 5);
            }
        }
        assert_ne!(
            World::generate(1, Family::Room, &cfg),
            World::generate(2, Family::Room, &cfg)
        );
    }
}
