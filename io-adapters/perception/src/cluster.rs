//! DBSCAN over occupied voxels, accelerated by the voxel grid itself.
//!
//! The points are voxel centres, so the neighbours of a point within `eps`
//! are the voxels at a fixed set of integer offsets (those with
//! `|offset| * voxel <= eps`). A dense slot map over the grid, padded by the
//! neighbourhood radius so no bounds checks are needed, turns each neighbour
//! query into `|offsets|` array reads: O(points * offsets) in total.
//!
//! Standard DBSCAN semantics: a point is *core* when at least `min_points`
//! points (itself included) lie within `eps`; clusters are the connected
//! components of core points (two core points are connected when within
//! `eps`), each with the non-core points within `eps` of one of its core
//! points (*border* points, given to the first cluster that reaches them);
//! the rest is noise.

/// Label of a point that belongs to no cluster.
pub const NOISE: u32 = u32::MAX;
const EMPTY: u32 = u32::MAX;

pub(crate) struct GridDbscan {
    /// Padded grid size.
    pdims: [usize; 3],
    border: usize,
    /// Point index per padded voxel, `EMPTY` where none.
    slot: Vec<u32>,
    offsets: Vec<isize>,
    /// Padded linear index per point.
    pidx: Vec<u32>,
    core: Vec<bool>,
    /// Cluster per point ([`NOISE`] if none).
    pub labels: Vec<u32>,
    stack: Vec<u32>,
}

impl GridDbscan {
    /// For a grid of `dims` voxels of size `voxel` and a radius `eps` (metres).
    pub fn new(dims: [usize; 3], voxel: f64, eps: f64) -> Self {
        let reach = (eps / voxel + 1e-9).floor().max(1.0);
        let border = reach as usize;
        let pdims = [dims[0] + 2 * border, dims[1] + 2 * border, dims[2] + 2 * border];
        let mut offsets = Vec::new();
        let b = border as isize;
        let r2 = (eps / voxel).max(1.0).powi(2) + 1e-9;
        for dz in -b..=b {
            for dy in -b..=b {
                for dx in -b..=b {
                    if ((dx * dx + dy * dy + dz * dz) as f64) <= r2 {
                        offsets.push((dz * pdims[1] as isize + dy) * pdims[0] as isize + dx);
                    }
                }
            }
        }
        Self {
            pdims,
            border,
            slot: vec![EMPTY; pdims[0] * pdims[1] * pdims[2]],
            offsets,
            pidx: Vec::new(),
            core: Vec::new(),
            labels: Vec::new(),
            stack: Vec::new(),
        }
    }

    /// Cluster the voxels `points` (linear indices into a grid of `dims`).
    /// Returns the number of clusters; `labels[i]` is point `i`'s cluster.
    /// No allocation once the buffers have grown to the point count.
    #[inline(never)]
    pub fn run(&mut self, points: &[u32], dims: [usize; 3], min_points: usize) -> u32 {
        let [nx, ny, _] = dims;
        let [px, py, _] = self.pdims;
        let b = self.border;
        self.pidx.clear();
        for (i, &v) in points.iter().enumerate() {
            let v = v as usize;
            let (ix, iy, iz) = (v % nx, (v / nx) % ny, v / (nx * ny));
            let p = ((iz + b) * py + (iy + b)) * px + (ix + b);
            self.pidx.push(p as u32);
            self.slot[p] = i as u32;
        }
        self.core.clear();
        for &p in &self.pidx {
            let mut count = 0;
            for &o in &self.offsets {
                count += (self.slot[(p as isize + o) as usize] != EMPTY) as usize;
            }
            self.core.push(count >= min_points);
        }
        self.labels.clear();
        self.labels.resize(points.len(), NOISE);
        let mut clusters = 0u32;
        for seed in 0..points.len() {
            if !self.core[seed] || self.labels[seed] != NOISE {
                continue;
            }
            let label = clusters;
            clusters += 1;
            self.labels[seed] = label;
            self.stack.clear();
            self.stack.push(seed as u32);
            while let Some(i) = self.stack.pop() {
                let p = self.pidx[i as usize] as isize;
                for &o in &self.offsets {
                    let j = self.slot[(p + o) as usize];
                    if j == EMPTY || self.labels[j as usize] != NOISE {
                        continue;
                    }
                    self.labels[j as usize] = label;
                    if self.core[j as usize] {
                        self.stack.push(j);
                    }
                }
            }
        }
        for &p in &self.pidx {
            self.slot[p as usize] = EMPTY;
        }
        clusters
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_blobs_and_noise() {
        let dims = [20, 10, 10];
        let idx = |x: usize, y: usize, z: usize| ((z * 10 + y) * 20 + x) as u32;
        let mut pts = Vec::new();
        for x in 0..3 {
            for y in 0..3 {
                pts.push(idx(x, y, 0));
                pts.push(idx(x + 10, y + 5, 9));
            }
        }
        pts.push(idx(19, 0, 5)); // isolated
        let mut d = GridDbscan::new(dims, 0.01, 0.015);
        assert_eq!(d.run(&pts, dims, 4), 2);
        assert_eq!(d.labels[0], 0);
        assert_eq!(d.labels[1], 1);
        assert_eq!(*d.labels.last().unwrap(), NOISE);
        assert!(d.labels[..18].chunks(2).all(|c| c[0] == 0 && c[1] == 1));
        // Reusable: the slot map is clean again.
        assert_eq!(d.run(&pts[..18], dims, 4), 2);
        assert_eq!(d.run(&pts[..18], dims, 100), 0);
    }
}
