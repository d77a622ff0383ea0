//! Synthetic data for the calibration tests: a seeded generator, Gaussian
//! noise on points and poses, random rotations and robot poses.
#![allow(dead_code)]

use calibration::geometry::{pose_distance, so3_exp, SplitMix64};
use calibration::{Transform, Vec3};

/// Gaussian samples from a seeded SplitMix64 (Box-Muller).
pub struct Rng(SplitMix64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(SplitMix64::new(seed))
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
    /// Standard normal.
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
    /// A vector of independent N(0, sigma^2) entries.
    pub fn gauss3(&mut self, sigma: f64) -> Vec3 {
        Vec3::new(self.normal(), self.normal(), self.normal()) * sigma
    }
    /// A vector uniform in the box [-h, h]^3.
    pub fn box3(&mut self, h: Vec3) -> Vec3 {
        Vec3::new(self.range(-h.x, h.x), self.range(-h.y, h.y), self.range(-h.z, h.z))
    }
    /// A uniform random unit axis.
    pub fn axis(&mut self) -> Vec3 {
        loop {
            let v = self.box3(Vec3::new(1.0, 1.0, 1.0));
            let n = v.norm();
            if n > 0.1 && n <= 1.0 {
                return v / n;
            }
        }
    }
    /// A rotation about a random axis by an angle uniform in [-max, max].
    pub fn rotation(&mut self, max_angle: f64) -> calibration::Mat3 {
        let axis = self.axis();
        so3_exp(&(axis * self.range(-max_angle, max_angle)))
    }
    /// `t` with Gaussian noise: position sigma_m per axis, rotation sigma_rad
    /// per axis (body frame).
    pub fn noisy(&mut self, t: &Transform, sigma_m: f64, sigma_rad: f64) -> Transform {
        Transform { rot: t.rot * so3_exp(&self.gauss3(sigma_rad)), pos: t.pos + self.gauss3(sigma_m) }
    }
}

pub fn tf(pos: [f64; 3], rotvec: [f64; 3]) -> Transform {
    Transform { rot: so3_exp(&Vec3::from(rotvec)), pos: Vec3::from(pos) }
}

/// Gripper poses around a home pose in front of the robot: rotations up to
/// `max_angle` about random axes, translations within +-(0.15, 0.15, 0.1) m.
pub fn robot_poses(rng: &mut Rng, n: usize, max_angle: f64) -> Vec<Transform> {
    let home = tf([0.5, 0.0, 0.4], [std::f64::consts::PI, 0.0, 0.0]);
    (0..n)
        .map(|_| Transform {
            rot: home.rot * rng.rotation(max_angle),
            pos: home.pos + rng.box3(Vec3::new(0.15, 0.15, 0.1)),
        })
        .collect()
}

/// Position error (mm) and rotation error (deg) of `got` against `want`.
pub fn err_mm_deg(got: &Transform, want: &Transform) -> (f64, f64) {
    let (m, r) = pose_distance(got, want);
    (m * 1e3, r.to_degrees())
}

pub const NOISE_M: f64 = 0.5e-3;
pub const NOISE_RAD: f64 = 0.05 * std::f64::consts::PI / 180.0;
/// The stated tolerances at that noise.
pub const TOL_MM: f64 = 1.0;
pub const TOL_DEG: f64 = 0.1;
