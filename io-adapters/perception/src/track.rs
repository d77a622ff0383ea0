//! Track identities and velocities of clusters across updates.
//!
//! Each track holds a filtered centroid and velocity (an alpha-beta filter
//! on the cluster centroid). Every update, the clusters are matched to the
//! tracks greedily by the distance from the cluster centroid to the track's
//! predicted centroid (closest pairs first, within a gate); an unmatched
//! cluster starts a new track with a new id; a track unmatched for longer than
//! the timeout is dropped. Ids are never reused.

use rt_core::math::Vec3;

#[derive(Clone, Copy, Debug)]
struct Track {
    id: u32,
    pos: Vec3,
    vel: Vec3,
    stamp_ns: u64,
    hits: u32,
    matched: bool,
}

/// The tracker's parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerConfig {
    /// Largest distance from a track's predicted centroid to a cluster's
    /// centroid for a match, metres.
    pub gate_m: f64,
    /// A track not matched for this long is dropped, seconds.
    pub timeout_s: f64,
    /// Alpha-beta filter gain of the position (0..1].
    pub alpha: f64,
    /// Alpha-beta filter gain of the velocity (0..1].
    pub beta: f64,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self { gate_m: 0.15, timeout_s: 0.5, alpha: 0.5, beta: 0.1 }
    }
}

pub(crate) struct Tracker {
    cfg: TrackerConfig,
    tracks: Vec<Track>,
    next_id: u32,
    pairs: Vec<(f64, u32, u32)>,
    assigned: Vec<u32>,
}

impl Tracker {
    pub fn new(cfg: TrackerConfig) -> Self {
        Self { cfg, tracks: Vec::new(), next_id: 1, pairs: Vec::new(), assigned: Vec::new() }
    }

    pub fn reset(&mut self) {
        self.tracks.clear();
    }

    /// Match `centroids` observed at `stamp_ns`; `ids[i]` and `velocities[i]`
    /// receive cluster `i`'s track id and velocity estimate.
    pub fn update(&mut self, stamp_ns: u64, centroids: &[Vec3], ids: &mut Vec<u32>, velocities: &mut Vec<Vec3>) {
        let gate2 = self.cfg.gate_m * self.cfg.gate_m;
        self.pairs.clear();
        for (ti, t) in self.tracks.iter_mut().enumerate() {
            t.matched = false;
            let dt = stamp_ns.saturating_sub(t.stamp_ns) as f64 * 1e-9;
            let pred = t.pos + t.vel * dt;
            for (ci, c) in centroids.iter().enumerate() {
                let d2 = (c - pred).norm_squared();
                if d2 <= gate2 {
                    self.pairs.push((d2, ti as u32, ci as u32));
                }
            }
        }
        self.pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        self.assigned.clear();
        self.assigned.resize(centroids.len(), u32::MAX);
        for &(_, ti, ci) in &self.pairs {
            let t = &mut self.tracks[ti as usize];
            if t.matched || self.assigned[ci as usize] != u32::MAX {
                continue;
            }
            t.matched = true;
            self.assigned[ci as usize] = ti;
        }
        ids.clear();
        velocities.clear();
        let (alpha, beta) = (self.cfg.alpha, self.cfg.beta);
        for (ci, c) in centroids.iter().enumerate() {
            let ti = self.assigned[ci];
            if ti == u32::MAX {
                let id = self.next_id;
                self.next_id = self.next_id.wrapping_add(1).max(1);
                self.tracks.push(Track { id, pos: *c, vel: Vec3::zeros(), stamp_ns, hits: 1, matched: true });
                ids.push(id);
                velocities.push(Vec3::zeros());
                continue;
            }
            let t = &mut self.tracks[ti as usize];
            let dt = stamp_ns.saturating_sub(t.stamp_ns) as f64 * 1e-9;
            if dt > 0.0 {
                if t.hits == 1 {
                    t.vel = (c - t.pos) / dt;
                    t.pos = *c;
                } else {
                    let pred = t.pos + t.vel * dt;
                    let r = c - pred;
                    t.pos = pred + r * alpha;
                    t.vel += r * (beta / dt);
                }
                t.hits += 1;
                t.stamp_ns = stamp_ns;
            }
            ids.push(t.id);
            velocities.push(t.vel);
        }
        let timeout_ns = (self.cfg.timeout_s * 1e9) as u64;
        self.tracks.retain(|t| t.matched || stamp_ns.saturating_sub(t.stamp_ns) <= timeout_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_velocity_is_tracked_with_one_id() {
        let mut tr = Tracker::new(TrackerConfig::default());
        let (mut ids, mut vel) = (Vec::new(), Vec::new());
        let v = Vec3::new(0.3, -0.1, 0.0);
        for k in 0..60u64 {
            let t = k * 33_333_333;
            let a = Vec3::new(0.5, 0.0, 0.2) + v * (t as f64 * 1e-9);
            let b = Vec3::new(-0.3, 0.4, 0.2);
            tr.update(t, &[b, a], &mut ids, &mut vel);
            if k > 0 {
                assert_eq!(ids, vec![1, 2]);
            }
        }
        assert!((vel[1] - v).norm() < 0.01, "{:?}", vel[1]);
        assert!(vel[0].norm() < 1e-9);
        // Gone for longer than the timeout: a new id when it comes back.
        tr.update(60 * 33_333_333 + 1_000_000_000, &[], &mut ids, &mut vel);
        tr.update(60 * 33_333_333 + 1_030_000_000, &[Vec3::new(-0.3, 0.4, 0.2)], &mut ids, &mut vel);
        assert_eq!(ids, vec![3]);
    }
}
