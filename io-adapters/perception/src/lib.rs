//! Perception: depth frames of calibrated cameras to obstacle primitives for
//! the control core. Not real-time: it runs on its own thread and hands
//! [`ObstacleBuffer`]s to the core (through the obstacle slot); per-update
//! work reuses its buffers and does not allocate once they have grown.
//!
//! One [`PerceptionPipeline::process`] call takes the depth frames that
//! arrived since the last call and the recent robot states, and
//!
//! 1. **self-filters** each frame: the robot's collision spheres at the
//!    frame's timestamp (joint state interpolated from the history), grown by
//!    `robot_padding_m`, mark the pixels that see the arm (`filter` time);
//! 2. **integrates** each frame into a TSDF over the workspace box
//!    (projective, weighted, truncated; free space in front of every surface
//!    is carved, robot pixels only carve), marks the voxels of the frame's
//!    depth points, and forgets voxels not observed for `forget_after_s`
//!    (`integrate` time);
//! 3. collects the **occupied voxels** (hit now, or confidently near the
//!    surface in the TSDF), drops those within the padded robot at the latest
//!    frame's configuration (`filter` time), and **clusters** them with a
//!    grid DBSCAN (`cluster` time);
//! 4. **fits** one conservative primitive per cluster (the smallest of an
//!    oriented box, a sphere and a capsule covering the cluster's voxel cubes),
//!    splitting a cluster whose cover would touch the robot, and **tracks**
//!    clusters across calls for a stable id and a velocity (`fit` time);
//! 5. **steadies** the box of a still track (its faces move in slowly, out at
//!    once; it always contains the newest fit), so the arm does not shake
//!    with the fit's flicker (`hold`).
//!
//! See `docs/perception.md` for the parameters, the file formats and the
//! covering guarantee.
#![deny(missing_docs)]
#![allow(clippy::needless_range_loop)]

pub mod camera;
mod cluster;
mod fit;
pub mod frames_dir;
mod hold;
pub mod mcap_input;
mod self_filter;
pub mod sim;
mod track;
mod tsdf;

pub use camera::{look_at, CameraModel, DepthFrame};
pub use frames_dir::{read_frames_dir, write_frames_dir, write_rgb_png, FrameRecord, FramesDir};
pub use self_filter::RobotStateHistory;
pub use track::TrackerConfig;

use camera::CameraCache;
use cluster::{GridDbscan, NOISE};
use fit::Fitter;
use hold::StaticHold;
use rt_core::geometry::Primitive;
use rt_core::math::Vec3;
use rt_core::model::RobotModel;
use rt_core::obstacles::{Obstacle, ObstacleBuffer, MAX_OBSTACLES};
use self_filter::{filter_depth, WorldSpheres};
use std::time::Instant;
use track::Tracker;
use tsdf::Tsdf;

/// Default voxel edge, metres.
pub const DEFAULT_VOXEL_M: f64 = 0.01;
/// Default workspace box `[xmin, ymin, zmin, xmax, ymax, zmax]`, metres, base
/// frame: 1.2 x 1.2 x 1.0 m in front of and around the robot, starting 2 cm
/// above the table top (z = 0) so the table is not an obstacle (the
/// controller has it as a half-space).
pub const DEFAULT_WORKSPACE_M: [f64; 6] = [-0.3, -0.6, 0.02, 0.9, 0.6, 1.02];
/// Most voxels a volume may have (memory: 6 bytes per voxel plus the
/// clustering map, 4 bytes per voxel).
pub const MAX_VOXELS: usize = 1 << 25;

/// Every parameter of the pipeline (defaults: [`PerceptionConfig::new`]).
#[derive(Clone, Debug, PartialEq)]
pub struct PerceptionConfig {
    /// The calibrated cameras; [`DepthFrame::camera`] indexes this list.
    pub cameras: Vec<CameraModel>,
    /// Workspace box minimum corner (world = robot base frame), metres.
    pub workspace_min: Vec3,
    /// Workspace box maximum corner, metres.
    pub workspace_max: Vec3,
    /// Voxel edge, metres (default 0.01).
    pub voxel_m: f64,
    /// TSDF truncation, in voxels (default 3).
    pub truncation_voxels: f64,
    /// Cap of the per-voxel observation weight (default 8): the TSDF mean
    /// then moves by at least `1 / (max_weight + 1)` of the way to each new
    /// observation, which bounds how long a removed object survives.
    pub max_weight: u8,
    /// Observations a voxel needs before the TSDF alone (without a depth
    /// point in the current frames) makes it occupied (default 3).
    pub min_weight: u8,
    /// Half-width of the surface band of the TSDF that counts as occupied,
    /// in voxels (default 1).
    pub surface_band_voxels: f64,
    /// A voxel that no camera observes any more is forgotten after at most
    /// this long, seconds (default 2).
    pub forget_after_s: f64,
    /// Depth readings below this are ignored, metres (default 0.1).
    pub min_depth_m: f64,
    /// Depth readings beyond this are ignored, metres (default 4).
    pub max_depth_m: f64,
    /// Growth of the robot's collision spheres for self-filtering, metres
    /// (default 0.03). Must exceed the voxel half-diagonal plus
    /// `robot_clearance_m`.
    pub robot_padding_m: f64,
    /// Every output primitive keeps at least this distance from the robot's
    /// (unpadded) collision spheres at the latest frame's configuration,
    /// metres (default 0.002).
    pub robot_clearance_m: f64,
    /// DBSCAN neighbourhood radius, metres (default 2 voxels).
    pub dbscan_eps_m: f64,
    /// DBSCAN core threshold: points within `eps`, itself included (default 6).
    pub dbscan_min_points: usize,
    /// Most obstacles reported (default 63, one slot of the core's 64 left for
    /// the table); beyond it the ones closest to the robot are kept.
    pub max_obstacles: usize,
    /// How many times a cluster whose cover would touch the robot may be
    /// halved (default 6).
    pub max_split_depth: u32,
    /// Track matching and velocity filtering.
    pub tracker: TrackerConfig,
    /// A track slower than this whose cluster is one box gets a steadied
    /// box (`hold`: the faces move in at most `static_hold_shrink_m_per_s`,
    /// out at once), m/s (default 0.05; 0: off).
    pub static_hold_speed_m_per_s: f64,
    /// How fast a steadied box's faces may move in, m/s (default 0.02).
    pub static_hold_shrink_m_per_s: f64,
    /// A steadied box starts again from the newest fit when it would exceed
    /// this many times the fit's volume (default 2).
    pub static_hold_max_growth: f64,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self::new(Vec::new(), DEFAULT_VOXEL_M)
    }
}

impl PerceptionConfig {
    /// The defaults for these cameras and this voxel size (DBSCAN `eps` = 2 voxels).
    pub fn new(cameras: Vec<CameraModel>, voxel_m: f64) -> Self {
        let w = DEFAULT_WORKSPACE_M;
        Self {
            cameras,
            workspace_min: Vec3::new(w[0], w[1], w[2]),
            workspace_max: Vec3::new(w[3], w[4], w[5]),
            voxel_m,
            truncation_voxels: 3.0,
            max_weight: 8,
            min_weight: 3,
            surface_band_voxels: 1.0,
            forget_after_s: 2.0,
            min_depth_m: 0.1,
            max_depth_m: 4.0,
            robot_padding_m: 0.03,
            robot_clearance_m: 0.002,
            dbscan_eps_m: 2.0 * voxel_m,
            dbscan_min_points: 6,
            max_obstacles: MAX_OBSTACLES - 1,
            max_split_depth: 6,
            tracker: TrackerConfig::default(),
            static_hold_speed_m_per_s: 0.05,
            static_hold_shrink_m_per_s: 0.02,
            static_hold_max_growth: 2.0,
        }
    }

    /// Set the workspace box from `[xmin, ymin, zmin, xmax, ymax, zmax]`.
    pub fn with_workspace(mut self, b: [f64; 6]) -> Self {
        self.workspace_min = Vec3::new(b[0], b[1], b[2]);
        self.workspace_max = Vec3::new(b[3], b[4], b[5]);
        self
    }

    /// The voxel half-diagonal, `sqrt(3) / 2 * voxel_m`: how far a voxel
    /// centre can be from a point of its cube, and so the inflation of every
    /// fitted primitive.
    pub fn voxel_half_diagonal(&self) -> f64 {
        0.5 * 3f64.sqrt() * self.voxel_m
    }

    /// Grid size `[nx, ny, nz]`.
    pub fn grid_dims(&self) -> [usize; 3] {
        let e = (self.workspace_max - self.workspace_min) / self.voxel_m;
        [e.x.ceil().max(1.0) as usize, e.y.ceil().max(1.0) as usize, e.z.ceil().max(1.0) as usize]
    }

    /// Check every parameter; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.voxel_m.is_finite() && self.voxel_m >= 0.002 && self.voxel_m <= 0.2) {
            return Err(format!("voxel_m = {} is not in [0.002, 0.2]", self.voxel_m));
        }
        let (a, b) = (&self.workspace_min, &self.workspace_max);
        if !(a.iter().chain(b.iter()).all(|v| v.is_finite()) && a.x < b.x && a.y < b.y && a.z < b.z) {
            return Err(format!("workspace: need finite min < max, got min {a:?} max {b:?}"));
        }
        let d = self.grid_dims();
        let n = d[0] as u128 * d[1] as u128 * d[2] as u128;
        if n > MAX_VOXELS as u128 {
            return Err(format!("workspace / voxel_m gives {n} voxels (at most {MAX_VOXELS})"));
        }
        let checks = [
            ("truncation_voxels", self.truncation_voxels, 1.0),
            ("surface_band_voxels", self.surface_band_voxels, 0.0),
            ("forget_after_s", self.forget_after_s, 0.0),
            ("min_depth_m", self.min_depth_m, 0.0),
            ("robot_clearance_m", self.robot_clearance_m, 0.0),
            ("static_hold_speed_m_per_s", self.static_hold_speed_m_per_s, 0.0),
            ("static_hold_shrink_m_per_s", self.static_hold_shrink_m_per_s, 1e-6),
            ("static_hold_max_growth", self.static_hold_max_growth, 1.0),
        ];
        for (what, v, lo) in checks {
            if !(v.is_finite() && v >= lo) {
                return Err(format!("{what} = {v} must be finite and >= {lo}"));
            }
        }
        if !(self.max_depth_m.is_finite() && self.max_depth_m > self.min_depth_m) {
            return Err(format!("max_depth_m = {} must be finite and > min_depth_m", self.max_depth_m));
        }
        if self.max_weight == 0 || self.min_weight == 0 || self.min_weight > self.max_weight {
            return Err(format!("need 1 <= min_weight ({}) <= max_weight ({})", self.min_weight, self.max_weight));
        }
        let need = self.voxel_half_diagonal() + self.robot_clearance_m;
        if !(self.robot_padding_m.is_finite() && self.robot_padding_m > need) {
            return Err(format!(
                "robot_padding_m = {} must exceed the voxel half-diagonal plus robot_clearance_m ({need:.4})",
                self.robot_padding_m
            ));
        }
        if !(self.dbscan_eps_m.is_finite()
            && self.dbscan_eps_m >= self.voxel_m
            && self.dbscan_eps_m <= 8.0 * self.voxel_m)
        {
            return Err(format!("dbscan_eps_m = {} must be in [1, 8] voxels", self.dbscan_eps_m));
        }
        if self.dbscan_min_points == 0 {
            return Err("dbscan_min_points must be >= 1".into());
        }
        if self.max_obstacles == 0 || self.max_obstacles > MAX_OBSTACLES {
            return Err(format!("max_obstacles = {} must be in 1..={MAX_OBSTACLES}", self.max_obstacles));
        }
        let t = &self.tracker;
        if !(t.gate_m > 0.0 && t.timeout_s >= 0.0 && t.alpha > 0.0 && t.alpha <= 1.0 && t.beta > 0.0 && t.beta <= 1.0) {
            return Err(format!("tracker: need gate_m > 0, timeout_s >= 0, alpha and beta in (0, 1]: {t:?}"));
        }
        for (i, c) in self.cameras.iter().enumerate() {
            c.validate().map_err(|e| format!("cameras[{i}] \"{}\": {e}", c.name))?;
        }
        Ok(())
    }
}

/// Wall time of each stage of one update, milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TimingMs {
    /// TSDF integration, depth-point marking and forgetting.
    pub integrate: f64,
    /// Robot self-filtering (pixels and voxels), joint-state interpolation included.
    pub filter: f64,
    /// Occupied-voxel extraction and DBSCAN.
    pub cluster: f64,
    /// Primitive fitting, robot clearance and tracking.
    pub fit: f64,
}

impl TimingMs {
    /// The sum of the stages.
    pub fn total(&self) -> f64 {
        self.integrate + self.filter + self.cluster + self.fit
    }

    /// Add another update's times.
    pub fn accumulate(&mut self, o: &TimingMs) {
        self.integrate += o.integrate;
        self.filter += o.filter;
        self.cluster += o.cluster;
        self.fit += o.fit;
    }
}

/// Counts of one update (for diagnostics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PerceptionStats {
    /// Depth frames integrated.
    pub frames: usize,
    /// Pixels removed as the robot.
    pub robot_pixels: usize,
    /// Occupied voxels before the voxel self-filter.
    pub occupied_voxels: usize,
    /// Occupied voxels removed as within the padded robot.
    pub robot_voxels: usize,
    /// Occupied voxels DBSCAN called noise (covered by no primitive).
    pub noise_voxels: usize,
    /// Clusters.
    pub clusters: usize,
    /// Primitives reported.
    pub obstacles: usize,
    /// Extra primitives made by halving clusters whose cover touched the robot.
    pub split_primitives: usize,
    /// Cluster pieces left out because even after halving they touched the robot.
    pub unclear_pieces: usize,
    /// Primitives left out because more than `max_obstacles` were found.
    pub over_capacity: usize,
}

/// The result of one update.
#[derive(Clone, Copy, Debug)]
pub struct PerceptionOutput {
    /// The obstacles, world frame, `stamp_ns` = the newest frame's stamp.
    pub obstacles: ObstacleBuffer,
    /// Per-stage wall time.
    pub timing_ms: TimingMs,
    /// Counts.
    pub stats: PerceptionStats,
}

/// Why an update was refused (nothing was integrated).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PerceptionError {
    /// A frame names a camera the configuration does not have.
    UnknownCamera {
        /// Index of the frame in the call.
        frame: usize,
        /// The camera index it gave.
        camera: usize,
    },
    /// A frame's depth has the wrong number of values.
    DepthSize {
        /// Index of the frame in the call.
        frame: usize,
        /// `width * height` of its camera.
        expected: usize,
        /// What it had.
        got: usize,
    },
    /// The robot state history is empty (the arm could not be filtered out).
    NoRobotState,
}

impl std::fmt::Display for PerceptionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PerceptionError::UnknownCamera { frame, camera } => {
                write!(f, "frame {frame}: camera index {camera} is not configured")
            }
            PerceptionError::DepthSize { frame, expected, got } => {
                write!(f, "frame {frame}: {got} depth values, the camera has {expected} pixels")
            }
            PerceptionError::NoRobotState => write!(f, "no robot state: the arm cannot be filtered out"),
        }
    }
}

impl std::error::Error for PerceptionError {}

/// The perception pipeline (see the [module docs](self)).
pub struct PerceptionPipeline {
    config: PerceptionConfig,
    model: RobotModel,
    caches: Vec<CameraCache>,
    tsdf: Tsdf,
    dbscan: GridDbscan,
    fitter: Fitter,
    tracker: Tracker,
    hold: StaticHold,
    spheres: WorldSpheres,
    depth: Vec<f32>,
    occupied: Vec<u32>,
    points: Vec<u32>,
    cluster_start: Vec<usize>,
    cluster_fill: Vec<usize>,
    cluster_pts: Vec<Vec3>,
    centroids: Vec<Vec3>,
    ids: Vec<u32>,
    velocities: Vec<Vec3>,
    pieces: Vec<Primitive>,
    found: Vec<(f64, Obstacle)>,
    last_stamp_ns: u64,
    decay_mark_ns: Option<u64>,
    seq: u64,
}

impl std::fmt::Debug for PerceptionPipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PerceptionPipeline")
            .field("config", &self.config)
            .field("grid", &self.tsdf.dims)
            .field("seq", &self.seq)
            .finish_non_exhaustive()
    }
}

impl PerceptionPipeline {
    /// A pipeline for `config` (validated) and the robot `model` (which must
    /// have collision spheres). Allocates every buffer.
    pub fn new(config: PerceptionConfig, model: &RobotModel) -> Result<Self, String> {
        config.validate()?;
        if model.spheres().is_empty() {
            return Err("the robot model has no collision spheres: the arm could not be filtered out".into());
        }
        let dims = config.grid_dims();
        let trunc = config.truncation_voxels * config.voxel_m;
        let tsdf = Tsdf::new(config.workspace_min, config.voxel_m, dims, trunc, config.max_weight);
        let dbscan = GridDbscan::new(dims, config.voxel_m, config.dbscan_eps_m);
        let caches = config.cameras.iter().map(CameraCache::new).collect();
        let max_pixels = config.cameras.iter().map(|c| c.pixels()).max().unwrap_or(0);
        Ok(Self {
            tracker: Tracker::new(config.tracker),
            hold: StaticHold::default(),
            model: model.clone(),
            caches,
            tsdf,
            dbscan,
            fitter: Fitter::default(),
            spheres: WorldSpheres::new(),
            depth: vec![0.0; max_pixels],
            occupied: Vec::new(),
            points: Vec::new(),
            cluster_start: Vec::new(),
            cluster_fill: Vec::new(),
            cluster_pts: Vec::new(),
            centroids: Vec::new(),
            ids: Vec::new(),
            velocities: Vec::new(),
            pieces: Vec::new(),
            found: Vec::new(),
            last_stamp_ns: 0,
            decay_mark_ns: None,
            seq: 0,
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &PerceptionConfig {
        &self.config
    }

    /// Forget the map and the tracks (ids keep increasing).
    pub fn reset(&mut self) {
        self.tsdf.reset();
        self.tracker.reset();
        self.hold.reset();
        self.decay_mark_ns = None;
    }

    /// The centres of the voxels the last update found occupied and kept
    /// (after the voxel self-filter), for inspection.
    pub fn occupied_centers(&self) -> Vec<Vec3> {
        self.points.iter().map(|&i| self.tsdf.center(i as usize)).collect()
    }

    /// Integrate `frames` (any cameras, any order) and report the obstacles.
    ///
    /// Each frame is self-filtered with the robot at its own stamp (from
    /// `robot`); the voxel self-filter and the robot clearance of the output
    /// use the robot at the newest frame's stamp. With no frames, the map is
    /// only aged and re-clustered. No allocation once the buffers have grown.
    pub fn process(
        &mut self,
        frames: &[DepthFrame],
        robot: &RobotStateHistory,
    ) -> Result<PerceptionOutput, PerceptionError> {
        for (i, f) in frames.iter().enumerate() {
            let cam = self
                .config
                .cameras
                .get(f.camera)
                .ok_or(PerceptionError::UnknownCamera { frame: i, camera: f.camera })?;
            if f.depth_m.len() != cam.pixels() {
                return Err(PerceptionError::DepthSize { frame: i, expected: cam.pixels(), got: f.depth_m.len() });
            }
        }
        if robot.is_empty() {
            return Err(PerceptionError::NoRobotState);
        }
        let mut timing = TimingMs::default();
        let mut stats = PerceptionStats { frames: frames.len(), ..Default::default() };
        let ms = |t: Instant| t.elapsed().as_secs_f64() * 1e3;
        let cfg = &self.config;
        self.tsdf.begin_update();
        let stamp = frames.iter().map(|f| f.stamp_ns).max().unwrap_or(self.last_stamp_ns).max(self.last_stamp_ns);
        for f in frames {
            let t0 = Instant::now();
            let cam = &cfg.cameras[f.camera];
            let cache = &self.caches[f.camera];
            let q = robot.interpolate(f.stamp_ns).unwrap_or_default();
            self.spheres.update(&self.model, &q);
            let depth = &mut self.depth[..cam.pixels()];
            stats.robot_pixels += filter_depth(
                cam,
                cache,
                &self.spheres,
                cfg.robot_padding_m,
                cfg.min_depth_m as f32,
                cfg.max_depth_m as f32,
                f.depth_m,
                depth,
            );
            timing.filter += ms(t0);
            let t0 = Instant::now();
            self.tsdf.integrate(cam, cache, depth, cfg.min_depth_m);
            self.tsdf.mark_hits(cam, cache, depth);
            timing.integrate += ms(t0);
        }
        // Forgetting: one weight step every forget_after_s / steps.
        let t0 = Instant::now();
        let steps = (cfg.max_weight - cfg.min_weight + 1) as f64;
        let period_ns = ((cfg.forget_after_s / steps) * 1e9).max(1.0) as u64;
        match self.decay_mark_ns {
            None => self.decay_mark_ns = Some(stamp),
            Some(mark) if stamp >= mark + period_ns => {
                let k = ((stamp - mark) / period_ns).min(255);
                for _ in 0..k {
                    self.tsdf.decay();
                }
                self.decay_mark_ns = Some(mark + k * period_ns);
            }
            Some(_) => {}
        }
        timing.integrate += ms(t0);
        self.last_stamp_ns = stamp;

        // Occupied voxels.
        let t0 = Instant::now();
        let band = (cfg.surface_band_voxels / cfg.truncation_voxels) as f32;
        self.tsdf.occupied(band, cfg.min_weight, &mut self.occupied);
        stats.occupied_voxels = self.occupied.len();
        timing.cluster += ms(t0);

        // Voxel self-filter at the newest configuration.
        let t0 = Instant::now();
        let q = robot.interpolate(stamp).unwrap_or_default();
        self.spheres.update(&self.model, &q);
        self.points.clear();
        for &v in &self.occupied {
            if !self.spheres.contains(&self.tsdf.center(v as usize), cfg.robot_padding_m) {
                self.points.push(v);
            }
        }
        stats.robot_voxels = self.occupied.len() - self.points.len();
        timing.filter += ms(t0);

        // DBSCAN, then the points of each cluster laid out contiguously.
        let t0 = Instant::now();
        let n_clusters = self.dbscan.run(&self.points, self.tsdf.dims, cfg.dbscan_min_points) as usize;
        let labels = &self.dbscan.labels;
        self.cluster_start.clear();
        self.cluster_start.resize(n_clusters + 1, 0);
        for &l in labels {
            if l != NOISE {
                self.cluster_start[l as usize + 1] += 1;
            } else {
                stats.noise_voxels += 1;
            }
        }
        for c in 0..n_clusters {
            self.cluster_start[c + 1] += self.cluster_start[c];
        }
        self.cluster_fill.clear();
        self.cluster_fill.extend_from_slice(&self.cluster_start[..n_clusters]);
        self.cluster_pts.clear();
        self.cluster_pts.resize(self.cluster_start[n_clusters], Vec3::zeros());
        for (i, &l) in labels.iter().enumerate() {
            if l != NOISE {
                let slot = &mut self.cluster_fill[l as usize];
                self.cluster_pts[*slot] = self.tsdf.center(self.points[i] as usize);
                *slot += 1;
            }
        }
        self.centroids.clear();
        for c in 0..n_clusters {
            let pts = &self.cluster_pts[self.cluster_start[c]..self.cluster_start[c + 1]];
            self.centroids.push(pts.iter().fold(Vec3::zeros(), |a, p| a + p) / pts.len() as f64);
        }
        stats.clusters = n_clusters;
        timing.cluster += ms(t0);

        // Tracking and fitting.
        let t0 = Instant::now();
        self.tracker.update(stamp, &self.centroids, &mut self.ids, &mut self.velocities);
        let inflate = cfg.voxel_half_diagonal();
        self.found.clear();
        self.hold.begin();
        for c in 0..n_clusters {
            let (a, b_end) = (self.cluster_start[c], self.cluster_start[c + 1]);
            self.pieces.clear();
            let unclear = fit_clear(
                &mut self.fitter,
                &mut self.cluster_pts[a..b_end],
                inflate,
                &self.spheres,
                cfg.robot_clearance_m,
                cfg.max_split_depth,
                &mut self.pieces,
            );
            stats.unclear_pieces += unclear;
            stats.split_primitives += self.pieces.len().saturating_sub(1);
            // A still object's box, steadied (it still contains the newest fit).
            if let ([Primitive::Box(b)], true) =
                (&mut self.pieces[..], self.velocities[c].norm() < cfg.static_hold_speed_m_per_s)
            {
                let (spheres, clearance) = (&self.spheres, cfg.robot_clearance_m);
                let pts = &self.cluster_pts[a..b_end];
                *b = self.hold.apply(
                    self.ids[c],
                    stamp,
                    b,
                    |rot| Fitter::box_with_axes(pts, rot, inflate).0,
                    cfg.static_hold_shrink_m_per_s,
                    cfg.static_hold_max_growth,
                    |h| spheres.min_distance(&Primitive::Box(*h)) > clearance,
                );
            }
            for p in &self.pieces {
                let o = Obstacle { id: self.ids[c], primitive: *p, velocity: self.velocities[c] };
                self.found.push((self.spheres.min_distance(p), o));
            }
        }
        self.hold.end();
        if self.found.len() > cfg.max_obstacles {
            self.found.sort_by(|a, b| a.0.total_cmp(&b.0));
            stats.over_capacity = self.found.len() - cfg.max_obstacles;
            self.found.truncate(cfg.max_obstacles);
            self.found.sort_by_key(|(_, o)| o.id);
        }
        let mut obstacles = ObstacleBuffer::new();
        obstacles.stamp_ns = stamp;
        self.seq += 1;
        obstacles.seq = self.seq;
        for (_, o) in &self.found {
            if obstacles.push(*o).is_err() {
                stats.over_capacity += 1;
            }
        }
        stats.obstacles = obstacles.len();
        timing.fit += ms(t0);
        Ok(PerceptionOutput { obstacles, timing_ms: timing, stats })
    }
}

/// Fit `points` with the smallest candidate that keeps `clearance` from the
/// robot; failing that, halve along the principal axis (up to `depth` times)
/// and fit each half. Pushes the primitives to `out`; returns the number of
/// pieces that could not be made clear (left out).
fn fit_clear(
    fitter: &mut Fitter,
    points: &mut [Vec3],
    inflate: f64,
    robot: &WorldSpheres,
    clearance: f64,
    depth: u32,
    out: &mut Vec<Primitive>,
) -> usize {
    if points.is_empty() {
        return 0;
    }
    let cands = fitter.candidates(points, inflate).by_volume();
    for (p, _) in cands {
        if p.is_valid() && robot.min_distance(&p) > clearance {
            out.push(p);
            return 0;
        }
    }
    if depth == 0 || points.len() < 2 {
        return 1;
    }
    let (a, b) = fit::split_in_half(points);
    fit_clear(fitter, a, inflate, robot, clearance, depth - 1, out)
        + fit_clear(fitter, b, inflate, robot, clearance, depth - 1, out)
}
