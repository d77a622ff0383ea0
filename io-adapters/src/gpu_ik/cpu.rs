//! The CPU fallback: `ik.wgsl` transcribed line by line into Rust `f32`.
//! Not real-time: blocks until the batch is done, spawns scoped threads and
//! allocates the result vector per batch.

use super::{
    check_batch, pack_model, params, BatchAnswer, BatchIkConfig, Capacity, GpuIkError, PackedBest, PackedConfig,
    PackedModel, PackedSeedResult, PackedTarget, Params, PreparedBatch, SeedOutcome,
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

/// FK of the packed model; fills the joint axes and origins (world).
fn fk(
    model: &PackedModel,
    dof: usize,
    q: &[f32; MAX_JOINTS],
    axes: &mut [V3; MAX_JOINTS],
    origins: &mut [V3; MAX_JOINTS],
) -> Pose {
    let mut r: M3 = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let mut p: V3 = [0.0; 3];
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
        axes[i] = r[2];
        origins[i] = p;
    }
    let t = &model.tip;
    Pose { r: mm(&r, &mat_of(&t.c)), p: add(p, mv(&r, xyz(&t.pos))) }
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

fn cost_of(e: &PoseError) -> f32 {
    dot(e.ep, e.ep) + dot(e.er, e.er)
}

/// `solve` of `ik.wgsl` for one (problem, seed).
pub(crate) fn solve_seed(
    prm: &Params,
    model: &PackedModel,
    target: &PackedTarget,
    seed: &PackedConfig,
) -> PackedSeedResult {
    let dof = prm.dof as usize;
    let mut axes = [[0.0f32; 3]; MAX_JOINTS];
    let mut origins = [[0.0f32; 3]; MAX_JOINTS];
    let mut q = seed.q;
    for i in 0..dof {
        q[i] = q[i].clamp(model.joints[i].lim[0], model.joints[i].lim[1]);
    }
    let mut lambda = prm.lambda0;
    let mut iters = 0u32;
    let mut converged = false;
    let mut e;
    loop {
        let x = fk(model, dof, &q, &mut axes, &mut origins);
        e = pose_error(&x, target);
        if length(e.ep) <= prm.tol_p && length(e.er) <= prm.tol_r {
            converged = true;
            break;
        }
        if iters >= prm.max_iters {
            break;
        }
        iters += 1;
        let cost = cost_of(&e);
        let mut jac = [[0.0f32; 6]; MAX_JOINTS];
        for j in 0..dof {
            let z = axes[j];
            let mut lin = z;
            let mut ang = [0.0f32; 3];
            if model.joints[j].pos[3] <= 0.5 {
                lin = cross(z, sub(x.p, origins[j]));
                ang = z;
            }
            jac[j] = [lin[0], lin[1], lin[2], ang[0], ang[1], ang[2]];
        }
        let mut a = [0.0f32; 36];
        for r in 0..6 {
            for c in 0..=r {
                let mut s = 0.0f32;
                for j in 0..dof {
                    s += jac[j][r] * jac[j][c];
                }
                if r == c {
                    s += lambda;
                }
                a[r * 6 + c] = s;
            }
        }
        for c in 0..6 {
            let mut d = a[c * 6 + c];
            for k in 0..c {
                d -= a[c * 6 + k] * a[c * 6 + k];
            }
            d = d.max(1e-30).sqrt();
            a[c * 6 + c] = d;
            for r in (c + 1)..6 {
                let mut s = a[r * 6 + c];
                for k in 0..c {
                    s -= a[r * 6 + k] * a[c * 6 + k];
                }
                a[r * 6 + c] = s / d;
            }
        }
        let mut y = [e.ep[0], e.ep[1], e.ep[2], e.er[0], e.er[1], e.er[2]];
        for r in 0..6 {
            let mut s = y[r];
            for k in 0..r {
                s -= a[r * 6 + k] * y[k];
            }
            y[r] = s / a[r * 6 + r];
        }
        for rr in 0..6 {
            let r = 5 - rr;
            let mut s = y[r];
            for k in (r + 1)..6 {
                s -= a[k * 6 + r] * y[k];
            }
            y[r] = s / a[r * 6 + r];
        }
        let mut dq = [0.0f32; MAX_JOINTS];
        let mut biggest = 0.0f32;
        for j in 0..dof {
            let mut s = 0.0f32;
            for k in 0..6 {
                s -= jac[j][k] * y[k];
            }
            dq[j] = s;
            biggest = biggest.max(s.abs());
        }
        let step = if biggest > prm.max_step { prm.max_step / biggest } else { 1.0 };
        let mut cand = q;
        for j in 0..dof {
            cand[j] = (q[j] + step * dq[j]).clamp(model.joints[j].lim[0], model.joints[j].lim[1]);
        }
        let ec = pose_error(&fk(model, dof, &cand, &mut axes, &mut origins), target);
        if cost_of(&ec) < cost {
            q = cand;
            lambda = (lambda * prm.lambda_down).max(prm.lambda_min);
        } else {
            lambda = (lambda * prm.lambda_up).min(prm.lambda_max);
        }
    }
    PackedSeedResult { q, err: [length(e.ep), length(e.er), iters as f32, if converged { 1.0 } else { 0.0 }] }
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
            score = (r.err[0] / prm.tol_p).max(r.err[1] / prm.tol_r);
        }
        if k == 0 || (conv && !best_conv) || (conv == best_conv && score < best_score) {
            best_k = k;
            best_conv = conv;
            best_score = score;
        }
    }
    let b = &results[best_k];
    PackedBest { q: b.q, err: b.err, info: [best_k as u32, best_conv as u32, n_conv, total_iters] }
}

/// The CPU fallback solver: the same algorithm as the shader, in Rust `f32`,
/// problems split over scoped threads. Created once and reused; not real-time
/// (each [`CpuIk::solve`] blocks, spawns threads and allocates).
pub struct CpuIk {
    model: PackedModel,
    dof: usize,
    cfg: BatchIkConfig,
    capacity: Capacity,
    threads: usize,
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
        Ok(Self { model: pack_model(model, &cfg), dof: model.dof(), cfg, capacity, threads: threads.max(1) })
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
        check_batch(batch, self.capacity, self.dof)?;
        Ok(self.run_seeds(batch).iter().map(SeedOutcome::from_packed).collect())
    }

    fn run_seeds(&self, batch: &PreparedBatch) -> Vec<PackedSeedResult> {
        let prm = params(&self.cfg, batch.n_problems, batch.n_seeds, self.dof);
        let s = batch.n_seeds;
        let mut out = vec![PackedSeedResult::default(); batch.n_problems * s];
        let per_thread = batch.n_problems.div_ceil(self.threads).max(1);
        std::thread::scope(|scope| {
            for (chunk_idx, chunk) in out.chunks_mut(per_thread * s).enumerate() {
                let (prm, model) = (&prm, &self.model);
                scope.spawn(move || {
                    for (i, slot) in chunk.iter_mut().enumerate() {
                        let idx = chunk_idx * per_thread * s + i;
                        *slot = solve_seed(prm, model, &batch.targets[idx / s], &batch.seeds[idx]);
                    }
                });
            }
        });
        out
    }

    /// Solve a batch: one answer per problem, in order. Blocks; allocates.
    pub fn solve(&mut self, batch: &PreparedBatch) -> Result<Vec<BatchAnswer>, GpuIkError> {
        check_batch(batch, self.capacity, self.dof)?;
        let prm = params(&self.cfg, batch.n_problems, batch.n_seeds, self.dof);
        let results = self.run_seeds(batch);
        Ok(results
            .chunks(batch.n_seeds)
            .zip(&batch.refs)
            .map(|(r, reference)| BatchAnswer::from_packed(&choose(&prm, r, &reference.q), self.dof))
            .collect())
    }
}
