//! A fixed-capacity snapshot of the obstacles perception reports, and the
//! broad-phase queries the collision cost runs against it.
//!
//! An [`ObstacleBuffer`] is a plain value (no heap, no interior pointers), so
//! it can be copied through a lock-free slot from the perception thread to the
//! control thread. Every primitive in it has passed [`Primitive::is_valid`]
//! (enforced by [`ObstacleBuffer::push`]), so the distance queries never see
//! non-finite obstacle data.

use crate::geometry::{Primitive, Sphere, SphereDistance};
use crate::math::Vec3;
use core::sync::atomic::{AtomicU64, Ordering};

/// Most obstacles one buffer holds.
pub const MAX_OBSTACLES: usize = 64;

/// The frame an obstacle buffer is expressed in.
///
/// The control core only accepts [`FrameId::World`]: adapters transform
/// perception output into the world frame before publishing, and the consumer
/// rejects any other frame.
#[repr(u8)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum FrameId {
    /// The world frame (the robot base's parent frame used by the controller).
    #[default]
    World = 0,
}

impl FrameId {
    /// The wire value (`World` = 0).
    ///
    /// Wait-free, O(1), no allocation.
    pub const fn as_u8(self) -> u8 {
        self as u8
    }

    /// Decode a wire value; `None` for a frame the core does not know.
    ///
    /// Wait-free, O(1), no allocation.
    pub const fn from_u8(v: u8) -> Option<FrameId> {
        match v {
            0 => Some(FrameId::World),
            _ => None,
        }
    }
}

/// One obstacle: a primitive (world frame) with an id and a velocity estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Obstacle {
    /// Perception's track id (stable across frames for the same object).
    pub id: u32,
    /// The shape, world frame.
    pub primitive: Primitive,
    /// Linear velocity estimate, world frame, m/s (zero if unknown).
    pub velocity: Vec3,
}

impl Obstacle {
    /// Filler for unused buffer slots (never visible through the API).
    const FILLER: Obstacle = Obstacle {
        id: 0,
        primitive: Primitive::Sphere(Sphere { center: Vec3::new(0.0, 0.0, 0.0), radius: 0.0 }),
        velocity: Vec3::new(0.0, 0.0, 0.0),
    };
}

/// Why [`ObstacleBuffer::push`] refused an obstacle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObstacleError {
    /// The buffer already holds [`MAX_OBSTACLES`] obstacles.
    Full,
    /// The primitive failed [`Primitive::is_valid`] (non-finite, non-positive
    /// size, non-unit normal or non-rotation matrix).
    InvalidPrimitive {
        /// The offending obstacle's id.
        id: u32,
    },
    /// The velocity has a non-finite component.
    NonFiniteVelocity {
        /// The offending obstacle's id.
        id: u32,
    },
}

impl core::fmt::Display for ObstacleError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            ObstacleError::Full => write!(f, "more than {MAX_OBSTACLES} obstacles"),
            ObstacleError::InvalidPrimitive { id } => write!(f, "obstacle {id}: invalid primitive"),
            ObstacleError::NonFiniteVelocity { id } => {
                write!(f, "obstacle {id}: non-finite velocity")
            }
        }
    }
}

/// A fixed-capacity list of at most [`MAX_OBSTACLES`] validated obstacles,
/// with the header of the perception message it came from.
#[derive(Clone, Copy, Debug)]
pub struct ObstacleBuffer {
    /// The frame of every primitive and velocity (the core accepts only
    /// [`FrameId::World`]).
    pub frame: FrameId,
    /// Perception timestamp of the snapshot, nanoseconds (monotonic clock).
    pub stamp_ns: u64,
    /// Sequence number of the snapshot (increments per publication).
    pub seq: u64,
    obstacles: [Obstacle; MAX_OBSTACLES],
    len: usize,
    /// Content version: 0 for a new (empty) buffer, a process-wide unique
    /// value after every mutation of the obstacles, copied with the buffer.
    /// Equal versions imply equal obstacles ([`ObstacleBuffer::same_obstacles`]).
    version: u64,
}

/// The next content version (process-wide, so two buffers built apart never
/// share one). Relaxed: only uniqueness matters, which `fetch_add` gives in
/// any order; the buffer's contents travel with it by copy, not through this.
static NEXT_VERSION: AtomicU64 = AtomicU64::new(1);

/// A fresh content version. Wait-free, O(1).
fn fresh_version() -> u64 {
    NEXT_VERSION.fetch_add(1, Ordering::Relaxed)
}

impl Default for ObstacleBuffer {
    fn default() -> Self {
        Self::new()
    }
}

impl PartialEq for ObstacleBuffer {
    /// Headers and the live obstacles are equal (unused slots are ignored).
    fn eq(&self, other: &Self) -> bool {
        self.frame == other.frame
            && self.stamp_ns == other.stamp_ns
            && self.seq == other.seq
            && self.as_slice() == other.as_slice()
    }
}

impl ObstacleBuffer {
    /// Move every obstacle along its velocity estimate by `dt_s` seconds
    /// (prediction). Wait-free, O(len), no allocation.
    pub fn translate_by_velocity(&mut self, dt_s: f64) {
        self.version = fresh_version();
        for o in self.obstacles[..self.len].iter_mut() {
            o.primitive = o.primitive.translated(&(o.velocity * dt_s));
        }
    }

    /// Mutable access to the live obstacles (for in-place prediction).
    /// Wait-free, O(1).
    pub fn as_mut_slice(&mut self) -> &mut [Obstacle] {
        self.version = fresh_version();
        &mut self.obstacles[..self.len]
    }

    /// An empty buffer: world frame, stamp 0, seq 0.
    ///
    /// Wait-free, O(1), no allocation.
    pub const fn new() -> Self {
        Self {
            frame: FrameId::World,
            stamp_ns: 0,
            seq: 0,
            obstacles: [Obstacle::FILLER; MAX_OBSTACLES],
            len: 0,
            version: 0,
        }
    }

    /// Remove every obstacle; the header (`frame`, `stamp_ns`, `seq`) is kept.
    ///
    /// Wait-free, O(1), no allocation.
    pub fn clear(&mut self) {
        self.version = fresh_version();
        self.len = 0;
    }

    /// Append an obstacle after validating it. Rejects a full buffer
    /// ([`ObstacleError::Full`]), a primitive failing [`Primitive::is_valid`]
    /// ([`ObstacleError::InvalidPrimitive`]) and a non-finite velocity
    /// ([`ObstacleError::NonFiniteVelocity`]); a rejected obstacle leaves the
    /// buffer unchanged.
    ///
    /// Wait-free, O(1), no allocation.
    pub fn push(&mut self, obstacle: Obstacle) -> Result<(), ObstacleError> {
        if self.len >= MAX_OBSTACLES {
            return Err(ObstacleError::Full);
        }
        if !obstacle.primitive.is_valid() {
            return Err(ObstacleError::InvalidPrimitive { id: obstacle.id });
        }
        let v = &obstacle.velocity;
        if !(v.x.is_finite() && v.y.is_finite() && v.z.is_finite()) {
            return Err(ObstacleError::NonFiniteVelocity { id: obstacle.id });
        }
        if let Some(slot) = self.obstacles.get_mut(self.len) {
            *slot = obstacle;
            self.len += 1;
            self.version = fresh_version();
        }
        Ok(())
    }

    /// Whether the two buffers hold the same obstacles (headers aside).
    /// O(1) when one is a copy of the other since its last change (equal
    /// content versions); otherwise it compares the obstacles, O(len).
    /// Wait-free, no allocation.
    #[inline]
    pub fn same_obstacles(&self, other: &Self) -> bool {
        (self.version == other.version && self.len == other.len) || self.as_slice() == other.as_slice()
    }

    /// The obstacles, in insertion order.
    ///
    /// Wait-free, O(1), no allocation.
    #[inline]
    pub fn as_slice(&self) -> &[Obstacle] {
        self.obstacles.get(..self.len).unwrap_or(&[])
    }

    /// Number of obstacles.
    ///
    /// Wait-free, O(1), no allocation.
    #[inline]
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when there is no obstacle.
    ///
    /// Wait-free, O(1), no allocation.
    #[inline]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The exact distance from the sphere (`center_world`, `radius`) to
    /// `primitive`, or `None` when the obstacle is farther than
    /// `cull_beyond`. A bounding-sphere test rejects far bounded obstacles
    /// without computing the exact distance. A non-finite query
    /// (`query_finite == false`) is never culled and reads as a NaN distance.
    #[inline]
    fn near(
        primitive: &Primitive,
        center_world: &Vec3,
        radius: f64,
        cull_beyond: f64,
        query_finite: bool,
    ) -> Option<SphereDistance> {
        if !query_finite {
            let d = primitive.distance_to_sphere(center_world, radius);
            return Some(SphereDistance { distance: f64::NAN, gradient: d.gradient });
        }
        if let Some((bound_center_world, bound_radius)) = primitive.bounding_sphere() {
            // Lower bound |c - bc| - br - r > cull  <=>  |c - bc| > s.
            let s = cull_beyond + bound_radius + radius;
            let dist2 = (center_world - bound_center_world).norm_squared();
            if s < 0.0 || dist2 > s * s {
                return None;
            }
        }
        let d = primitive.distance_to_sphere(center_world, radius);
        if d.distance > cull_beyond {
            None
        } else {
            Some(d)
        }
    }

    /// True when the query sphere is finite (NaN or infinity must never read
    /// as "far from everything").
    #[inline(always)]
    fn query_is_finite(center_world: &Vec3, radius: f64) -> bool {
        (center_world.x + center_world.y + center_world.z + radius).is_finite()
    }

    /// The closest obstacle to the sphere (`center_world`, `radius`) whose
    /// signed distance is at most `cull_beyond` metres, as `(index into
    /// as_slice(), distance)`; `None` if there is none. Ties go to the lower
    /// index.
    ///
    /// Obstacles whose bounding sphere is more than `cull_beyond` from the
    /// query sphere's surface are skipped without an exact distance (half-
    /// spaces are always evaluated exactly). Fail-safe on bad input: a
    /// non-finite (NaN or infinite) `center_world` or `radius` returns the
    /// first obstacle with a NaN distance (never `None` while the buffer has
    /// obstacles), and a NaN `cull_beyond` culls nothing.
    ///
    /// Wait-free, O(n) with n <= [`MAX_OBSTACLES`], no allocation.
    pub fn min_distance_to_sphere(
        &self,
        center_world: &Vec3,
        radius: f64,
        cull_beyond: f64,
    ) -> Option<(usize, SphereDistance)> {
        let query_finite = Self::query_is_finite(center_world, radius);
        let mut best: Option<(usize, SphereDistance)> = None;
        for (i, obstacle) in self.as_slice().iter().enumerate() {
            let Some(d) = Self::near(&obstacle.primitive, center_world, radius, cull_beyond, query_finite) else {
                continue;
            };
            if d.distance.is_nan() {
                return Some((i, d));
            }
            match best {
                Some((_, b)) if b.distance <= d.distance => {}
                _ => best = Some((i, d)),
            }
        }
        best
    }

    /// Call `f(index into as_slice(), distance)` for every obstacle whose
    /// signed distance to the sphere (`center_world`, `radius`) is at most
    /// `cull_beyond` metres, in index order, with the same culling and NaN
    /// semantics as [`Self::min_distance_to_sphere`] (a non-finite query
    /// reports every obstacle with a NaN distance).
    ///
    /// Wait-free, O(n) with n <= [`MAX_OBSTACLES`] (plus the cost of `f`), no
    /// allocation.
    pub fn for_each_within(
        &self,
        center_world: &Vec3,
        radius: f64,
        cull_beyond: f64,
        mut f: impl FnMut(usize, SphereDistance),
    ) {
        let query_finite = Self::query_is_finite(center_world, radius);
        for (i, obstacle) in self.as_slice().iter().enumerate() {
            if let Some(d) = Self::near(&obstacle.primitive, center_world, radius, cull_beyond, query_finite) {
                f(i, d);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Box3, Capsule, HalfSpace};
    use crate::math::{rot_from_quaternion, Mat3};

    struct Rng(u64);
    impl Rng {
        fn unit(&mut self) -> f64 {
            // SplitMix64.
            self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64
        }
        fn range(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * self.unit()
        }
        fn vec(&mut self, lo: f64, hi: f64) -> Vec3 {
            Vec3::new(self.range(lo, hi), self.range(lo, hi), self.range(lo, hi))
        }
        fn primitive(&mut self) -> Primitive {
            let kind = (self.unit() * 4.0) as u32;
            match kind {
                0 => Sphere { center: self.vec(-2.0, 2.0), radius: self.range(0.01, 0.4) }.into(),
                1 => {
                    let a = self.vec(-2.0, 2.0);
                    Capsule { a, b: a + self.vec(-0.5, 0.5), radius: self.range(0.01, 0.3) }.into()
                }
                2 => Box3 {
                    center: self.vec(-2.0, 2.0),
                    half_extents: self.vec(0.02, 0.5),
                    rot: rot_from_quaternion([
                        self.range(-1.0, 1.0),
                        self.range(-1.0, 1.0),
                        self.range(-1.0, 1.0),
                        self.range(-1.0, 1.0),
                    ]),
                }
                .into(),
                _ => {
                    let n = self.vec(-1.0, 1.0).normalize();
                    HalfSpace { normal: n, offset: self.range(-4.0, -1.0) }.into()
                }
            }
        }
    }

    fn obstacle(id: u32, primitive: Primitive) -> Obstacle {
        Obstacle { id, primitive, velocity: Vec3::zeros() }
    }

    fn ball(x: f64) -> Primitive {
        Sphere { center: Vec3::new(x, 0.0, 0.0), radius: 0.1 }.into()
    }

    #[test]
    fn new_is_empty_and_const() {
        const B: ObstacleBuffer = ObstacleBuffer::new();
        assert!(B.is_empty());
        assert_eq!(B.len(), 0);
        assert!(B.as_slice().is_empty());
        assert_eq!(B.frame, FrameId::World);
        assert_eq!(B.min_distance_to_sphere(&Vec3::zeros(), 0.1, 10.0), None);
        assert_eq!(FrameId::World.as_u8(), 0);
        assert_eq!(FrameId::from_u8(0), Some(FrameId::World));
        assert_eq!(FrameId::from_u8(7), None);
    }

    #[test]
    fn capacity_is_enforced() {
        let mut b = ObstacleBuffer::new();
        for i in 0..MAX_OBSTACLES {
            b.push(obstacle(i as u32, ball(i as f64))).unwrap();
        }
        assert_eq!(b.len(), MAX_OBSTACLES);
        assert_eq!(b.push(obstacle(999, ball(0.0))), Err(ObstacleError::Full));
        assert_eq!(b.len(), MAX_OBSTACLES);
        assert_eq!(b.as_slice()[MAX_OBSTACLES - 1].id, MAX_OBSTACLES as u32 - 1);
        let copy = b;
        assert_eq!(copy, b);
        b.seq = 5;
        b.clear();
        assert!(b.is_empty());
        assert_eq!(b.seq, 5);
        b.push(obstacle(1, ball(0.0))).unwrap();
        assert_eq!(b.len(), 1);
    }

    #[test]
    fn invalid_obstacles_are_rejected() {
        let mut b = ObstacleBuffer::new();
        let bad_sphere = Sphere { center: Vec3::zeros(), radius: -0.1 }.into();
        assert_eq!(b.push(obstacle(3, bad_sphere)), Err(ObstacleError::InvalidPrimitive { id: 3 }));
        let nan_capsule = Capsule { a: Vec3::new(f64::NAN, 0.0, 0.0), b: Vec3::zeros(), radius: 0.1 }.into();
        assert_eq!(b.push(obstacle(4, nan_capsule)), Err(ObstacleError::InvalidPrimitive { id: 4 }));
        let sheared = Box3 {
            center: Vec3::zeros(),
            half_extents: Vec3::new(0.1, 0.1, 0.1),
            rot: Mat3::new(1.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        };
        assert_eq!(b.push(obstacle(5, sheared.into())), Err(ObstacleError::InvalidPrimitive { id: 5 }));
        let bad_plane = HalfSpace { normal: Vec3::new(0.0, 0.0, 2.0), offset: 0.0 }.into();
        assert_eq!(b.push(obstacle(6, bad_plane)), Err(ObstacleError::InvalidPrimitive { id: 6 }));
        let fast = Obstacle { id: 7, primitive: ball(0.0), velocity: Vec3::new(0.0, f64::INFINITY, 0.0) };
        assert_eq!(b.push(fast), Err(ObstacleError::NonFiniteVelocity { id: 7 }));
        assert!(b.is_empty());
        use std::string::ToString;
        assert_eq!(ObstacleError::InvalidPrimitive { id: 3 }.to_string(), "obstacle 3: invalid primitive");
        assert_eq!(ObstacleError::Full.to_string(), "more than 64 obstacles");
    }

    #[test]
    fn culling_matches_brute_force_on_random_scenes() {
        let mut rng = Rng(42);
        let mut hits = 0;
        let mut nones = 0;
        let mut culled_total = 0usize;
        for _ in 0..2000 {
            let mut b = ObstacleBuffer::new();
            let n = (rng.unit() * (MAX_OBSTACLES as f64 + 1.0)) as usize;
            for i in 0..n {
                let p = rng.primitive();
                b.push(obstacle(i as u32, p)).unwrap();
            }
            let c = rng.vec(-2.5, 2.5);
            let r = rng.range(0.01, 0.2);
            let cull = rng.range(-0.1, 1.0);
            // Brute force: exact distance to everything.
            let mut brute: Option<(usize, SphereDistance)> = None;
            let mut within = std::vec::Vec::new();
            for (i, o) in b.as_slice().iter().enumerate() {
                let d = o.primitive.distance_to_sphere(&c, r);
                if d.distance <= cull {
                    within.push((i, d));
                    if brute.is_none_or(|(_, bd)| d.distance < bd.distance) {
                        brute = Some((i, d));
                    }
                }
            }
            let got = b.min_distance_to_sphere(&c, r, cull);
            assert_eq!(got, brute);
            let mut seen = std::vec::Vec::new();
            b.for_each_within(&c, r, cull, |i, d| seen.push((i, d)));
            assert_eq!(seen, within);
            culled_total += n - within.len();
            if got.is_some() {
                hits += 1;
            } else {
                nones += 1;
            }
        }
        assert!(hits > 200 && nones > 50, "hits {hits} nones {nones}");
        assert!(culled_total > 1000);
    }

    #[test]
    fn culling_skips_far_bounded_obstacles_only() {
        let mut b = ObstacleBuffer::new();
        b.push(obstacle(0, ball(5.0))).unwrap();
        b.push(obstacle(1, ball(1.0))).unwrap();
        b.push(obstacle(2, HalfSpace { normal: Vec3::new(0.0, 0.0, 1.0), offset: -10.0 }.into())).unwrap();
        let (i, d) = b.min_distance_to_sphere(&Vec3::zeros(), 0.1, 2.0).unwrap();
        assert_eq!(i, 1);
        assert!((d.distance - 0.8).abs() < 1e-15);
        assert_eq!(b.min_distance_to_sphere(&Vec3::zeros(), 0.1, 0.5), None);
        let (i, _) = b.min_distance_to_sphere(&Vec3::zeros(), 0.1, 20.0).unwrap();
        assert_eq!(i, 1);
        let (i, d) = b.min_distance_to_sphere(&Vec3::new(1.0, 0.0, -12.0), 0.1, 20.0).unwrap();
        assert_eq!(i, 2);
        assert!((d.distance + 2.1).abs() < 1e-12);
        let mut count = 0;
        b.for_each_within(&Vec3::zeros(), 0.1, 20.0, |_, _| count += 1);
        assert_eq!(count, 3);
    }

    #[test]
    fn nan_query_is_not_reported_clear() {
        let mut b = ObstacleBuffer::new();
        b.push(obstacle(0, ball(5.0))).unwrap();
        b.push(obstacle(1, ball(1.0))).unwrap();
        let nan = Vec3::new(f64::NAN, 0.0, 0.0);
        let (i, d) = b.min_distance_to_sphere(&nan, 0.1, 0.5).unwrap();
        assert_eq!(i, 0);
        assert!(d.distance.is_nan());
        let (_, d) = b.min_distance_to_sphere(&Vec3::zeros(), f64::NAN, 0.5).unwrap();
        assert!(d.distance.is_nan());
        let inf = Vec3::new(f64::INFINITY, 0.0, 0.0);
        let (i, d) = b.min_distance_to_sphere(&inf, 0.1, 0.5).unwrap();
        assert_eq!(i, 0);
        assert!(d.distance.is_nan());
        // NaN cull distance culls nothing: the closest obstacle is reported.
        let (i, d) = b.min_distance_to_sphere(&Vec3::zeros(), 0.1, f64::NAN).unwrap();
        assert_eq!(i, 1);
        assert!((d.distance - 0.8).abs() < 1e-15);
        let mut count = 0;
        b.for_each_within(&nan, 0.1, 0.5, |_, d| {
            assert!(d.distance.is_nan());
            count += 1
        });
        assert_eq!(count, 2);
    }

    /// Copies share the content version (O(1) comparison); every mutation
    /// gives a fresh one; buffers built apart with the same obstacles still
    /// compare equal (by content), and different obstacles never do.
    #[test]
    fn same_obstacles_follows_copies_and_every_mutation() {
        let o = |id: u32, x: f64| Obstacle {
            id,
            primitive: Sphere { center: Vec3::new(x, 0.0, 0.5), radius: 0.1 }.into(),
            velocity: Vec3::new(0.1, 0.0, 0.0),
        };
        let mut a = ObstacleBuffer::new();
        assert!(a.same_obstacles(&ObstacleBuffer::new()));
        a.push(o(1, 0.3)).unwrap();
        let copy = a;
        assert_eq!(copy.version, a.version);
        assert!(copy.same_obstacles(&a));
        // Built apart, same obstacles: different versions, equal content.
        let mut b = ObstacleBuffer::new();
        b.push(o(1, 0.3)).unwrap();
        assert_ne!(b.version, a.version);
        assert!(b.same_obstacles(&a));
        // Built apart, different obstacles.
        let mut c = ObstacleBuffer::new();
        c.push(o(1, 0.31)).unwrap();
        assert!(!c.same_obstacles(&a));
        // Each way of mutating a copy makes it differ from the original.
        let mut m = a;
        m.translate_by_velocity(0.5);
        assert_ne!(m.version, a.version);
        assert!(!m.same_obstacles(&a));
        let mut m = a;
        m.as_mut_slice()[0].id = 9;
        assert!(!m.same_obstacles(&a));
        let mut m = a;
        m.clear();
        assert!(!m.same_obstacles(&a));
        let mut m = a;
        m.push(o(2, 0.8)).unwrap();
        assert!(!m.same_obstacles(&a));
        // A rejected push leaves the buffer (and its version) as it was.
        let mut m = a;
        let bad = Obstacle { velocity: Vec3::new(f64::NAN, 0.0, 0.0), ..o(3, 0.1) };
        assert!(m.push(bad).is_err());
        assert_eq!(m.version, a.version);
    }
}
