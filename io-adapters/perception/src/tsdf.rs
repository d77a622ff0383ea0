//! The truncated signed distance volume over the workspace box.
//!
//! Flat arrays, `x` fastest: `index = (iz * ny + iy) * nx + ix`; voxel
//! `(ix, iy, iz)` has its centre at `origin + (i + 0.5) * voxel`.
//!
//! * `sdf` (`f32`): the weighted mean of the projective, truncated and
//!   normalised signed distance (`+1` = free, at least one truncation in front
//!   of the surface; `0` = on the surface; negative = behind it). Starts at `+1`.
//! * `weight` (`u8`): observations, capped at `max_weight` (so the mean keeps
//!   a fixed gain of `1 / (max_weight + 1)` and new evidence, free space
//!   included, always moves it); 0 = never observed (or forgotten).
//! * `hit` (`u8`): the update generation in which a depth point of the
//!   current frames fell into the voxel.
//!
//! Integration projects each voxel of the camera frustum into the (filtered)
//! depth image (nearest pixel, row-clipped to the frustum so no time is spent
//! outside it): a voxel within the truncation band of the surface gets the
//! band value, one in front of it gets `+1` (free-space carving), one farther
//! behind than the truncation is left alone (occluded). A robot pixel (stored
//! as `-depth` by the self-filter) carves the free space in front of the
//! robot and nothing else.

use super::camera::{CameraCache, CameraModel};
use rt_core::math::Vec3;

pub(crate) struct Tsdf {
    pub origin: Vec3,
    pub voxel: f64,
    pub dims: [usize; 3],
    pub sdf: Vec<f32>,
    pub weight: Vec<u8>,
    pub hit: Vec<u8>,
    gen: u8,
    trunc: f32,
    max_weight: u8,
    /// `inv[k] = 1 / k`.
    inv: [f32; 257],
    /// Blocks of `BLOCK^3` voxels: grid size.
    bdims: [usize; 3],
    /// Every voxel of the block is free (`sdf == 1`) at full weight.
    saturated: Vec<bool>,
    /// The generation in which a depth point fell into the block.
    block_hit: Vec<u8>,
    /// Per 8 x 8 pixel tile of the current image: the smallest and largest
    /// `|depth|` (no reading: +inf for the smallest, 0 for the largest).
    tile_min: Vec<f32>,
    tile_max: Vec<f32>,
    /// Skip blocks the image cannot change (off only to test that skipping
    /// changes nothing).
    skip_blocks: bool,
}

/// Block edge, voxels.
const BLOCK: usize = 8;
/// Tile edge, pixels.
const TILE: usize = 8;
/// A mean that carving has brought above this is snapped to free (`1`).
const FREE_SNAP: f32 = 0.999;

/// Narrow `[lo, hi]` to the `i` with `a + b * i >= 0`.
#[inline]
fn clip(lo: &mut f64, hi: &mut f64, a: f64, b: f64) {
    if b.abs() < 1e-12 {
        if a < 0.0 {
            *lo = f64::INFINITY;
        }
    } else if b > 0.0 {
        *lo = lo.max(-a / b);
    } else {
        *hi = hi.min(-a / b);
    }
}

impl Tsdf {
    pub fn new(origin: Vec3, voxel: f64, dims: [usize; 3], trunc_m: f64, max_weight: u8) -> Self {
        let n = dims[0] * dims[1] * dims[2];
        let mut inv = [0.0f32; 257];
        for (k, x) in inv.iter_mut().enumerate().skip(1) {
            *x = 1.0 / k as f32;
        }
        let bdims = [dims[0].div_ceil(BLOCK), dims[1].div_ceil(BLOCK), dims[2].div_ceil(BLOCK)];
        let nb = bdims[0] * bdims[1] * bdims[2];
        Self {
            origin,
            voxel,
            dims,
            sdf: vec![1.0; n],
            weight: vec![0; n],
            hit: vec![0; n],
            gen: 0,
            trunc: trunc_m as f32,
            max_weight: max_weight.max(1),
            inv,
            bdims,
            saturated: vec![false; nb],
            block_hit: vec![0; nb],
            tile_min: Vec::new(),
            tile_max: Vec::new(),
            skip_blocks: true,
        }
    }

    /// Forget everything.
    pub fn reset(&mut self) {
        self.sdf.fill(1.0);
        self.weight.fill(0);
        self.hit.fill(0);
        self.saturated.fill(false);
        self.block_hit.fill(0);
        self.gen = 0;
    }

    /// Start an update: depth points marked from now on are "current".
    pub fn begin_update(&mut self) {
        self.gen = self.gen.wrapping_add(1);
        if self.gen == 0 {
            self.hit.fill(0);
            self.block_hit.fill(0);
            self.gen = 1;
        }
    }

    /// The centre of voxel `index`.
    #[inline]
    pub fn center(&self, index: usize) -> Vec3 {
        let [nx, ny, _] = self.dims;
        let ix = index % nx;
        let iy = (index / nx) % ny;
        let iz = index / (nx * ny);
        self.origin + Vec3::new(ix as f64 + 0.5, iy as f64 + 0.5, iz as f64 + 0.5) * self.voxel
    }

    /// The min / max `|depth|` per tile of `depth`.
    #[inline(never)]
    fn build_tiles(&mut self, cam: &CameraModel, depth: &[f32]) {
        let (tw, th) = (cam.width.div_ceil(TILE), cam.height.div_ceil(TILE));
        self.tile_min.clear();
        self.tile_min.resize(tw * th, f32::INFINITY);
        self.tile_max.clear();
        self.tile_max.resize(tw * th, 0.0);
        for (v, row) in depth.chunks_exact(cam.width).enumerate() {
            let t0 = (v / TILE) * tw;
            for (tu, chunk) in row.chunks(TILE).enumerate() {
                let (mut lo, mut hi) = (f32::INFINITY, 0.0f32);
                for &d in chunk {
                    let a = d.abs();
                    if a > 0.0 {
                        lo = lo.min(a);
                    }
                    hi = hi.max(a);
                }
                let t = t0 + tu;
                self.tile_min[t] = self.tile_min[t].min(lo);
                self.tile_max[t] = self.tile_max[t].max(hi);
            }
        }
    }

    /// Integrate one filtered depth image (see the module docs). `near` is
    /// the closest depth considered. O(voxels of the blocks near the observed
    /// surfaces or not yet free), no allocation once the tile buffers exist.
    ///
    /// A block of `BLOCK^3` voxels is skipped when the image cannot change
    /// it: every pixel its voxels project to is nearer than the block by more
    /// than the truncation (occluded) or has no reading; or the block is
    /// already free at full weight and every pixel sees farther than the
    /// block plus the truncation (it would get free observations only).
    #[inline(never)]
    pub fn integrate(&mut self, cam: &CameraModel, cache: &CameraCache, depth: &[f32], near: f64) {
        self.build_tiles(cam, depth);
        let [nx, ny, nz] = self.dims;
        let [bnx, bny, bnz] = self.bdims;
        let r = cache.camera_t_world.rot;
        let t = cache.camera_t_world.pos;
        let vx = self.voxel;
        let (dxc, dyc, dzc) = (r.column(0) * vx, r.column(1) * vx, r.column(2) * vx);
        let (fx, fy, cx, cy) = (cam.fx, cam.fy, cam.cx, cam.cy);
        let (w, h) = (cam.width as f64, cam.height as f64);
        let (fxf, fyf, cxp, cyp) = (fx as f32, fy as f32, (cx + 0.5) as f32, (cy + 0.5) as f32);
        let (wu, hu) = (cam.width as u32, cam.height as u32);
        let tw = cam.width.div_ceil(TILE);
        let trunc = self.trunc;
        let inv_trunc = 1.0 / trunc;
        let maxw = self.max_weight;
        let (dxf, dyf, dzf) = (dxc.x as f32, dxc.y as f32, dxc.z as f32);
        // Camera-frame centre of voxel (0, 0, 0).
        let a000 = r * (self.origin + Vec3::new(0.5, 0.5, 0.5) * vx) + t;
        for bz in 0..bnz {
            for by in 0..bny {
                for bx in 0..bnx {
                    let b = (bz * bny + by) * bnx + bx;
                    let (x0, y0, z0) = (bx * BLOCK, by * BLOCK, bz * BLOCK);
                    let (x1, y1, z1) = ((x0 + BLOCK).min(nx), (y0 + BLOCK).min(ny), (z0 + BLOCK).min(nz));
                    // The block's voxel centres span the box of these corners.
                    let (mut zlo, mut zhi) = (f64::INFINITY, f64::NEG_INFINITY);
                    let (mut ulo, mut uhi, mut vlo, mut vhi) =
                        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
                    for k in 0..8 {
                        let ix = if k & 1 == 0 { x0 } else { x1 - 1 };
                        let iy = if k & 2 == 0 { y0 } else { y1 - 1 };
                        let iz = if k & 4 == 0 { z0 } else { z1 - 1 };
                        let p = a000 + dxc * ix as f64 + dyc * iy as f64 + dzc * iz as f64;
                        zlo = zlo.min(p.z);
                        zhi = zhi.max(p.z);
                        if p.z > near {
                            let (u, v) = (fx * p.x / p.z + cx, fy * p.y / p.z + cy);
                            ulo = ulo.min(u);
                            uhi = uhi.max(u);
                            vlo = vlo.min(v);
                            vhi = vhi.max(v);
                        }
                    }
                    if zhi <= near && self.skip_blocks {
                        continue; // Behind the camera.
                    }
                    let mut inside = false;
                    if zlo > near {
                        let (pu0, pu1) = ((ulo + 0.5).floor(), (uhi + 0.5).floor());
                        let (pv0, pv1) = ((vlo + 0.5).floor(), (vhi + 0.5).floor());
                        let off = pu1 < 0.0 || pv1 < 0.0 || pu0 > w - 1.0 || pv0 > h - 1.0;
                        if off && self.skip_blocks {
                            continue; // Off the image.
                        }
                        inside = pu0 >= 0.0 && pv0 >= 0.0 && pu1 <= w - 1.0 && pv1 <= h - 1.0;
                        if !self.skip_blocks || off {
                            inside = false;
                        }
                        let (u0, u1) = (pu0.max(0.0) as usize / TILE, pu1.min(w - 1.0) as usize / TILE);
                        let (v0, v1) = (pv0.max(0.0) as usize / TILE, pv1.min(h - 1.0) as usize / TILE);
                        let (mut tmin, mut tmax) = (f32::INFINITY, 0.0f32);
                        for tv in v0..=v1 {
                            for tu in u0..=u1 {
                                tmin = tmin.min(self.tile_min[tv * tw + tu]);
                                tmax = tmax.max(self.tile_max[tv * tw + tu]);
                            }
                        }
                        if !self.skip_blocks || off {
                            // Process the block in full (reference mode).
                        } else if (tmax as f64) < zlo - trunc as f64 {
                            continue; // Occluded or no reading everywhere.
                        } else if self.saturated[b] && (tmin as f64) > zhi + trunc as f64 {
                            continue; // Free, and seen free again.
                        }
                    }
                    for iz in z0..z1 {
                        for iy in y0..y1 {
                            let a = a000 + dxc * x0 as f64 + dyc * iy as f64 + dzc * iz as f64;
                            let (mut lo, mut hi) = (0.0f64, (x1 - x0 - 1) as f64);
                            if !inside {
                                let d = dxc;
                                clip(&mut lo, &mut hi, a.z - near, d.z);
                                clip(&mut lo, &mut hi, fx * a.x + (cx + 0.5) * a.z, fx * d.x + (cx + 0.5) * d.z);
                                clip(
                                    &mut lo,
                                    &mut hi,
                                    (w - 0.5 - cx) * a.z - fx * a.x,
                                    (w - 0.5 - cx) * d.z - fx * d.x,
                                );
                                clip(&mut lo, &mut hi, fy * a.y + (cy + 0.5) * a.z, fy * d.y + (cy + 0.5) * d.z);
                                clip(
                                    &mut lo,
                                    &mut hi,
                                    (h - 0.5 - cy) * a.z - fy * a.y,
                                    (h - 0.5 - cy) * d.z - fy * d.y,
                                );
                                if lo > hi {
                                    continue;
                                }
                            }
                            let (i0, i1) = (lo.ceil().max(0.0) as usize, hi.floor().min((x1 - x0 - 1) as f64) as usize);
                            if i0 > i1 {
                                continue;
                            }
                            let base = (iz * ny + iy) * nx + x0;
                            let (ax, ay, az) = (a.x as f32, a.y as f32, a.z as f32);
                            let sdf = &mut self.sdf[base..base + (x1 - x0)];
                            let weight = &mut self.weight[base..base + (x1 - x0)];
                            // Phase 1 (vectorisable): the pixel of each voxel of the row
                            // (`u32::MAX` when off the image or behind the camera).
                            let mut pix = [u32::MAX; BLOCK];
                            let mut zs = [0.0f32; BLOCK];
                            for k in 0..BLOCK {
                                let fi = k as f32;
                                let z = az + fi * dzf;
                                let inv_z = 1.0 / z;
                                let u = (fxf * (ax + fi * dxf) * inv_z + cxp) as i32;
                                let v = (fyf * (ay + fi * dyf) * inv_z + cyp) as i32;
                                let ok = ((u as u32) < wu) & ((v as u32) < hu) & (z > 0.0);
                                pix[k] = if ok { v as u32 * wu + u as u32 } else { u32::MAX };
                                zs[k] = z;
                            }
                            // Phase 2: look up and update.
                            for ix in i0..=i1 {
                                let p = pix[ix];
                                if p == u32::MAX {
                                    continue;
                                }
                                let z = zs[ix];
                                let dm = depth[p as usize];
                                let obs = if dm > 0.0 {
                                    let s = dm - z;
                                    if s < -trunc {
                                        continue;
                                    }
                                    (s * inv_trunc).min(1.0)
                                } else if dm < 0.0 {
                                    if z > -dm - trunc {
                                        continue;
                                    }
                                    1.0
                                } else {
                                    continue;
                                };
                                let wv = weight[ix];
                                let old = sdf[ix];
                                if obs >= 1.0 && old >= 1.0 && wv >= maxw {
                                    continue;
                                }
                                let mut new = (old * wv as f32 + obs) * self.inv[wv as usize + 1];
                                if new > FREE_SNAP {
                                    new = 1.0;
                                }
                                sdf[ix] = new;
                                weight[ix] = if wv < maxw { wv + 1 } else { maxw };
                            }
                        }
                    }
                    let mut sat = true;
                    for iz in z0..z1 {
                        for iy in y0..y1 {
                            let base = (iz * ny + iy) * nx;
                            let (s, wgt) = (&self.sdf[base + x0..base + x1], &self.weight[base + x0..base + x1]);
                            for k in 0..s.len() {
                                sat &= (s[k] >= 1.0) & (wgt[k] >= maxw);
                            }
                        }
                    }
                    self.saturated[b] = sat;
                }
            }
        }
    }

    /// Mark the voxel of every (non-robot) depth point of one filtered image
    /// as hit in the current generation. O(pixels), no allocation.
    #[inline(never)]
    pub fn mark_hits(&mut self, cam: &CameraModel, cache: &CameraCache, depth: &[f32]) {
        let wt = &cam.world_t_camera;
        let s = 1.0 / self.voxel;
        let m = wt.rot * s;
        let b = (wt.pos - self.origin) * s;
        let (m0x, m0y, m0z) = (m[(0, 0)] as f32, m[(1, 0)] as f32, m[(2, 0)] as f32);
        let (bx, by, bz) = (b.x as f32, b.y as f32, b.z as f32);
        let [nx, ny, nz] = self.dims;
        let (nxf, nyf, nzf) = (nx as f32, ny as f32, nz as f32);
        let g = self.gen;
        let [bnx, bny, _] = self.bdims;
        for (v, row) in depth.chunks_exact(cam.width).enumerate() {
            let ry = cache.ray_y[v] as f64;
            let rb = m * Vec3::new(0.0, ry, 1.0);
            let (rbx, rby, rbz) = (rb.x as f32, rb.y as f32, rb.z as f32);
            for (&d, &rx) in row.iter().zip(&cache.ray_x) {
                if d <= 0.0 {
                    continue;
                }
                let gx = d * (rbx + rx * m0x) + bx;
                let gy = d * (rby + rx * m0y) + by;
                let gz = d * (rbz + rx * m0z) + bz;
                if gx >= 0.0 && gy >= 0.0 && gz >= 0.0 && gx < nxf && gy < nyf && gz < nzf {
                    let (ix, iy, iz) = (gx as usize, gy as usize, gz as usize);
                    self.hit[(iz * ny + iy) * nx + ix] = g;
                    self.block_hit[((iz / BLOCK) * bny + iy / BLOCK) * bnx + ix / BLOCK] = g;
                }
            }
        }
    }

    /// Lower the weight of every voxel that is not free by one (forgetting
    /// what is no longer observed; a free voxel is never occupied whatever
    /// its weight, so free blocks stay saturated).
    #[inline(never)]
    pub fn decay(&mut self) {
        for (w, s) in self.weight.iter_mut().zip(&self.sdf) {
            *w = if *s < 1.0 { w.saturating_sub(1) } else { *w };
        }
    }

    /// Collect the occupied voxels, in index order: hit in the current
    /// generation, or observed at least `min_weight` times with
    /// `|sdf| <= band` (normalised). Blocks that are free at full weight and
    /// hold no current depth point are skipped. O(voxels of the other
    /// blocks), no allocation beyond `out`'s capacity.
    #[inline(never)]
    pub fn occupied(&self, band: f32, min_weight: u8, out: &mut Vec<u32>) {
        out.clear();
        let g = self.gen;
        let [nx, ny, nz] = self.dims;
        let [bnx, bny, _] = self.bdims;
        for iz in 0..nz {
            for iy in 0..ny {
                let brow = ((iz / BLOCK) * bny + iy / BLOCK) * bnx;
                let base = (iz * ny + iy) * nx;
                for bx in 0..bnx {
                    if self.saturated[brow + bx] && self.block_hit[brow + bx] != g {
                        continue;
                    }
                    let (x0, x1) = (base + bx * BLOCK, base + (bx * BLOCK + BLOCK).min(nx));
                    for i in x0..x1 {
                        if self.hit[i] == g || (self.weight[i] >= min_weight && self.sdf[i].abs() <= band) {
                            out.push(i as u32);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::look_at;
    use crate::sim::{render, Shape, SimObject, SimScene};
    use rt_core::geometry::Sphere;

    /// Skipping blocks gives bit-identical volumes to processing every block.
    #[test]
    fn block_skipping_changes_nothing() {
        let cams: Vec<CameraModel> = [Vec3::new(1.2, 0.1, 0.8), Vec3::new(0.3, -1.0, 0.7)]
            .iter()
            .map(|e| CameraModel::with_fov("c", 160, 120, 1.2, look_at(*e, Vec3::new(0.4, 0.0, 0.2), Vec3::z())))
            .collect();
        let caches: Vec<CameraCache> = cams.iter().map(CameraCache::new).collect();
        let scene = SimScene {
            table_height: Some(0.0),
            objects: vec![
                SimObject::moving(
                    Shape::Sphere(Sphere { center: Vec3::new(0.5, -0.3, 0.2), radius: 0.08 }),
                    Vec3::new(0.0, 0.6, 0.0),
                ),
                SimObject {
                    vanish_s: 0.3,
                    ..SimObject::fixed(Shape::Sphere(Sphere { center: Vec3::new(0.3, 0.2, 0.3), radius: 0.05 }))
                },
            ],
        };
        let new = || Tsdf::new(Vec3::new(-0.1, -0.5, 0.02), 0.02, [37, 50, 30], 0.06, 8);
        let (mut fast, mut full) = (new(), new());
        full.skip_blocks = false;
        let mut depth = Vec::new();
        let mut skipped_any = false;
        for k in 0..20 {
            let snap = scene.snapshot(k as f64 / 30.0, None);
            for (c, cache) in cams.iter().zip(&caches) {
                render(c, &snap, 4.0, None, &mut depth, None);
                if k % 3 == 0 {
                    // Some robot pixels (free only) and no-readings.
                    for d in depth.iter_mut().step_by(7) {
                        *d = -*d;
                    }
                    for d in depth.iter_mut().step_by(11) {
                        *d = 0.0;
                    }
                }
                fast.integrate(c, cache, &depth, 0.1);
                full.integrate(c, cache, &depth, 0.1);
            }
            if k == 10 {
                fast.decay();
                full.decay();
            }
            assert!(fast.sdf == full.sdf && fast.weight == full.weight, "update {k}");
            skipped_any |= fast.saturated.iter().any(|s| *s);
        }
        assert!(skipped_any);
        assert!(fast.weight.iter().any(|w| *w > 0));
    }
}
