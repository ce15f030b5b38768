//! Whether a world can be flown at all: a breadth-first search over a grid of the horizontal
//! plane at flight altitude, through the cells whose centre keeps a clearance from every
//! surface (the world's exact signed distance). Exact for worlds whose obstacles are vertical
//! prisms through the flight altitude (the forest: poles and boxes floor to ceiling), where
//! climbing over nothing is possible; it says how many of a benchmark's worlds any controller
//! could pass, the ceiling of its success rate. Written by hand (a flood fill needs no crate).

use std::collections::VecDeque;

use crate::world::World;

/// The finest grid cell, m, and the most cells searched: a larger hall gets coarser cells
/// (a path narrower than a cell may then be missed).
const CELL_M: f64 = 0.05;
const MAX_CELLS: usize = 4_000_000;

/// The plane's grid: `nx` x `ny` cells of `cell_m` from the world's origin.
struct Plane {
    nx: usize,
    ny: usize,
    cell_m: f64,
}

impl Plane {
    fn of(world: &World) -> Option<Self> {
        let [lx, ly, _] = world.size;
        if !(lx.is_finite() && ly.is_finite() && lx > 0.0 && ly > 0.0) {
            return None;
        }
        let cell_m = CELL_M.max((lx * ly / MAX_CELLS as f64).sqrt());
        let (nx, ny) = ((lx / cell_m).ceil() as usize, (ly / cell_m).ceil() as usize);
        Some(Self { nx, ny, cell_m })
    }

    fn centre(&self, k: usize, z: f64) -> [f64; 3] {
        let (ix, iy) = (k % self.nx, k / self.nx);
        [
            (ix as f64 + 0.5) * self.cell_m,
            (iy as f64 + 0.5) * self.cell_m,
            z,
        ]
    }

    /// The cell holding (x, y), if inside the plane.
    fn cell(&self, x: f64, y: f64) -> Option<usize> {
        let (ix, iy) = ((x / self.cell_m).floor(), (y / self.cell_m).floor());
        let inside = ix >= 0.0 && iy >= 0.0 && (ix as usize) < self.nx && (iy as usize) < self.ny;
        inside.then(|| iy as usize * self.nx + ix as usize)
    }

    /// The 4-neighbours of cell `k`.
    fn neighbours(&self, k: usize) -> impl Iterator<Item = usize> + '_ {
        let (ix, iy) = (k % self.nx, k / self.nx);
        [
            (ix > 0).then(|| k - 1),
            (ix + 1 < self.nx).then(|| k + 1),
            (iy > 0).then(|| k - self.nx),
            (iy + 1 < self.ny).then(|| k + self.nx),
        ]
        .into_iter()
        .flatten()
    }
}

/// True when a path at `start`'s height leads from `start` to within `goal_radius_m` of `goal`
/// (horizontally) keeping more than `clearance_m` from every surface; false when none does
/// (or the start itself lacks the clearance). `None` when the world's size is not finite.
pub fn has_passage(
    world: &World,
    (start, goal): ([f64; 3], [f64; 3]),
    clearance_m: f64,
    goal_radius_m: f64,
) -> Option<bool> {
    let plane = Plane::of(world)?;
    let z = start[2];
    let free = |k: usize| world.sdf(plane.centre(k, z)) > clearance_m;
    let at_goal = |k: usize| {
        let c = plane.centre(k, z);
        (c[0] - goal[0]).hypot(c[1] - goal[1]) <= goal_radius_m
    };
    let first = plane.cell(start[0], start[1])?;
    // 0: not seen, 1: free and queued, 2: blocked.
    let mut state = vec![0u8; plane.nx * plane.ny];
    if !free(first) {
        return Some(false);
    }
    state[first] = 1;
    let mut queue = VecDeque::from([first]);
    while let Some(k) = queue.pop_front() {
        if at_goal(k) {
            return Some(true);
        }
        for n in plane.neighbours(k) {
            if state[n] == 0 {
                state[n] = if free(n) { 1 } else { 2 };
                if state[n] == 1 {
                    queue.push_back(n);
                }
            }
        }
    }
    Some(false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{Family, Material, Obstacle, Shape};

    fn grey() -> Material {
        Material {
            builtin: "flat",
            rgb1: [0.5; 3],
            rgb2: [0.5; 3],
            mark_rgb: [0.5; 3],
            random: 0.0,
            texrepeat: [1.0; 2],
            specular: 0.0,
        }
    }

    /// A 10 x 4 m hall (no walls: the plane's edge bounds it) split at x = 5 by two boxes
    /// floor to ceiling that leave a gap of `gap_m` centred on y = 2.
    fn split_hall(gap_m: f64) -> World {
        let side = |y0: f64, y1: f64| Obstacle {
            name: "box".into(),
            shape: Shape::Box {
                center: [5.0, (y0 + y1) / 2.0, 1.5],
                half: [0.2, (y1 - y0) / 2.0, 1.5],
            },
            material: 0,
        };
        World {
            seed: 0,
            family: Family::Forest,
            size: [10.0, 4.0, 3.0],
            obstacles: vec![side(-1.0, 2.0 - gap_m / 2.0), side(2.0 + gap_m / 2.0, 5.0)],
            materials: vec![grey()],
            floor_material: grey(),
            lights: Vec::new(),
            headlight_ambient: 0.3,
            headlight_diffuse: 0.3,
        }
    }

    #[test]
    fn a_gap_passes_exactly_when_its_half_width_exceeds_the_clearance() {
        let ends = ([1.0, 1.0, 1.5], [9.0, 3.0, 1.5]);
        // A 1 m gap: its middle keeps 0.5 m from both sides.
        let hall = split_hall(1.0);
        assert_eq!(has_passage(&hall, ends, 0.3, 0.5), Some(true));
        assert_eq!(has_passage(&hall, ends, 0.45, 0.5), Some(true));
        assert_eq!(has_passage(&hall, ends, 0.55, 0.5), Some(false));
        // Closed: nothing passes; the goal on the start's side is reached.
        let closed = split_hall(0.0);
        assert_eq!(has_passage(&closed, ends, 0.1, 0.5), Some(false));
        let near = ([1.0, 1.0, 1.5], [3.0, 3.0, 1.5]);
        assert_eq!(has_passage(&closed, near, 0.1, 0.5), Some(true));
        // A start without the clearance (the floor 1.5 m below counts as a surface).
        assert_eq!(has_passage(&hall, ends, 1.6, 0.5), Some(false));
    }
}
