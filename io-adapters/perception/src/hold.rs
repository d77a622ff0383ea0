//! Steadying the boxes of still obstacles across updates.
//!
//! A still object's fitted box flickers from frame to frame: its surface
//! voxels come and go with the depth noise, and the fitter's yaw steps (5°)
//! change with them, so a face moves by a voxel or more between updates. The
//! controller sees that as a moving obstacle and the arm shakes near it.
//!
//! Here each still track (speed below `static_hold_speed_m_per_s`) whose
//! cluster is one box keeps a held box in the frame of its first fit: every
//! update the held faces may move in by at most `static_hold_shrink_m_per_s`
//! times the elapsed time, and out as far as the cluster now reaches (the
//! box of its voxel cubes in the held frame, so a new fit at another yaw
//! step does not move the frame). So the output covers every voxel cube of
//! the cluster, as the fit does (the covering guarantee holds), it follows
//! growth at once, and it lets go of flicker slowly. The hold starts again from the new fit
//! when the union would exceed `static_hold_max_growth` times the new box's
//! volume (the object turned or changed), when it would come within the
//! robot clearance of the arm, and when the track moves, splits or is lost.
//! Not real-time (perception thread).

use rt_core::geometry::Box3;
use rt_core::math::{Mat3, Vec3};

#[derive(Clone, Copy, Debug)]
struct Held {
    id: u32,
    /// `world_R_held`.
    rot: Mat3,
    /// Faces along the held axes: `rot^T x` of the box's points lies in `[lo, hi]`.
    lo: Vec3,
    hi: Vec3,
    stamp_ns: u64,
    seen: bool,
}

impl Held {
    /// A hold starting from the fit `b`, in its own frame.
    fn start(id: u32, stamp_ns: u64, b: &Box3) -> Self {
        let c = b.rot.transpose() * b.center;
        Held { id, rot: b.rot, lo: c - b.half_extents, hi: c + b.half_extents, stamp_ns, seen: true }
    }
}

/// The held boxes, by track id.
#[derive(Debug, Default)]
pub(crate) struct StaticHold {
    held: Vec<Held>,
}

/// The extent of `b` along the axes `rot`: `(lo, hi)` of `rot^T x` over its corners.
fn extent_in(rot: &Mat3, b: &Box3) -> (Vec3, Vec3) {
    let (mut lo, mut hi) = (Vec3::repeat(f64::INFINITY), Vec3::repeat(f64::NEG_INFINITY));
    for k in 0..8 {
        let s = Vec3::new(
            if k & 1 == 0 { -1.0 } else { 1.0 },
            if k & 2 == 0 { -1.0 } else { 1.0 },
            if k & 4 == 0 { -1.0 } else { 1.0 },
        );
        let corner = b.center + b.rot * s.component_mul(&b.half_extents);
        let l = rot.transpose() * corner;
        lo = lo.inf(&l);
        hi = hi.sup(&l);
    }
    (lo, hi)
}

fn to_box(rot: &Mat3, lo: &Vec3, hi: &Vec3) -> Box3 {
    Box3 { center: rot * ((lo + hi) * 0.5), half_extents: (hi - lo) * 0.5, rot: *rot }
}

fn volume(b: &Box3) -> f64 {
    8.0 * b.half_extents.x * b.half_extents.y * b.half_extents.z
}

impl StaticHold {
    /// Start a round of updates: every hold unseen so far.
    pub fn begin(&mut self) {
        for h in &mut self.held {
            h.seen = false;
        }
    }

    /// The box to report for track `id`, whose newest fit is `new` at
    /// `stamp_ns`; `in_frame(rot)` is the box with axes `rot` over what
    /// `new` covers (the cluster's voxel cubes); `clear(b)` says whether `b`
    /// keeps the robot clearance. The result contains `in_frame` of its axes.
    #[allow(clippy::too_many_arguments)]
    pub fn apply(
        &mut self,
        id: u32,
        stamp_ns: u64,
        new: &Box3,
        in_frame: impl Fn(&Mat3) -> Box3,
        shrink_m_per_s: f64,
        max_growth: f64,
        clear: impl Fn(&Box3) -> bool,
    ) -> Box3 {
        let i = match self.held.iter().position(|h| h.id == id) {
            Some(i) => i,
            None => {
                self.held.push(Held::start(id, stamp_ns, new));
                return *new;
            }
        };
        let h = &mut self.held[i];
        h.seen = true;
        let dt = stamp_ns.saturating_sub(h.stamp_ns) as f64 * 1e-9;
        let s = Vec3::repeat(shrink_m_per_s * dt);
        let (lo_new, hi_new) = extent_in(&h.rot, &in_frame(&h.rot));
        let lo = lo_new.inf(&(h.lo + s));
        let hi = hi_new.sup(&(h.hi - s));
        let b = to_box(&h.rot, &lo, &hi);
        if volume(&b) <= max_growth * volume(new) && clear(&b) {
            (h.lo, h.hi, h.stamp_ns) = (lo, hi, stamp_ns);
            b
        } else {
            *h = Held::start(id, stamp_ns, new);
            *new
        }
    }

    /// End a round: holds whose track was not held this round go.
    pub fn end(&mut self) {
        self.held.retain(|h| h.seen);
    }

    /// Forget every hold.
    pub fn reset(&mut self) {
        self.held.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rt_core::math::rot_from_rpy;

    fn wall(yaw: f64, hy: f64) -> Box3 {
        Box3 {
            center: Vec3::new(0.5, 0.0, 0.1),
            half_extents: Vec3::new(0.12, hy, 0.1),
            rot: rot_from_rpy(0.0, 0.0, yaw),
        }
    }

    /// The box with axes `rot` over the corners of `b`.
    fn corners_in(rot: &Mat3, b: &Box3) -> Box3 {
        let (lo, hi) = extent_in(rot, b);
        to_box(rot, &lo, &hi)
    }

    /// Whether every corner of `inner` lies in `outer` (to 1e-9 m).
    fn contains(outer: &Box3, inner: &Box3) -> bool {
        let (lo, hi) = extent_in(&outer.rot, inner);
        let c = outer.rot.transpose() * outer.center;
        (0..3).all(|k| lo[k] >= c[k] - outer.half_extents[k] - 1e-9 && hi[k] <= c[k] + outer.half_extents[k] + 1e-9)
    }

    #[test]
    fn a_flickering_still_box_is_steady_and_always_covers_the_newest_fit() {
        let mut h = StaticHold::default();
        let mut prev: Option<Box3> = None;
        let mut max_step: f64 = 0.0;
        for k in 0..90u64 {
            // The fit flickers: a voxel on the near face, the yaw in 5° steps.
            let new = wall(if k % 3 == 0 { 5f64.to_radians() } else { 0.0 }, if k % 2 == 0 { 0.047 } else { 0.067 });
            h.begin();
            let out = h.apply(1, k * 33_333_333, &new, |r| corners_in(r, &new), 0.02, 2.0, |_| true);
            h.end();
            assert!(contains(&out, &new), "k {k}: {out:?} does not contain {new:?}");
            if let Some(p) = prev {
                if k > 6 {
                    max_step =
                        max_step.max((out.center - p.center).norm()).max((out.half_extents - p.half_extents).amax());
                }
            }
            prev = Some(out);
        }
        // Raw, the near face jumps by 2 cm every update. Held, a face moves
        // in by 0.67 mm per update and back out when the flicker reaches it
        // again (every 2 or 3 updates here): a few millimetres at most.
        assert!(max_step <= 3.0 * 0.02 * 0.0334, "{max_step}");
    }

    #[test]
    fn growth_is_followed_at_once_and_shrinking_is_rate_limited() {
        let mut h = StaticHold::default();
        h.apply(1, 0, &wall(0.0, 0.05), |r| corners_in(r, &wall(0.0, 0.05)), 0.02, 2.0, |_| true);
        let grown = wall(0.0, 0.07);
        let out = h.apply(1, 33_000_000, &grown, |r| corners_in(r, &grown), 0.02, 2.0, |_| true);
        assert!((out.half_extents.y - 0.07).abs() < 1e-12);
        // Back to 5 cm: each face moves in by at most 0.02 m/s * 0.1 s.
        let out = h.apply(1, 133_000_000, &wall(0.0, 0.05), |r| corners_in(r, &wall(0.0, 0.05)), 0.02, 2.0, |_| true);
        assert!((out.half_extents.y - (0.07 - 0.002)).abs() < 1e-9, "{out:?}");
        // After long enough it is the fit again.
        let out = h.apply(1, 5_000_000_000, &wall(0.0, 0.05), |r| corners_in(r, &wall(0.0, 0.05)), 0.02, 2.0, |_| true);
        assert!((out.half_extents - Vec3::new(0.12, 0.05, 0.1)).norm() < 1e-9, "{out:?}");
    }

    #[test]
    fn the_hold_restarts_when_too_big_or_not_clear_and_lost_tracks_go() {
        let mut h = StaticHold::default();
        h.apply(1, 0, &wall(0.0, 0.05), |r| corners_in(r, &wall(0.0, 0.05)), 0.02, 2.0, |_| true);
        // Turned by 45°: the union in the old frame would be far bigger than the box.
        let turned = wall(45f64.to_radians(), 0.05);
        let out = h.apply(1, 33_000_000, &turned, |r| corners_in(r, &turned), 0.02, 2.0, |_| true);
        assert_eq!(out, turned);
        // The union would touch the arm: the new fit is reported.
        let smaller = wall(45f64.to_radians(), 0.03);
        let out = h.apply(1, 66_000_000, &smaller, |r| corners_in(r, &smaller), 0.02, 2.0, |b| b.half_extents.y < 0.04);
        assert_eq!(out, smaller);
        // Not held in a round: forgotten, the next fit starts a new hold.
        h.begin();
        h.end();
        let out = h.apply(1, 99_000_000, &wall(0.0, 0.02), |r| corners_in(r, &wall(0.0, 0.02)), 0.02, 2.0, |_| true);
        assert_eq!(out, wall(0.0, 0.02));
    }
}
