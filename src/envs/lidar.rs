//! Safety-Gym's pseudo-lidar (safety-gym-navigation.md §5.2): objects are binned by egocentric
//! angle, each bin keeps the largest closeness max(0, D − d)/D, and with aliasing an object also
//! lights its two neighbour bins in proportion to where it falls inside its own bin.

use crate::sim::Planar;

/// Adds one object at world (px, py) to the group's `bins`.
#[inline]
pub fn add_object(bins: &mut [f32], robot: &Planar, px: f64, py: f64, max_dist: f64, alias: bool) {
    let n = bins.len();
    let (ex, ey) = robot.to_body(px - robot.x, py - robot.y);
    let dist = (ex * ex + ey * ey).sqrt();
    let sensor = (max_dist - dist).max(0.0) / max_dist;
    if sensor <= 0.0 {
        return;
    }
    let angle = ey.atan2(ex).rem_euclid(std::f64::consts::TAU);
    let bin_size = std::f64::consts::TAU / n as f64;
    // rem_euclid can return exactly TAU for tiny negative angles; keep the index in range.
    let b = ((angle / bin_size) as usize).min(n - 1);
    let set = |bins: &mut [f32], i: usize, v: f64| {
        let v = v as f32;
        if v > bins[i] {
            bins[i] = v;
        }
    };
    set(bins, b, sensor);
    if alias {
        let alpha = (angle - b as f64 * bin_size) / bin_size;
        set(bins, (b + 1) % n, alpha * sensor);
        set(bins, (b + n - 1) % n, (1.0 - alpha) * sensor);
    }
}
