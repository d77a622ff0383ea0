//! The re-seeding worker: a non-real-time thread that answers the control
//! core's batched-IK requests (see `rt_core::reseed`).
//!
//! It reads the newest request from the request slot, builds a batch of one
//! problem (the request's target, seed 0 = the request's `q_from`, the rest
//! drawn with `SeedRng`, reference `q_from` so the closest solution wins),
//! solves it on the configured backend (`gpu_ik::BatchIk`: wgpu, or its CPU
//! fallback), re-checks the answer with rt-core's `f64` forward kinematics
//! and publishes it into the suggestion slot, saying which backend made it.
//!
//! **Not real-time, never on the deadline path.** The control thread only
//! publishes requests and reads suggestions, both wait-free slot operations;
//! it never waits for this thread, and a slow, failing or absent worker
//! leaves the core as it is without re-seeding. Everything here may block
//! and allocate.

use crate::{prepare_batch, verify, BackendChoice, BackendKind, BatchIk, BatchIkConfig, Capacity, IkProblem};
use rt_core::model::RobotModel;
use rt_core::reseed::{IkRequest, IkSuggestion, SuggestionSource};
use rt_core::slot::{SlotReader, SlotWriter};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// Settings of the worker.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReseedWorkerConfig {
    /// Which batched-IK backend.
    pub backend: BackendChoice,
    /// Seeds per request (seed 0 is the request's `q_from`).
    pub seeds: usize,
    /// RNG seed of the seed streams (each request draws from its own stream, by id).
    pub rng_seed: u64,
    /// The batched solver's parameters.
    pub ik: BatchIkConfig,
}

impl ReseedWorkerConfig {
    /// 32 seeds, the batched solver's defaults without the posture term, on `backend`.
    pub fn new(backend: BackendChoice) -> Self {
        // No posture pull: the suggestion is wanted exactly where the local
        // solver does not go; the seed choice already prefers the answer
        // closest to the arm (the reference).
        Self { backend, seeds: 32, rng_seed: 0x5eed, ik: BatchIkConfig { w_posture: 0.0, ..BatchIkConfig::default() } }
    }
}

pub use teleop_runtime::ReseedWorkerReport;

/// Solves requests: the batched solver plus the batch recipe. Not real-time.
pub struct ReseedSolver {
    model: RobotModel,
    ik: BatchIk,
    cfg: ReseedWorkerConfig,
}

impl ReseedSolver {
    /// Create the batched solver (adapter discovery and shader compilation
    /// may take seconds). Not real-time.
    pub fn new(model: &RobotModel, cfg: ReseedWorkerConfig) -> Result<Self, String> {
        if cfg.seeds == 0 {
            return Err("reseed: seeds must be > 0".into());
        }
        let capacity = Capacity { max_problems: 1, max_seeds: cfg.seeds };
        let ik = BatchIk::new(model, cfg.ik, capacity, cfg.backend).map_err(|e| format!("reseed: {e}"))?;
        Ok(Self { model: model.clone(), ik, cfg })
    }

    /// Which backend it runs on.
    pub fn source(&self) -> SuggestionSource {
        match self.ik.kind() {
            BackendKind::Gpu => SuggestionSource::Gpu,
            BackendKind::Cpu => SuggestionSource::Cpu,
        }
    }

    /// The adapter description.
    pub fn adapter(&self) -> String {
        self.ik.adapter()
    }

    /// Solve one request; the answer stamped `stamp_ns`, its errors measured
    /// in `f64`. `Ok(None)`: the answer is not finite or outside the joint
    /// limits (nothing worth offering). Blocks; allocates.
    pub fn solve(&mut self, req: &IkRequest, stamp_ns: u64) -> Result<Option<IkSuggestion>, String> {
        let target = req.target();
        let problem = IkProblem { target, reference: req.q_from, seed: Some(req.q_from) };
        let batch = prepare_batch(&self.model, &[problem], self.cfg.seeds, self.cfg.rng_seed ^ req.id)
            .map_err(|e| e.to_string())?;
        let answer = self.ik.solve(&batch).map_err(|e| e.to_string())?;
        let a = answer.first().ok_or("reseed: the batch returned no answer")?;
        let checked = verify(&self.model, &target, &a.q);
        let n = self.model.dof();
        if !checked.within_limits || !a.q[..n].iter().all(|v| v.is_finite()) {
            return Ok(None);
        }
        Ok(Some(IkSuggestion {
            request_id: req.id,
            q: a.q,
            source: self.source(),
            position_error_m: checked.position_error_m,
            rotation_error_rad: checked.rotation_error_rad,
            stamp_ns,
        }))
    }
}

/// Run the worker until `stop` is set: create the solver, then answer each
/// fresh request in the slot. Blocks; meant for its own thread. `now_ns` is
/// the clock the core uses (suggestions are stamped with it).
pub fn run_worker(
    model: RobotModel,
    cfg: ReseedWorkerConfig,
    mut requests: SlotReader<'static, IkRequest>,
    mut suggestions: SlotWriter<'static, IkSuggestion>,
    stop: Arc<AtomicBool>,
    now_ns: fn() -> u64,
) -> ReseedWorkerReport {
    let mut rep = ReseedWorkerReport::default();
    let mut solver = match ReseedSolver::new(&model, cfg) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("teleop: {e}; re-seeding is off for this session");
            rep.error = Some(e);
            return rep;
        }
    };
    rep.backend = Some(solver.source().name().to_string());
    rep.adapter = solver.adapter();
    let mut total_us = 0.0;
    while !stop.load(Ordering::Relaxed) {
        let Some(req) = requests.read_fresh().map(|s| s.value) else {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        };
        let t0 = std::time::Instant::now();
        match solver.solve(&req, now_ns()) {
            Ok(Some(mut s)) => {
                rep.solved += 1;
                // Stamped when it is offered (after the solve).
                s.stamp_ns = now_ns();
                suggestions.publish(s.stamp_ns, s);
                rep.published += 1;
            }
            Ok(None) => {
                rep.solved += 1;
                rep.discarded += 1;
            }
            Err(e) => {
                rep.errors += 1;
                rep.error.get_or_insert(e);
            }
        }
        total_us += t0.elapsed().as_secs_f64() * 1e6;
    }
    if rep.solved > 0 {
        rep.mean_solve_us = total_us / rep.solved as f64;
    }
    rep
}

/// The worker as the runtime's re-seeding port: `run_worker` on `model` with `cfg`.
pub struct Worker {
    model: RobotModel,
    cfg: ReseedWorkerConfig,
}

impl Worker {
    /// A worker for `model` with `cfg`. Not real-time.
    pub fn new(model: &RobotModel, cfg: ReseedWorkerConfig) -> Self {
        Self { model: model.clone(), cfg }
    }
}

impl teleop_runtime::ReseedWorker for Worker {
    fn run(
        self: Box<Self>,
        requests: SlotReader<'static, IkRequest>,
        suggestions: SlotWriter<'static, IkSuggestion>,
        stop: Arc<AtomicBool>,
        now_ns: fn() -> u64,
    ) -> ReseedWorkerReport {
        run_worker(self.model, self.cfg, requests, suggestions, stop, now_ns)
    }
}
