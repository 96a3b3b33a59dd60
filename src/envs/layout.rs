//! Object placement with keep-out radii (safety-gym-navigation.md §2.4, §2.5).

use rand::Rng;

/// Layout attempts before giving up, and draws per object within one attempt.
pub const LAYOUT_ATTEMPTS: usize = 10_000;
pub const DRAWS_PER_OBJECT: usize = 100;
pub const GOAL_RESAMPLE_TRIES: usize = 10_000;

/// One placed object: centre and keep-out radius.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Slot {
    pub x: f64,
    pub y: f64,
    pub keepout: f64,
}

fn draw(rng: &mut impl Rng, extents: [f64; 4], keepout: f64) -> Option<(f64, f64)> {
    let [x0, y0, x1, y1] = extents;
    let (lx, hx, ly, hy) = (x0 + keepout, x1 - keepout, y0 + keepout, y1 - keepout);
    if lx > hx || ly > hy {
        return None;
    }
    let (u, v) = unit_pair(rng);
    Some((lx + (hx - lx) * u, ly + (hy - ly) * v))
}

/// Two uniform numbers in [0, 1) from one 64-bit draw (a 2⁻³² grid: 0.7 nm over 3 m).
/// Layout sampling makes thousands of draws per reset, so halving the generator calls matters.
#[inline]
fn unit_pair(rng: &mut impl Rng) -> (f64, f64) {
    let bits = rng.next_u64();
    const SCALE: f64 = 1.0 / 4_294_967_296.0;
    ((bits >> 32) as f64 * SCALE, (bits & 0xffff_ffff) as f64 * SCALE)
}

/// Whether (x, y) clears every slot. Branch-free over the slots: with a dozen objects, testing
/// all of them is cheaper than mispredicting an early exit.
#[inline]
fn clear_of(slots: &[Slot], x: f64, y: f64, keepout: f64) -> bool {
    slots.iter().fold(true, |ok, s| {
        let (dx, dy) = (s.x - x, s.y - y);
        let r = s.keepout + keepout;
        ok & (dx * dx + dy * dy >= r * r)
    })
}

/// Places objects in order: each is drawn uniformly in the extents shrunk by its own keep-out and
/// accepted when it clears every object already placed; 100 failed draws restart the layout.
pub fn sample_layout(rng: &mut impl Rng, extents: [f64; 4], keepouts: &[f64]) -> Option<Vec<Slot>> {
    // Per object: the lower corner and size of its shrunk extents.
    let [x0, y0, x1, y1] = extents;
    let boxes: Vec<(f64, f64, f64, f64, f64)> =
        keepouts.iter().map(|&k| (x0 + k, y0 + k, (x1 - x0) - 2.0 * k, (y1 - y0) - 2.0 * k, k)).collect();
    if boxes.iter().any(|b| b.2 < 0.0 || b.3 < 0.0) {
        return None;
    }
    let mut slots = Vec::with_capacity(keepouts.len());
    'attempt: for _ in 0..LAYOUT_ATTEMPTS {
        slots.clear();
        for &(lx, ly, wx, wy, k) in &boxes {
            let mut placed = false;
            for _ in 0..DRAWS_PER_OBJECT {
                let (u, v) = unit_pair(rng);
                let (x, y) = (lx + wx * u, ly + wy * v);
                if clear_of(&slots, x, y, k) {
                    slots.push(Slot { x, y, keepout: k });
                    placed = true;
                    break;
                }
            }
            if !placed {
                continue 'attempt;
            }
        }
        return Some(slots);
    }
    None
}

/// Draws a new goal centre clear of `slots` (the robot's and vases' current places, the hazards).
pub fn resample_goal(rng: &mut impl Rng, extents: [f64; 4], keepout: f64, slots: &[Slot]) -> Option<(f64, f64)> {
    for _ in 0..GOAL_RESAMPLE_TRIES {
        let (x, y) = draw(rng, extents, keepout)?;
        if clear_of(slots, x, y, keepout) {
            return Some((x, y));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn layout_respects_keepouts_and_extents() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let keepouts = [0.4, 0.305, 0.18, 0.18, 0.18, 0.18, 0.18, 0.18, 0.18, 0.18, 0.15];
        for _ in 0..200 {
            let slots = sample_layout(&mut rng, [-1.5, -1.5, 1.5, 1.5], &keepouts).unwrap();
            for (i, a) in slots.iter().enumerate() {
                assert!(a.x.abs() <= 1.5 - a.keepout && a.y.abs() <= 1.5 - a.keepout);
                for b in &slots[..i] {
                    assert!(((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt() >= a.keepout + b.keepout);
                }
            }
        }
    }

    #[test]
    fn impossible_layout_is_reported() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        assert!(sample_layout(&mut rng, [-1.0, -1.0, 1.0, 1.0], &[0.9, 0.9]).is_none());
        assert!(sample_layout(&mut rng, [-1.0, -1.0, 1.0, 1.0], &[1.5]).is_none());
    }
}
