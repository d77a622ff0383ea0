//! The collision model, once for every mode: the robot's spheres grouped by
//! frame with their motion bounds, the broad phase's pair test, the narrow
//! phase's per-pair pieces (wrench, penalty band, velocity-damper target,
//! first-iterate distance), the per-frame accumulation of the Gauss-Newton
//! terms and their fold through the joint twists, and the hard rows (one per
//! (frame, obstacle), the closest).
//!
//! A distance's gradient along `u` at point `p` of a frame after joint `j` is
//! `w . s_j`, with the wrench `w = (u, p x u)` and the joint's twist `s_j`
//! (origin velocity, angular velocity). The collision terms' Gauss-Newton
//! Hessian `sum w_c a a^T` is then `S^T (sum w_c w w^T) S`, accumulated per
//! frame as 6 x 6 sums ([`FrameWrenches`]) and mapped through the twists once.
//!
//! Everything here is wait-free and allocation-free; each item states its
//! bound. The modes decide which pairs to measure and where the obstacles
//! are (single-step: predicted once per cycle; horizon: per knot).

use super::config::{KnotPrediction, SolverConfig};
use crate::geometry::Primitive;
use crate::kinematics::Kinematics;
use crate::math::{sqrt, Vec3};
use crate::model::{JointKind, JointVector, RobotModel, MAX_FRAMES, MAX_JOINTS, MAX_SPHERES};
use crate::obstacles::{Obstacle, ObstacleBuffer, MAX_OBSTACLES};
use crate::qp::{Row, VecN, MAX_ROWS};

/// Extra reach of the broad phase (metres), so that its candidates serve the
/// following cycles while the robot's points move less than this from where
/// they were when it ran.
pub(super) const BROAD_PHASE_SLACK_M: f64 = 0.05;

/// A conservative bound on how far any robot point moves per unit of joint
/// motion (metres per radian): the arm's reach.
const MOTION_BOUND_M: f64 = 1.3;

/// Row and column of each entry of a packed upper triangle of a 6 x 6 matrix.
const TRI_A: [usize; 21] = [0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 4, 4, 5];
const TRI_B: [usize; 21] = [0, 1, 2, 3, 4, 5, 1, 2, 3, 4, 5, 2, 3, 4, 5, 3, 4, 5, 4, 5, 5];

/// A wrench `(u, p x u)`: a unit direction `u` applied at a point `p`.
pub(super) type Wrench = [f64; 6];

/// Each joint's twist (origin velocity, angular velocity), world frame.
pub(super) type Twists = [[f64; 6]; MAX_JOINTS];

/// A (sphere, obstacle) pair the broad phase keeps.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Candidate {
    /// The robot sphere's index in the model.
    pub(super) sphere: u8,
    /// The obstacle's index in the buffer.
    pub(super) obstacle: u8,
    /// Distance at the cycle's first iterate (the warm start; horizon: knot
    /// 1's); NaN until computed.
    pub(super) d0: f64,
}

/// The robot's collision spheres as the broad and narrow phases read them:
/// grouped by frame, each frame's bounding sphere, and how far a frame's
/// points move per unit of each joint. Built once (not real-time); a plain
/// fixed-size value.
#[derive(Clone)]
pub(super) struct SphereLayout {
    /// Bounding sphere (frame coordinates) of each frame's spheres (radius
    /// -1: none).
    frame_bound: [(Vec3, f64); MAX_FRAMES],
    /// `lever[f][j]`: how far any sphere centre of frame `f` moves per unit
    /// of joint `j` (metres per radian), from the link lengths.
    lever: [[f64; MAX_JOINTS]; MAX_FRAMES],
    /// Sphere indices grouped by frame (ascending within a frame).
    frame_spheres: [u8; MAX_SPHERES],
    /// `frame_spheres[frame_start[f]..frame_start[f + 1]]` are frame `f`'s spheres.
    frame_start: [u8; MAX_FRAMES + 1],
}

impl SphereLayout {
    /// The layout of `model`'s spheres. Not real-time (called once).
    pub(super) fn new(model: &RobotModel) -> Self {
        let (frame_spheres, frame_start) = frame_sphere_lists(model);
        Self { frame_bound: frame_bounds(model), lever: lever_bounds(model), frame_spheres, frame_start }
    }

    /// Frame `f`'s bounding sphere (centre in frame coordinates, radius
    /// covering its spheres' surfaces; radius -1: the frame has none).
    /// Wait-free, O(1).
    #[inline(always)]
    pub(super) fn frame_bound(&self, f: usize) -> (Vec3, f64) {
        self.frame_bound.get(f).copied().unwrap_or((Vec3::zeros(), -1.0))
    }

    /// For each frame `f` of the chain, `sum_{j < f} lever[f][j] * mag[j]`: how
    /// far its points may move for joint excursions `mag` (non-negative).
    /// Frame 0 and frames past `dof` get 0. Wait-free, O(dof^2).
    pub(super) fn lever_sum(&self, dof: usize, mag: &[f64; MAX_JOINTS]) -> [f64; MAX_FRAMES] {
        let mut out = [0.0f64; MAX_FRAMES];
        for f in 1..=dof {
            let mut a = 0.0;
            for j in 0..f {
                a += self.lever[f][j] * mag[j];
            }
            out[f] = a;
        }
        out
    }

    /// How far each frame's points may have moved from `from` to `q` (a
    /// lower bound on a distance's change without computing it).
    /// Wait-free, O(dof^2).
    #[inline(always)]
    pub(super) fn motion(&self, dof: usize, from: &JointVector, q: &JointVector) -> [f64; MAX_FRAMES] {
        let mut dq = [0.0f64; MAX_JOINTS];
        for i in 0..dof {
            dq[i] = (q[i] - from[i]).abs();
        }
        self.lever_sum(dof, &dq)
    }

    /// The broad phase's test of frame `f` (`kin` and `centres` at the
    /// configuration tested): for every obstacle of `scene`, every sphere of
    /// the frame whose distance lower bound is at most `reach` goes to
    /// `keep(sphere, obstacle, bound)`. Obstacles are seen moved by
    /// `velocity * pred.tau_s` and grown by `pred.margin_growth_m`
    /// ([`AS_MEASURED`]: as in the buffer); a half-space never constrains the
    /// first moving link, and its bound is its exact distance. Wait-free,
    /// O(obstacles * spheres of f).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) fn frame_pairs(
        &self,
        model: &RobotModel,
        kin: &Kinematics,
        centres: &[Vec3; MAX_SPHERES],
        f: usize,
        scene: &Scene<'_>,
        reach: f64,
        pred: &KnotPrediction,
        mut keep: impl FnMut(usize, usize, f64),
    ) {
        let (obstacles, bounds, tau_s, growth_m) = (scene.obstacles, &scene.bounds, pred.tau_s, pred.margin_growth_m);
        let (c_local, r_frame) = self.frame_bound[f];
        if r_frame < 0.0 {
            return;
        }
        let c_frame = kin.world_t_frame[f].transform_point(&c_local);
        let group = &self.frame_spheres[self.frame_start[f] as usize..self.frame_start[f + 1] as usize];
        let spheres = model.spheres();
        for (k, o) in obstacles.iter().enumerate() {
            let off = o.velocity * tau_s;
            let (oc, or) = bounds[k];
            let is_half = matches!(o.primitive, Primitive::HalfSpace(_));
            if is_half {
                // The table half-space never constrains the first moving link.
                if f <= 1 {
                    continue;
                }
            } else {
                let lim = reach + growth_m + or + r_frame;
                if (oc + off - c_frame).norm_squared() > lim * lim {
                    continue;
                }
            }
            for &si in group {
                let si = si as usize;
                let s = &spheres[si];
                let p = centres[si] - off;
                let lb = if is_half {
                    o.primitive.distance_to_sphere(&p, s.radius).distance
                } else {
                    let lim = reach + growth_m + or + s.radius;
                    let d2 = (oc - p).norm_squared();
                    if d2 > lim * lim {
                        continue;
                    }
                    sqrt(d2) - or - s.radius
                } - growth_m;
                // (A NaN bound is never kept.)
                if lb <= reach {
                    keep(si, k, lb);
                }
            }
        }
    }
}

/// Bounding sphere (frame coordinates) of each frame's collision spheres.
fn frame_bounds(model: &RobotModel) -> [(Vec3, f64); MAX_FRAMES] {
    let mut out = [(Vec3::zeros(), -1.0); MAX_FRAMES];
    for f in 0..=model.dof() {
        let mut sum = Vec3::zeros();
        let mut n = 0.0;
        for s in model.spheres().iter().filter(|s| s.frame as usize == f) {
            sum += s.center_frame;
            n += 1.0;
        }
        if n == 0.0 {
            continue;
        }
        let c = sum / n;
        let mut r = 0.0f64;
        for s in model.spheres().iter().filter(|s| s.frame as usize == f) {
            r = r.max((s.center_frame - c).norm() + s.radius);
        }
        out[f] = (c, r);
    }
    out
}

/// `out[f][j]`: a bound on how far any sphere centre of frame `f` moves per
/// unit of joint `j < f`, whatever the configuration: the link offsets from
/// joint `j`'s axis to the frame plus the farthest sphere centre (prismatic
/// joints: 1, and their travel in between), at most [`MOTION_BOUND_M`].
fn lever_bounds(model: &RobotModel) -> [[f64; MAX_JOINTS]; MAX_FRAMES] {
    let n = model.dof();
    let joints = model.joints();
    let mut ext = [0.0f64; MAX_FRAMES];
    for s in model.spheres() {
        let f = s.frame as usize;
        if f < MAX_FRAMES {
            ext[f] = ext[f].max(s.center_frame.norm());
        }
    }
    let mut out = [[0.0; MAX_JOINTS]; MAX_FRAMES];
    for f in 1..=n {
        for j in 0..f {
            let l = if joints[j].kind == JointKind::Prismatic {
                1.0
            } else {
                let mut r = ext[f];
                for m in (j + 1)..f {
                    r += joints[m].origin.pos.norm();
                    if joints[m].kind == JointKind::Prismatic {
                        r += joints[m].limits.q_min.abs().max(joints[m].limits.q_max.abs());
                    }
                }
                r
            };
            // Not finite (e.g. an unbounded prismatic joint): the arm's reach.
            out[f][j] = if l.is_finite() { l.min(MOTION_BOUND_M) } else { MOTION_BOUND_M };
        }
    }
    out
}

/// Sphere indices grouped by frame, and where each frame's group starts.
fn frame_sphere_lists(model: &RobotModel) -> ([u8; MAX_SPHERES], [u8; MAX_FRAMES + 1]) {
    let mut list = [0u8; MAX_SPHERES];
    let mut start = [0u8; MAX_FRAMES + 1];
    let mut k = 0usize;
    for f in 0..MAX_FRAMES {
        start[f] = k as u8;
        for (si, s) in model.spheres().iter().enumerate() {
            if s.frame as usize == f && k < MAX_SPHERES {
                list[k] = si as u8;
                k += 1;
            }
        }
    }
    start[MAX_FRAMES] = k as u8;
    (list, start)
}

/// A prediction that leaves the obstacles as measured (no shift, no growth).
pub(super) const AS_MEASURED: KnotPrediction = KnotPrediction { tau_s: 0.0, margin_growth_m: 0.0 };

/// The obstacles a broad phase tests, with their bounding spheres.
pub(super) struct Scene<'a> {
    obstacles: &'a [Obstacle],
    /// Bounding sphere of each obstacle (radius -1: none, e.g. a half-space).
    bounds: [(Vec3, f64); MAX_OBSTACLES],
}

/// Each obstacle's bounding sphere, as a [`Scene`] keeps them.
pub(super) type SceneBounds = [(Vec3, f64); MAX_OBSTACLES];

impl<'a> Scene<'a> {
    /// The bounding spheres of this scene (to build it again with
    /// [`Self::with_bounds`]). Wait-free, O(1).
    pub(super) fn bounds(&self) -> &SceneBounds {
        &self.bounds
    }

    /// The scene of `obstacles` with the `bounds` that [`Self::new`] gave
    /// them. Wait-free, O(obstacle capacity) (a copy).
    pub(super) fn with_bounds(obstacles: &'a [Obstacle], bounds: &SceneBounds) -> Self {
        Self { obstacles, bounds: *bounds }
    }

    /// The scene of `obstacles`. Wait-free, O(obstacles).
    pub(super) fn new(obstacles: &'a [Obstacle]) -> Self {
        let mut bounds = [(Vec3::zeros(), -1.0f64); MAX_OBSTACLES];
        for (o, b) in obstacles.iter().zip(bounds.iter_mut()) {
            if let Some(s) = o.primitive.bounding_sphere() {
                *b = s;
            }
        }
        Self { obstacles, bounds }
    }
}

/// The obstacles a solver last took, and the lookahead it took them with:
/// tells whether a cycle's obstacles are new. A plain fixed-size value.
#[derive(Clone, Copy)]
pub(super) struct ObstacleInput {
    /// The buffer as given (not predicted).
    pub(super) buffer: ObstacleBuffer,
    dt: f64,
    valid: bool,
}

impl ObstacleInput {
    /// Nothing taken yet. Wait-free, O(obstacle capacity).
    pub(super) const fn new() -> Self {
        Self { buffer: ObstacleBuffer::new(), dt: f64::NAN, valid: false }
    }

    /// Forget what was taken: the next [`Self::update`] reports a change. Wait-free, O(1).
    pub(super) fn invalidate(&mut self) {
        self.valid = false;
    }

    /// Take `obstacles` with lookahead `dt`; returns whether they (or the
    /// lookahead, to the bit) differ from the last taken. Wait-free,
    /// O(obstacles) (O(1) when the buffer's version is unchanged).
    pub(super) fn update(&mut self, obstacles: &ObstacleBuffer, dt: f64) -> bool {
        if self.valid
            && self.dt.to_bits() == dt.to_bits()
            && self.buffer.frame == obstacles.frame
            && self.buffer.same_obstacles(obstacles)
        {
            return false;
        }
        self.buffer = *obstacles;
        self.dt = dt;
        self.valid = true;
        true
    }
}

/// Each joint's twist at `kin`: `(o x z, z)` for a revolute or continuous
/// joint, `(z, 0)` for a prismatic one. Wait-free, O(dof).
pub(super) fn joint_twists(model: &RobotModel, kin: &Kinematics) -> Twists {
    let mut twist = [[0.0f64; 6]; MAX_JOINTS];
    for (j, joint) in model.joints().iter().enumerate() {
        let f = &kin.world_t_frame[j + 1];
        let z = f.rot.column(2).into_owned();
        twist[j] = match joint.kind {
            JointKind::Revolute | JointKind::Continuous => {
                let v = f.pos.cross(&z);
                [v.x, v.y, v.z, z.x, z.y, z.z]
            }
            JointKind::Prismatic => [z.x, z.y, z.z, 0.0, 0.0, 0.0],
        };
    }
    twist
}

/// The wrench `(u, p x u)` of direction `u` at point `p`. Wait-free, O(1).
#[inline(always)]
pub(super) fn wrench(p: &Vec3, u: &Vec3) -> Wrench {
    let pu = p.cross(u);
    [u.x, u.y, u.z, pu.x, pu.y, pu.z]
}

/// `w . s`: the rate of a distance with wrench `w` per unit of the joint with
/// twist `s`. Wait-free, O(1).
#[inline(always)]
pub(super) fn wrench_rate(w: &Wrench, s: &[f64; 6]) -> f64 {
    w[0] * s[0] + w[1] * s[1] + w[2] * s[2] + w[3] * s[3] + w[4] * s[4] + w[5] * s[5]
}

/// Where the collision penalty of a pair starts: `d_hard` plus
/// `collision_penalty_band_m` plus `collision_penalty_lead_s` times the
/// obstacle's closing speed (`closing_m_per_s`, positive when it comes nearer),
/// at most `collision_influence_m`. Wait-free, O(1).
#[inline]
pub(super) fn penalty_band(cfg: &SolverConfig, d_hard: f64, closing_m_per_s: f64) -> f64 {
    (d_hard + cfg.collision_penalty_band_m + cfg.collision_penalty_lead_s * closing_m_per_s.max(0.0))
        .min(cfg.collision_influence_m)
}

/// The collision penalty's residual `band - d` of a pair at distance `d`
/// while `d` is below the band ([`penalty_band`]); `None` beyond it.
/// Wait-free, O(1).
#[inline(always)]
pub(super) fn penalty_residual(cfg: &SolverConfig, d_hard: f64, d: f64, closing_m_per_s: f64) -> Option<f64> {
    let pen = penalty_band(cfg, d_hard, closing_m_per_s);
    if d < pen {
        Some(pen - d)
    } else {
        None
    }
}

/// How far `d` is inside the hard margin (0 outside it): the measure of a
/// configuration's infeasibility. Wait-free, O(1).
#[inline(always)]
pub(super) fn hard_violation(d: f64, d_hard: f64) -> f64 {
    if d < d_hard {
        d_hard - d
    } else {
        0.0
    }
}

/// The velocity damper's target for a pair that was at `d0` when the cycle
/// started: outside the hard margin the gap to it shrinks at most by
/// `rate` (per cycle, `collision_damper_rate_per_s * cycle_s`), inside it
/// the pair is pushed out by at most `push_max_m`. The hard row asks
/// `d + grad_d . dq >= target`. Wait-free, O(1).
#[inline(always)]
pub(super) fn damper_target(d0: f64, d_hard: f64, rate: f64, push_max_m: f64) -> f64 {
    if d0 >= d_hard {
        d0 - rate * (d0 - d_hard)
    } else {
        d0 + (d_hard - d0).min(push_max_m)
    }
}

/// A candidate's distance at the cycle's first iterate: `d` itself on the
/// first evaluation, else the cached value, else `at_first()` (measured once
/// and cached). Wait-free, O(1) plus one distance.
#[inline(always)]
pub(super) fn first_distance(c: &mut Candidate, first: bool, d: f64, at_first: impl FnOnce() -> f64) -> f64 {
    if first {
        c.d0 = d;
        d
    } else if c.d0.is_nan() {
        c.d0 = at_first();
        c.d0
    } else {
        c.d0
    }
}

/// The smallest of `min_dist` and the distances of the candidates `0..n`
/// whose lower bound (`bound(ci)`) was at least the influence distance (so
/// they were skipped) yet below the clearance found: the reported clearance
/// stays exact among the candidates. Wait-free, O(n) distances at most.
#[inline(always)]
pub(super) fn exact_clearance(
    n: usize,
    infl: f64,
    mut min_dist: f64,
    bound: impl Fn(usize) -> f64,
    mut distance: impl FnMut(usize) -> f64,
) -> f64 {
    for ci in 0..n {
        let b = bound(ci);
        if b < infl || b >= min_dist {
            continue;
        }
        let d = distance(ci);
        if d < min_dist {
            min_dist = d;
        }
    }
    min_dist
}

/// The collision terms of one configuration, per frame: packed upper
/// triangles of `sum w_c w w^T` and gradients `sum w_c r w` over wrenches on
/// frames `1..=top`. A plain fixed-size value.
pub(super) struct FrameWrenches {
    m: [[f64; 21]; MAX_FRAMES],
    g: [[f64; 6]; MAX_FRAMES],
    top: usize,
}

impl FrameWrenches {
    /// Nothing accumulated. Wait-free, O(frames).
    #[inline(always)]
    pub(super) fn new() -> Self {
        Self { m: [[0.0; 21]; MAX_FRAMES], g: [[0.0; 6]; MAX_FRAMES], top: 0 }
    }

    /// A pair on frame `f` is within the influence distance: the fold
    /// reaches its joints. Wait-free, O(1).
    #[inline(always)]
    pub(super) fn touch(&mut self, f: usize) {
        self.top = self.top.max(f);
    }

    /// The wrench of a pair within the influence distance at sphere centre
    /// `p` along the distance's gradient `u`, acting through frame `f`
    /// (which the fold then reaches). Wait-free, O(1).
    #[inline(always)]
    pub(super) fn pair(&mut self, p: &Vec3, u: &Vec3, f: usize) -> (Wrench, usize) {
        self.touch(f);
        (wrench(p, u), f)
    }

    /// One residual `r` of weight `weight` on wrench `w` at frame `f`
    /// (Hessian `weight w w^T`, gradient `weight r w`, the products formed
    /// as `(weight w) w` and `(weight w) r`). Wait-free, O(1).
    #[inline(always)]
    pub(super) fn add_residual(&mut self, f: usize, w: &Wrench, weight: f64, r: f64) {
        let mut ww = [0.0f64; 6];
        for a in 0..6 {
            ww[a] = weight * w[a];
            self.g[f][a] += ww[a] * r;
        }
        let mf = &mut self.m[f];
        for t in 0..21 {
            mf[t] += ww[TRI_A[t]] * w[TRI_B[t]];
        }
    }

    /// Residuals already summed on one wrench `w` at frame `f`: Hessian
    /// weight `wh` (the weights' sum), gradient weight `wg` (the sum of
    /// weight times residual), the products formed as `(wh w) w` and
    /// `wg w`. (The horizon's penalty and barrier on one pair; the
    /// product order is its own, see the module docs of
    /// [`super::horizon`].) Wait-free, O(1).
    #[inline(always)]
    pub(super) fn add_summed(&mut self, f: usize, w: &Wrench, wh: f64, wg: f64) {
        for a in 0..6 {
            self.g[f][a] += wg * w[a];
        }
        let mf = &mut self.m[f];
        for t in 0..21 {
            mf[t] += wh * w[TRI_A[t]] * w[TRI_B[t]];
        }
    }

    /// Adds the accumulated terms to the joint-space Gauss-Newton Hessian
    /// `h` and gradient `g` through the joints' twists:
    /// `H_ij += s_i . (sum over frames after joint max(i, j) of M_f) s_j`,
    /// `g_j -= s_j . (sum over frames after joint j of G_f)`.
    /// Wait-free, O(top^2), no allocation.
    #[inline(always)]
    pub(super) fn fold(&self, twist: &Twists, h: &mut crate::qp::MatN, g: &mut VecN) {
        let mut c_sum = [0.0f64; 21];
        let mut g_sum = [0.0f64; 6];
        for j in (0..self.top).rev() {
            for k in 0..21 {
                c_sum[k] += self.m[j + 1][k];
            }
            for a in 0..6 {
                g_sum[a] += self.g[j + 1][a];
            }
            let sj = &twist[j];
            let mut t = [0.0f64; 6];
            for k in 0..21 {
                let (a, b) = (TRI_A[k], TRI_B[k]);
                t[a] += c_sum[k] * sj[b];
                if a != b {
                    t[b] += c_sum[k] * sj[a];
                }
            }
            for i in 0..=j {
                let si = &twist[i];
                let mut v = 0.0;
                for a in 0..6 {
                    v += si[a] * t[a];
                }
                h[(i, j)] += v;
                if i != j {
                    h[(j, i)] += v;
                }
            }
            let mut gj = 0.0;
            for a in 0..6 {
                gj += sj[a] * g_sum[a];
            }
            g[j] -= gj;
        }
    }
}

/// The hard collision rows of one configuration: for the closest sphere of
/// each (frame, obstacle) pair, `grad_d . dq >= target - d`; at most
/// [`MAX_ROWS`], the closest kept. Coefficients are filled once the closest
/// are known ([`Self::fill_coefficients`]). A plain fixed-size value.
#[derive(Clone, Copy)]
pub(super) struct DamperRows {
    /// The rows (`rows[..n]`).
    pub(super) rows: [Row; MAX_ROWS],
    /// Each row's distance.
    dist: [f64; MAX_ROWS],
    /// Each row's (frame, obstacle) key: names it across iterations and cycles.
    pub(super) key: [u16; MAX_ROWS],
    /// Each row's wrench and the frame (joints) it acts through.
    wrench: [Wrench; MAX_ROWS],
    frame: [u8; MAX_ROWS],
    /// Rows in use.
    pub(super) n: usize,
}

impl DamperRows {
    /// No rows. Wait-free, O(MAX_ROWS).
    pub(super) fn empty() -> Self {
        Self {
            rows: [Row { c: VecN::zeros(), d: 0.0 }; MAX_ROWS],
            dist: [0.0; MAX_ROWS],
            key: [0; MAX_ROWS],
            wrench: [[0.0; 6]; MAX_ROWS],
            frame: [0; MAX_ROWS],
            n: 0,
        }
    }

    /// The rows in use. Wait-free, O(1).
    pub(super) fn as_slice(&self) -> &[Row] {
        &self.rows[..self.n]
    }

    /// The row key of sphere frame `frame` and obstacle `obstacle`. Wait-free, O(1).
    #[inline(always)]
    pub(super) fn key_of(frame: u8, obstacle: u8) -> u16 {
        ((frame as u16) << 8) | obstacle as u16
    }

    /// Offer the row of `key` at distance `d` with right-hand side `rhs`
    /// (`target - d`), wrench `w` on frame `f`: it takes its key's slot if
    /// closer than the row there, a new slot while there is room, else the
    /// farthest row's if closer; otherwise it is dropped. Wait-free,
    /// O(MAX_ROWS), no allocation.
    #[inline(always)]
    pub(super) fn offer(&mut self, key: u16, d: f64, rhs: f64, w: &Wrench, f: usize) {
        if let Some(k) = self.slot(key, d) {
            self.rows[k].d = rhs;
            self.dist[k] = d;
            self.key[k] = key;
            self.wrench[k] = *w;
            self.frame[k] = f as u8;
        }
    }

    #[inline(always)]
    fn slot(&mut self, key: u16, d: f64) -> Option<usize> {
        for k in 0..self.n {
            if self.key[k] == key {
                return if d < self.dist[k] { Some(k) } else { None };
            }
        }
        if self.n < MAX_ROWS {
            self.n += 1;
            return Some(self.n - 1);
        }
        // Full: replace the farthest row if this one is closer.
        let mut far = 0;
        for k in 1..self.n {
            if self.dist[k] > self.dist[far] {
                far = k;
            }
        }
        if d < self.dist[far] {
            Some(far)
        } else {
            None
        }
    }

    /// Each row's coefficients `c_j = w . s_j` for the joints before its
    /// frame (0 after). Wait-free, O(rows * dof).
    #[inline(always)]
    pub(super) fn fill_coefficients(&mut self, twist: &Twists) {
        for k in 0..self.n {
            let w = &self.wrench[k];
            let mut c = VecN::zeros();
            for j in 0..self.frame[k] as usize {
                c[j] = wrench_rate(w, &twist[j]);
            }
            self.rows[k].c = c;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_penalty_band_is_narrow_for_a_still_obstacle_and_grows_with_closing_speed() {
        let cfg = SolverConfig::default();
        let d_hard = cfg.collision_margin_m + cfg.collision_buffer_m;
        assert!((penalty_band(&cfg, d_hard, 0.0) - 0.06).abs() < 1e-12);
        // Receding counts as still.
        assert!((penalty_band(&cfg, d_hard, -0.5) - 0.06).abs() < 1e-12);
        assert!((penalty_band(&cfg, d_hard, 0.1) - 0.11).abs() < 1e-12);
        // At most the influence distance.
        assert_eq!(penalty_band(&cfg, d_hard, 0.3), cfg.collision_influence_m);
    }
}
