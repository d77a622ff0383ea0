//! The CPU fallback: `ik.wgsl` transcribed line by line into Rust `f32`.
//! Not real-time: blocks until the batch is done, spawns scoped threads and
//! allocates the result vector per batch.

use super::{
    check_batch, pack_model, params, BatchAnswer, BatchIkConfig, Capacity, GpuIkError, PackedBest, PackedConfig,
    PackedModel, PackedObstacle, PackedSeedResult, PackedTarget, Params, PreparedBatch, SeedOutcome,
};
use rt_core::model::{RobotModel, MAX_JOINTS};

type V3 = [f32; 3];
/// Column-major, as in WGSL: `m[col][row]`.
type M3 = [V3; 3];

#[inline(always)]
fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline(always)]
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline(always)]
fn scale(a: V3, s: f32) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
#[inline(always)]
fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline(always)]
fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}
#[inline(always)]
fn length(a: V3) -> f32 {
    dot(a, a).sqrt()
}
#[inline(always)]
fn xyz(v: &[f32; 4]) -> V3 {
    [v[0], v[1], v[2]]
}
#[inline(always)]
fn mat_of(c: &[[f32; 4]; 3]) -> M3 {
    [xyz(&c[0]), xyz(&c[1]), xyz(&c[2])]
}
#[inline(always)]
fn mv(m: &M3, v: V3) -> V3 {
    add(add(scale(m[0], v[0]), scale(m[1], v[1])), scale(m[2], v[2]))
}
#[inline(always)]
fn mm(a: &M3, b: &M3) -> M3 {
    [mv(a, b[0]), mv(a, b[1]), mv(a, b[2])]
}
#[inline(always)]
fn transpose(m: &M3) -> M3 {
    [[m[0][0], m[1][0], m[2][0]], [m[0][1], m[1][1], m[2][1]], [m[0][2], m[1][2], m[2][2]]]
}

struct Pose {
    r: M3,
    p: V3,
}

fn quat_of(m: &M3) -> [f32; 4] {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let mut q = if tr > 0.0 {
        let s = (tr + 1.0).sqrt() * 2.0;
        [(m[1][2] - m[2][1]) / s, (m[2][0] - m[0][2]) / s, (m[0][1] - m[1][0]) / s, 0.25 * s]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [0.25 * s, (m[1][0] + m[0][1]) / s, (m[2][0] + m[0][2]) / s, (m[1][2] - m[2][1]) / s]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [(m[1][0] + m[0][1]) / s, 0.25 * s, (m[2][1] + m[1][2]) / s, (m[2][0] - m[0][2]) / s]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [(m[2][0] + m[0][2]) / s, (m[2][1] + m[1][2]) / s, 0.25 * s, (m[0][1] - m[1][0]) / s]
    };
    if q[3] < 0.0 {
        q = [-q[0], -q[1], -q[2], -q[3]];
    }
    q
}

/// SO(3) logarithm in `f32`, as `so3_log` of `ik.wgsl`.
pub(crate) fn so3_log(m: &M3) -> V3 {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let cos_t = ((tr - 1.0) * 0.5).clamp(-1.0, 1.0);
    let v = [m[1][2] - m[2][1], m[2][0] - m[0][2], m[0][1] - m[1][0]];
    let sin_t = 0.5 * dot(v, v).sqrt();
    let theta = sin_t.atan2(cos_t);
    if cos_t > -0.99 {
        let f = if sin_t < 1e-6 { 0.5 + theta * theta / 12.0 } else { 0.5 * theta / sin_t };
        return scale(v, f);
    }
    let q = quat_of(m);
    let qv = [q[0], q[1], q[2]];
    let n = dot(qv, qv).sqrt();
    if n < 1e-30 {
        return [0.0; 3];
    }
    let angle = 2.0 * n.atan2(q[3]);
    scale(qv, angle / n)
}

struct PoseError {
    ep: V3,
    er: V3,
}

fn pose_error(x: &Pose, t: &PackedTarget) -> PoseError {
    let rt = mat_of(&t.c);
    PoseError { ep: sub(x.p, xyz(&t.pos)), er: so3_log(&mm(&x.r, &transpose(&rt))) }
}

/// `jl_inv` of `ik.wgsl`: the inverse SO(3) left Jacobian at `phi`.
fn jl_inv(phi: V3) -> M3 {
    let t2 = dot(phi, phi);
    let theta = t2.sqrt();
    let mut c = 1.0 / 12.0 + t2 / 720.0;
    if theta > 1e-2 {
        let h = 0.5 * theta;
        c = 1.0 / t2 - h.cos() / (2.0 * theta * h.sin());
    }
    let k: M3 = [[0.0, phi[2], -phi[1]], [-phi[2], 0.0, phi[0]], [phi[1], -phi[0], 0.0]];
    let k2 = mm(&k, &k);
    let id: M3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let col = |i: usize| add(sub(id[i], scale(k[i], 0.5)), scale(k2[i], c));
    [col(0), col(1), col(2)]
}

/// `any_perpendicular` of `ik.wgsl`.
fn any_perpendicular(v: V3) -> V3 {
    let a = [v[0].abs(), v[1].abs(), v[2].abs()];
    let axis = if a[0] <= a[1] && a[0] <= a[2] {
        [1.0, 0.0, 0.0]
    } else if a[1] <= a[2] {
        [0.0, 1.0, 0.0]
    } else {
        [0.0, 0.0, 1.0]
    };
    let p = cross(v, axis);
    scale(p, 1.0 / dot(p, p).sqrt())
}

const GRADIENT_EPS: f32 = 1e-7;

/// `sphere_distance` of `ik.wgsl`: (signed distance, unit gradient) from the
/// sphere (`c`, `radius`) to `o`, in `f32`.
pub(crate) fn sphere_distance(c: V3, radius: f32, o: &PackedObstacle) -> (f32, V3) {
    let oa = xyz(&o.a);
    match o.kind[0] {
        0 => {
            let d = sub(c, oa);
            let len = length(d);
            let g = if len > GRADIENT_EPS { scale(d, 1.0 / len) } else { [0.0, 0.0, 1.0] };
            (len - o.a[3] - radius, g)
        }
        1 => {
            let ab = sub(xyz(&o.b), oa);
            let ac = sub(c, oa);
            let ab2 = dot(ab, ab);
            let t = if ab2 > 0.0 { (dot(ac, ab) / ab2).clamp(0.0, 1.0) } else { 0.0 };
            let d = sub(c, add(oa, scale(ab, t)));
            let len = length(d);
            let g = if len > GRADIENT_EPS {
                scale(d, 1.0 / len)
            } else if ab2 > GRADIENT_EPS * GRADIENT_EPS {
                any_perpendicular(ab)
            } else {
                [0.0, 0.0, 1.0]
            };
            (len - o.a[3] - radius, g)
        }
        2 => {
            let rot = mat_of(&o.c);
            let pb = mv(&transpose(&rot), sub(c, oa));
            let h = xyz(&o.b);
            let q = [pb[0].abs() - h[0], pb[1].abs() - h[1], pb[2].abs() - h[2]];
            let outside = [q[0].max(0.0), q[1].max(0.0), q[2].max(0.0)];
            let outside_len = length(outside);
            let inside = q[0].max(q[1].max(q[2])).min(0.0);
            let sg = |x: f32| if x < 0.0 { -1.0 } else { 1.0 };
            let s = [sg(pb[0]), sg(pb[1]), sg(pb[2])];
            let gb = if outside_len > GRADIENT_EPS {
                [outside[0] * s[0] / outside_len, outside[1] * s[1] / outside_len, outside[2] * s[2] / outside_len]
            } else if q[0] >= q[1] && q[0] >= q[2] {
                [s[0], 0.0, 0.0]
            } else if q[1] >= q[2] {
                [0.0, s[1], 0.0]
            } else {
                [0.0, 0.0, s[2]]
            };
            (outside_len + inside - radius, mv(&rot, gb))
        }
        _ => (dot(oa, c) - o.a[3] - radius, oa),
    }
}

/// Per-invocation state of `ik.wgsl` (its `var<private>`s).
struct State {
    axes: [V3; MAX_JOINTS],
    origins: [V3; MAX_JOINTS],
    frame_r: [M3; MAX_JOINTS + 1],
    frame_p: [V3; MAX_JOINTS + 1],
    hess: [f32; 64],
    grad: [f32; 8],
    clearance: f32,
}

impl State {
    fn new() -> Self {
        Self {
            axes: [[0.0; 3]; MAX_JOINTS],
            origins: [[0.0; 3]; MAX_JOINTS],
            frame_r: [[[0.0; 3]; 3]; MAX_JOINTS + 1],
            frame_p: [[0.0; 3]; MAX_JOINTS + 1],
            hess: [0.0; 64],
            grad: [0.0; 8],
            clearance: 0.0,
        }
    }

    /// `fk` of `ik.wgsl`: fills axes, origins and frames.
    fn fk(&mut self, model: &PackedModel, dof: usize, q: &[f32; MAX_JOINTS]) -> Pose {
        let mut r: M3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let mut p: V3 = [0.0; 3];
        self.frame_r[0] = r;
        self.frame_p[0] = p;
        for i in 0..dof {
            let jt = &model.joints[i];
            p = add(p, mv(&r, xyz(&jt.pos)));
            r = mm(&r, &mat_of(&jt.c));
            if jt.pos[3] > 0.5 {
                p = add(p, scale(r[2], q[i]));
            } else {
                let c = q[i].cos();
                let s = q[i].sin();
                let a = r[0];
                let b = r[1];
                r = [add(scale(a, c), scale(b, s)), sub(scale(b, c), scale(a, s)), r[2]];
            }
            self.axes[i] = r[2];
            self.origins[i] = p;
            self.frame_r[i + 1] = r;
            self.frame_p[i + 1] = p;
        }
        let t = &model.tip;
        Pose { r: mm(&r, &mat_of(&t.c)), p: add(p, mv(&r, xyz(&t.pos))) }
    }

    /// `collision` of `ik.wgsl`.
    fn collision(&mut self, prm: &Params, model: &PackedModel, obstacles: &[PackedObstacle], lin: bool) -> f32 {
        self.clearance = 1e30;
        let mut cost = 0.0f32;
        for sp in &model.spheres[..prm.n_spheres as usize] {
            let f = sp.info[0] as usize;
            if f == 0 || f > prm.dof as usize {
                continue;
            }
            let c = add(self.frame_p[f], mv(&self.frame_r[f], xyz(&sp.c)));
            for o in &obstacles[..prm.n_obstacles as usize] {
                if o.kind[0] == 3 && f <= 1 {
                    continue;
                }
                let (d, u) = sphere_distance(c, sp.c[3], o);
                self.clearance = self.clearance.min(d);
                if d >= prm.d_safe {
                    continue;
                }
                let r = prm.d_safe - d;
                cost += prm.w_collision * r * r;
                if lin {
                    let mut a = [0.0f32; 8];
                    for j in 0..f {
                        a[j] = if model.joints[j].pos[3] > 0.5 {
                            dot(u, self.axes[j])
                        } else {
                            dot(u, cross(self.axes[j], sub(c, self.origins[j])))
                        };
                    }
                    for i in 0..f {
                        self.grad[i] -= prm.w_collision * r * a[i];
                        for jj in 0..=i {
                            self.hess[i * 8 + jj] += prm.w_collision * a[i] * a[jj];
                        }
                    }
                }
            }
        }
        cost
    }
}

fn posture_cost(prm: &Params, q: &[f32; MAX_JOINTS], q_rest: &[f32; MAX_JOINTS], w: f32) -> f32 {
    let mut s = 0.0f32;
    for i in 0..prm.dof as usize {
        let d = q[i] - q_rest[i];
        s += d * d;
    }
    w * s
}

/// `solve` of `ik.wgsl` for one (problem, seed).
pub(crate) fn solve_seed(
    prm: &Params,
    model: &PackedModel,
    obstacles: &[PackedObstacle],
    target: &PackedTarget,
    seed: &PackedConfig,
    q_rest: &PackedConfig,
) -> PackedSeedResult {
    let dof = prm.dof as usize;
    let q_rest = &q_rest.q;
    let mut st = State::new();
    let mut q = seed.q;
    for i in 0..dof {
        q[i] = q[i].clamp(model.joints[i].lim[0], model.joints[i].lim[1]);
    }
    let mut lambda = prm.lambda0;
    let mut w_post = prm.w_posture;
    let mut iters = 0u32;
    let mut converged;
    let mut e;
    let mut clear_q;
    loop {
        let x = st.fk(model, dof, &q);
        e = pose_error(&x, target);
        st.hess = [0.0; 64];
        st.grad = [0.0; 8];
        let cost = dot(e.ep, e.ep)
            + dot(e.er, e.er)
            + posture_cost(prm, &q, q_rest, w_post)
            + st.collision(prm, model, obstacles, true);
        clear_q = st.clearance;
        converged = length(e.ep) <= prm.tol_p && length(e.er) <= prm.tol_r && clear_q >= prm.margin;
        if converged || iters >= prm.max_iters {
            break;
        }
        iters += 1;
        let jli = jl_inv(e.er);
        let mut jac = [[0.0f32; 6]; MAX_JOINTS];
        for j in 0..dof {
            let z = st.axes[j];
            let mut lin = z;
            let mut ang = [0.0f32; 3];
            if model.joints[j].pos[3] <= 0.5 {
                lin = cross(z, sub(x.p, st.origins[j]));
                ang = mv(&jli, z);
            }
            jac[j] = [lin[0], lin[1], lin[2], ang[0], ang[1], ang[2]];
        }
        let ev = [e.ep[0], e.ep[1], e.ep[2], e.er[0], e.er[1], e.er[2]];
        let (hess, grad) = (&mut st.hess, &mut st.grad);
        for r in 0..dof {
            let mut gs = 0.0f32;
            for k in 0..6 {
                gs += jac[r][k] * ev[k];
            }
            grad[r] = grad[r] + gs + w_post * (q[r] - q_rest[r]);
            for c in 0..=r {
                let mut s = hess[r * 8 + c];
                for k in 0..6 {
                    s += jac[r][k] * jac[c][k];
                }
                if r == c {
                    s = s + w_post + lambda;
                }
                hess[r * 8 + c] = s;
            }
        }
        for c in 0..dof {
            let mut d = hess[c * 8 + c];
            for k in 0..c {
                d -= hess[c * 8 + k] * hess[c * 8 + k];
            }
            d = d.max(1e-30).sqrt();
            hess[c * 8 + c] = d;
            for r in (c + 1)..dof {
                let mut s = hess[r * 8 + c];
                for k in 0..c {
                    s -= hess[r * 8 + k] * hess[c * 8 + k];
                }
                hess[r * 8 + c] = s / d;
            }
        }
        let mut y = [0.0f32; 8];
        for r in 0..dof {
            let mut s = -grad[r];
            for k in 0..r {
                s -= hess[r * 8 + k] * y[k];
            }
            y[r] = s / hess[r * 8 + r];
        }
        for rr in 0..dof {
            let r = dof - 1 - rr;
            let mut s = y[r];
            for k in (r + 1)..dof {
                s -= hess[k * 8 + r] * y[k];
            }
            y[r] = s / hess[r * 8 + r];
        }
        let mut biggest = 0.0f32;
        for v in &y[..dof] {
            biggest = biggest.max(v.abs());
        }
        let step = if biggest > prm.max_step { prm.max_step / biggest } else { 1.0 };
        let mut cand = q;
        for j in 0..dof {
            cand[j] = (q[j] + step * y[j]).clamp(model.joints[j].lim[0], model.joints[j].lim[1]);
        }
        let ec = pose_error(&st.fk(model, dof, &cand), target);
        let cost_c = dot(ec.ep, ec.ep)
            + dot(ec.er, ec.er)
            + posture_cost(prm, &cand, q_rest, w_post)
            + st.collision(prm, model, obstacles, false);
        if cost_c < cost {
            q = cand;
            lambda = (lambda * prm.lambda_down).max(prm.lambda_min);
        } else {
            lambda = (lambda * prm.lambda_up).min(prm.lambda_max);
        }
        w_post *= prm.posture_decay;
    }
    PackedSeedResult {
        q,
        err: [length(e.ep), length(e.er), iters as f32, if converged { 1.0 } else { 0.0 }],
        ext: [clear_q, 0.0, 0.0, 0.0],
    }
}

/// `choose` of `ik.wgsl` for one problem (`results` in seed order).
pub(crate) fn choose(prm: &Params, results: &[PackedSeedResult], reference: &[f32; MAX_JOINTS]) -> PackedBest {
    let dof = prm.dof as usize;
    let mut best_k = 0usize;
    let mut best_conv = false;
    let mut best_score = 0.0f32;
    let mut n_conv = 0u32;
    let mut total_iters = 0u32;
    for (k, r) in results.iter().enumerate() {
        let conv = r.err[3] > 0.5;
        total_iters += r.err[2] as u32;
        let mut score = 0.0f32;
        if conv {
            n_conv += 1;
            for j in 0..dof {
                let d = r.q[j] - reference[j];
                score += d * d;
            }
        } else {
            score = (r.err[0] / prm.tol_p).max(r.err[1] / prm.tol_r).max((prm.margin - r.ext[0]) / prm.tol_p);
        }
        if k == 0 || (conv && !best_conv) || (conv == best_conv && score < best_score) {
            best_k = k;
            best_conv = conv;
            best_score = score;
        }
    }
    let b = &results[best_k];
    PackedBest { q: b.q, err: b.err, ext: b.ext, info: [best_k as u32, best_conv as u32, n_conv, total_iters] }
}

/// The CPU fallback solver: the same algorithm as the shader, in Rust `f32`,
/// problems split over scoped threads. Created once and reused; not real-time
/// (each [`CpuIk::solve`] blocks, spawns threads and allocates).
pub struct CpuIk {
    model: PackedModel,
    dof: usize,
    n_spheres: usize,
    cfg: BatchIkConfig,
    capacity: Capacity,
    threads: usize,
    pub(crate) fallback_reason: Option<String>,
}

impl CpuIk {
    /// A solver for `model` using all available cores. Validates `cfg` and `capacity`.
    pub fn new(model: &RobotModel, cfg: BatchIkConfig, capacity: Capacity) -> Result<Self, GpuIkError> {
        let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        Self::with_threads(model, cfg, capacity, threads)
    }

    /// A solver with `threads` worker threads (at least 1). The answers do
    /// not depend on the thread count.
    pub fn with_threads(
        model: &RobotModel,
        cfg: BatchIkConfig,
        capacity: Capacity,
        threads: usize,
    ) -> Result<Self, GpuIkError> {
        cfg.validate()?;
        capacity.validate()?;
        Ok(Self::from_packed(pack_model(model, &cfg), model.dof(), model.spheres().len(), cfg, capacity, threads))
    }

    /// A fallback for a GPU solver's model (already packed and validated).
    pub(crate) fn from_packed(
        model: PackedModel,
        dof: usize,
        n_spheres: usize,
        cfg: BatchIkConfig,
        capacity: Capacity,
        threads: usize,
    ) -> Self {
        Self { model, dof, n_spheres, cfg, capacity, threads: threads.max(1), fallback_reason: None }
    }

    /// Worker threads per batch.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The capacity given at creation (the CPU allocates per batch, but
    /// enforces the same limits as the GPU so that the backends accept the
    /// same batches).
    pub fn capacity(&self) -> Capacity {
        self.capacity
    }

    /// Every seed's outcome, problem-major (`problem * seeds + seed`). Blocks; allocates.
    pub fn solve_seeds(&self, batch: &PreparedBatch) -> Result<Vec<SeedOutcome>, GpuIkError> {
        check_batch(batch, self.capacity, self.dof, self.n_spheres)?;
        Ok(self.run_seeds(batch).iter().map(SeedOutcome::from_packed).collect())
    }

    fn params(&self, batch: &PreparedBatch) -> Params {
        params(&self.cfg, batch.n_problems, batch.n_seeds, self.dof, self.n_spheres, batch.n_obstacles)
    }

    fn run_seeds(&self, batch: &PreparedBatch) -> Vec<PackedSeedResult> {
        let prm = self.params(batch);
        let s = batch.n_seeds;
        let mut out = vec![PackedSeedResult::default(); batch.n_problems * s];
        let per_thread = batch.n_problems.div_ceil(self.threads).max(1);
        std::thread::scope(|scope| {
            for (chunk_idx, chunk) in out.chunks_mut(per_thread * s).enumerate() {
                let (prm, model) = (&prm, &self.model);
                scope.spawn(move || {
                    for (i, slot) in chunk.iter_mut().enumerate() {
                        let idx = chunk_idx * per_thread * s + i;
                        let p = idx / s;
                        *slot = solve_seed(
                            prm,
                            model,
                            &batch.obstacles,
                            &batch.targets[p],
                            &batch.seeds[idx],
                            &batch.refs[p],
                        );
                    }
                });
            }
        });
        out
    }

    /// Solve a batch: one answer per problem, in order. Blocks; allocates.
    pub fn solve(&mut self, batch: &PreparedBatch) -> Result<Vec<BatchAnswer>, GpuIkError> {
        check_batch(batch, self.capacity, self.dof, self.n_spheres)?;
        let prm = self.params(batch);
        let results = self.run_seeds(batch);
        Ok(results
            .chunks(batch.n_seeds)
            .zip(&batch.refs)
            .map(|(r, reference)| BatchAnswer::from_packed(&choose(&prm, r, &reference.q), self.dof))
            .collect())
    }
}
