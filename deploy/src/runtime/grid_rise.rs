//! The grid's rise limit (not in the thesis; off by default): a cell's depth may fall at once
//! but rise at most `rate` m/s from frame to frame. The world is static, so a cell's obstacle
//! only grows nearer while the drone flies on; a learned grid that reads a near face far for a
//! few frames (a textureless box filling the view) keeps what the frames before it saw, while
//! an obstacle that really leaves a cell (passed, or swerved from) is let go within
//! (far - near) / rate seconds.

/// The per-cell state of the limit: the depths it let through for the last frame.
#[derive(Debug, Clone, Default)]
pub struct GridRise {
    last: Option<(u64, Vec<f32>)>,
}

impl GridRise {
    /// Forgets the last frame (a new mission, or a grid after a perception gap).
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// Limits `depth_m` (the frame at `frame_ns`) in place: each cell at most `rate_mps` x the
    /// time since the last frame above what that frame let through. `rate_mps` 0 is off; a
    /// frame older than the last one, of another size, or more than `gap_s` after it starts
    /// afresh, as does a non-finite cell (it is passed on for the controller to refuse).
    pub fn limit(&mut self, rate_mps: f64, gap_s: f64, frame_ns: u64, depth_m: &mut [f32]) {
        if rate_mps <= 0.0 {
            return;
        }
        if let Some((last_ns, last)) = &self.last {
            let dt_s = frame_ns.checked_sub(*last_ns).map(|ns| ns as f64 * 1e-9);
            let fresh = dt_s.is_some_and(|dt| dt <= gap_s) && last.len() == depth_m.len();
            if let (true, Some(dt_s)) = (fresh, dt_s) {
                let rise_m = (rate_mps * dt_s) as f32;
                for (d, &before) in depth_m.iter_mut().zip(last) {
                    if d.is_finite() {
                        *d = d.min(before + rise_m);
                    }
                }
            }
        }
        self.last = if depth_m.iter().all(|d| d.is_finite()) {
            Some((frame_ns, depth_m.to_vec()))
        } else {
            None
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn a_cell_falls_at_once_and_rises_at_the_rate() {
        let mut rise = GridRise::default();
        let mut frame = vec![2.0f32, 5.0];
        rise.limit(4.0, 0.25, 0, &mut frame);
        assert_eq!(frame, [2.0, 5.0], "the first frame passes");
        // 100 ms later: cell 0 reads far (held to 2 + 0.4), cell 1 falls to 1 m at once.
        let mut frame = vec![8.0f32, 1.0];
        rise.limit(4.0, 0.25, 100 * MS, &mut frame);
        assert!(
            (frame[0] - 2.4).abs() < 1e-6 && frame[1] == 1.0,
            "{frame:?}"
        );
        // It keeps rising from what it let through, never above what the frame reads.
        let mut frame = vec![8.0f32, 1.2];
        rise.limit(4.0, 0.25, 200 * MS, &mut frame);
        assert!((frame[0] - 2.8).abs() < 1e-6 && (frame[1] - 1.2).abs() < 1e-6);
    }

    #[test]
    fn off_a_gap_an_older_frame_or_another_size_start_afresh() {
        let mut rise = GridRise::default();
        let mut frame = vec![1.0f32; 3];
        rise.limit(0.0, 0.25, 0, &mut frame);
        let mut far = vec![9.0f32; 3];
        rise.limit(0.0, 0.25, 10 * MS, &mut far);
        assert_eq!(far, [9.0; 3], "rate 0 is off");
        // After a near frame at `base`: a gap, an older frame, another size.
        for (base, ns, len) in [(20, 400, 3), (500, 450, 3), (600, 610, 2)] {
            let mut near = vec![1.0f32; 3];
            rise.limit(4.0, 0.25, base * MS, &mut near);
            let mut far = vec![9.0f32; len];
            rise.limit(4.0, 0.25, ns * MS, &mut far);
            assert!(far.iter().all(|&d| d == 9.0), "{ns} {len}: {far:?}");
        }
        let mut near = vec![1.0f32; 2];
        rise.limit(4.0, 0.25, 700 * MS, &mut near);
        rise.reset();
        let mut far = vec![9.0f32; 2];
        rise.limit(4.0, 0.25, 710 * MS, &mut far);
        assert_eq!(far, [9.0; 2], "reset forgets");
    }

    #[test]
    fn a_non_finite_cell_is_passed_on_and_not_remembered() {
        let mut rise = GridRise::default();
        let mut frame = vec![1.0f32, f32::NAN];
        rise.limit(4.0, 0.25, 0, &mut frame);
        assert!(frame[1].is_nan());
        let mut far = vec![9.0f32, 9.0];
        rise.limit(4.0, 0.25, 10 * MS, &mut far);
        assert_eq!(far, [9.0, 9.0]);
    }
}
