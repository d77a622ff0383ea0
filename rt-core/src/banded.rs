//! Symmetric positive-definite **block-banded** linear systems: a block
//! Cholesky factorization `A = L L^T` for matrices of at most [`MAX_BLOCKS`]
//! blocks of size [`MAX_JOINTS`] whose nonzero blocks lie within
//! [`BANDWIDTH`] blocks of the diagonal (block-tridiagonal or
//! block-pentadiagonal), as the normal equations of a trajectory over knots
//! are.
//!
//! The factorization can stop before the last block: it then leaves the
//! last block's **Schur complement** `S = A_nn - L_n,<n L_n,<n^T` and the
//! reduced right-hand side, so that a small constrained problem (a QP) can
//! be solved on the last block and the other blocks recovered by back
//! substitution. This is the Riccati-style recursion of a horizon solver.
//!
//! Cost: `O(blocks * BANDWIDTH^2 * MAX_JOINTS^3)`, linear in the number of
//! blocks. Wait-free, bounded, no allocation.

use crate::model::MAX_JOINTS;
use crate::qp::{MatN, VecN};

/// Most blocks a system has.
pub const MAX_BLOCKS: usize = 16;
/// Most block diagonals below the main one (2: pentadiagonal).
pub const BANDWIDTH: usize = 2;

/// A symmetric block-banded matrix: the diagonal blocks and, for each block
/// row `b`, the blocks `A[b][b - 1 - m]` for `m < BANDWIDTH` (the upper
/// triangle is their transpose). Blocks outside `0..n` are ignored.
#[derive(Clone, Copy, Debug)]
pub struct BandedMatrix {
    /// Number of blocks in use, at most [`MAX_BLOCKS`].
    pub n: usize,
    /// `diag[b] = A[b][b]` (symmetric).
    pub diag: [MatN; MAX_BLOCKS],
    /// `sub[b][m] = A[b][b - 1 - m]` (unused when `b < m + 1`).
    pub sub: [[MatN; BANDWIDTH]; MAX_BLOCKS],
}

impl BandedMatrix {
    /// All blocks zero, `n` blocks (clamped to [`MAX_BLOCKS`]). Wait-free, O(capacity).
    pub fn zeros(n: usize) -> Self {
        Self { n: n.min(MAX_BLOCKS), diag: [MatN::zeros(); MAX_BLOCKS], sub: [[MatN::zeros(); BANDWIDTH]; MAX_BLOCKS] }
    }

    /// `y = A x` over the `n` blocks. Wait-free, O(n).
    pub fn mul_vec(&self, x: &[VecN; MAX_BLOCKS], y: &mut [VecN; MAX_BLOCKS]) {
        let n = self.n.min(MAX_BLOCKS);
        for b in 0..n {
            y[b] = self.diag[b] * x[b];
        }
        for b in 0..n {
            for m in 0..BANDWIDTH {
                if b > m {
                    let c = b - 1 - m;
                    y[b] += self.sub[b][m] * x[c];
                    y[c] += self.sub[b][m].transpose() * x[b];
                }
            }
        }
    }
}

/// Why a factorization failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BandedError {
    /// A pivot block was not positive definite (or not finite).
    NotPositiveDefinite,
    /// `eliminate` was neither `n - 1` nor `n`, or `n` was 0 or above [`MAX_BLOCKS`].
    BadShape,
}

/// The factor of a [`BandedMatrix`]: `L[b][b]` (stored as its inverse),
/// `L[b][b - 1 - m]`, and, when the last block was not eliminated, its
/// Schur complement.
#[derive(Clone, Copy, Debug)]
pub struct BandedCholesky {
    n: usize,
    eliminated: usize,
    /// `L[b][b]^-1` (lower triangular).
    diag_inv: [MatN; MAX_BLOCKS],
    /// `L[b][b - 1 - m]`.
    sub: [[MatN; BANDWIDTH]; MAX_BLOCKS],
    schur: MatN,
}

impl Default for BandedCholesky {
    fn default() -> Self {
        Self::new()
    }
}

impl BandedCholesky {
    /// An empty factor (factor before use). Wait-free.
    pub fn new() -> Self {
        Self {
            n: 0,
            eliminated: 0,
            diag_inv: [MatN::zeros(); MAX_BLOCKS],
            sub: [[MatN::zeros(); BANDWIDTH]; MAX_BLOCKS],
            schur: MatN::zeros(),
        }
    }

    /// Factor `a`, eliminating its first `eliminate` blocks: `eliminate =
    /// a.n` is the full factorization ([`Self::solve`]); `eliminate = a.n - 1`
    /// leaves the last block's Schur complement ([`Self::schur`],
    /// [`Self::forward`], [`Self::backward`]). Wait-free,
    /// `O(n * BANDWIDTH^2 * MAX_JOINTS^3)`, no allocation, no panic.
    pub fn factor(&mut self, a: &BandedMatrix, eliminate: usize) -> Result<(), BandedError> {
        self.factor_with(a.n, eliminate, |b| a.diag[b], |b, m| a.sub[b][m])
    }

    /// [`Self::factor`] of the `n`-block matrix whose blocks `diag(b)` and
    /// `sub(b, m) = A[b][b - 1 - m]` are produced on demand (each is asked
    /// for once), so that no [`BandedMatrix`] has to be stored. Same contract.
    pub fn factor_with(
        &mut self,
        n: usize,
        eliminate: usize,
        diag: impl Fn(usize) -> MatN,
        sub: impl Fn(usize, usize) -> MatN,
    ) -> Result<(), BandedError> {
        if n == 0 || n > MAX_BLOCKS || !(eliminate == n || eliminate + 1 == n) {
            return Err(BandedError::BadShape);
        }
        self.n = n;
        self.eliminated = eliminate;
        for b in 0..n {
            // L[b][c] for the band, left to right: c = b - BANDWIDTH .. b - 1.
            for m in (0..BANDWIDTH).rev() {
                if b <= m {
                    continue;
                }
                let c = b - 1 - m;
                // A[b][c] - sum_{j < c, in both bands} L[b][j] L[c][j]^T
                let mut s = sub(b, m);
                for mj in (m + 1)..BANDWIDTH {
                    // j = b - 1 - mj, in row c's band when c - j <= BANDWIDTH.
                    if b <= mj {
                        continue;
                    }
                    let j = b - 1 - mj;
                    let dc = c - j; // >= 1
                    if dc <= BANDWIDTH {
                        s -= self.sub[b][mj] * self.sub[c][dc - 1].transpose();
                    }
                }
                // L[b][c] = s L[c][c]^-T
                self.sub[b][m] = s * self.diag_inv[c].transpose();
            }
            let mut d = diag(b);
            for m in 0..BANDWIDTH {
                if b > m {
                    d -= self.sub[b][m] * self.sub[b][m].transpose();
                }
            }
            if b >= eliminate {
                self.schur = d;
                break;
            }
            if !d.iter().all(|v| v.is_finite()) {
                return Err(BandedError::NotPositiveDefinite);
            }
            let Some(ch) = nalgebra::Cholesky::new(d) else {
                return Err(BandedError::NotPositiveDefinite);
            };
            let l = ch.l();
            let Some(inv) = l.solve_lower_triangular(&MatN::identity()) else {
                return Err(BandedError::NotPositiveDefinite);
            };
            self.diag_inv[b] = inv;
        }
        Ok(())
    }

    /// The last block's Schur complement (after `factor(a, a.n - 1)`).
    /// Wait-free, O(1).
    pub fn schur(&self) -> &MatN {
        &self.schur
    }

    /// Forward substitution over the eliminated blocks, in place: `y_b =
    /// L_bb^-1 (rhs_b - sum L_bj y_j)`. Returns the last block's reduced
    /// right-hand side `rhs_last - sum L_last,j y_j` (after a full
    /// factorization, zero).
    /// Wait-free, O(n), no allocation.
    pub fn forward(&self, rhs: &mut [VecN; MAX_BLOCKS]) -> VecN {
        let n = self.n.min(MAX_BLOCKS);
        for b in 0..n {
            let mut s = rhs[b];
            for m in 0..BANDWIDTH {
                if b > m {
                    s -= self.sub[b][m] * rhs[b - 1 - m];
                }
            }
            if b >= self.eliminated {
                return s;
            }
            rhs[b] = self.diag_inv[b] * s;
        }
        VecN::zeros()
    }

    /// Back substitution: with `y` from [`Self::forward`] and the last
    /// block's solution `x_last` (ignored after a full factorization), writes
    /// every block's solution into `y`. Wait-free, O(n), no allocation.
    pub fn backward(&self, y: &mut [VecN; MAX_BLOCKS], x_last: &VecN) {
        let n = self.n.min(MAX_BLOCKS);
        if self.eliminated < n {
            y[n - 1] = *x_last;
        }
        for b in (0..self.eliminated.min(n)).rev() {
            let mut s = y[b];
            for m in 0..BANDWIDTH {
                let r = b + 1 + m;
                if r < n {
                    s -= self.sub[r][m].transpose() * y[r];
                }
            }
            y[b] = self.diag_inv[b].transpose() * s;
        }
    }

    /// Solve `A x = rhs` in place after a full factorization (`eliminate =
    /// n`). Wait-free, O(n), no allocation.
    pub fn solve(&self, rhs: &mut [VecN; MAX_BLOCKS]) {
        let _ = self.forward(rhs);
        self.backward(rhs, &VecN::zeros());
    }
}

/// The joints per block (the block size), for documentation and tests.
pub const BLOCK: usize = MAX_JOINTS;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optimizer::SeedRng;
    use std::vec;
    use std::vec::Vec;

    /// A random SPD block-banded matrix with block bandwidth `bw` (1:
    /// tridiagonal, 2: pentadiagonal): a sum of residual rows spanning `bw +
    /// 1` consecutive blocks, plus a small diagonal.
    fn random_banded(rng: &mut SeedRng, n: usize, bw: usize) -> BandedMatrix {
        let mut a = BandedMatrix::zeros(n);
        for b in 0..n {
            for i in 0..BLOCK {
                a.diag[b][(i, i)] += 0.1 + rng.next_f64();
            }
        }
        for start in 0..n {
            for _ in 0..6 {
                let span = (bw + 1).min(n - start);
                let mut r = [[0.0; BLOCK]; BANDWIDTH + 1];
                for blk in r.iter_mut().take(span) {
                    for v in blk.iter_mut() {
                        *v = 2.0 * rng.next_f64() - 1.0;
                    }
                }
                for p in 0..span {
                    for q in 0..=p {
                        let (bp, bq) = (start + p, start + q);
                        for i in 0..BLOCK {
                            for j in 0..BLOCK {
                                let v = r[p][i] * r[q][j];
                                if p == q {
                                    a.diag[bp][(i, j)] += v;
                                } else {
                                    a.sub[bp][bp - bq - 1][(i, j)] += v;
                                }
                            }
                        }
                    }
                }
            }
        }
        a
    }

    fn dense(a: &BandedMatrix) -> Vec<Vec<f64>> {
        let n = a.n * BLOCK;
        let mut m = vec![vec![0.0; n]; n];
        for b in 0..a.n {
            for i in 0..BLOCK {
                for j in 0..BLOCK {
                    m[b * BLOCK + i][b * BLOCK + j] = a.diag[b][(i, j)];
                }
            }
            for k in 0..BANDWIDTH {
                if b > k {
                    let c = b - 1 - k;
                    for i in 0..BLOCK {
                        for j in 0..BLOCK {
                            m[b * BLOCK + i][c * BLOCK + j] = a.sub[b][k][(i, j)];
                            m[c * BLOCK + j][b * BLOCK + i] = a.sub[b][k][(i, j)];
                        }
                    }
                }
            }
        }
        m
    }

    /// Textbook dense Cholesky solve.
    fn dense_solve(m: &[Vec<f64>], rhs: &[f64]) -> Vec<f64> {
        let n = rhs.len();
        let mut l = vec![vec![0.0; n]; n];
        for i in 0..n {
            for j in 0..=i {
                let mut s = m[i][j];
                for k in 0..j {
                    s -= l[i][k] * l[j][k];
                }
                if i == j {
                    assert!(s > 0.0, "dense reference: not SPD");
                    l[i][i] = s.sqrt();
                } else {
                    l[i][j] = s / l[j][j];
                }
            }
        }
        let mut y = vec![0.0; n];
        for i in 0..n {
            let mut s = rhs[i];
            for k in 0..i {
                s -= l[i][k] * y[k];
            }
            y[i] = s / l[i][i];
        }
        let mut x = vec![0.0; n];
        for i in (0..n).rev() {
            let mut s = y[i];
            for k in (i + 1)..n {
                s -= l[k][i] * x[k];
            }
            x[i] = s / l[i][i];
        }
        x
    }

    fn random_rhs(rng: &mut SeedRng, n: usize) -> [VecN; MAX_BLOCKS] {
        let mut r = [VecN::zeros(); MAX_BLOCKS];
        for blk in r.iter_mut().take(n) {
            for v in blk.iter_mut() {
                *v = 4.0 * rng.next_f64() - 2.0;
            }
        }
        r
    }

    fn flat(x: &[VecN; MAX_BLOCKS], n: usize) -> Vec<f64> {
        x[..n].iter().flat_map(|b| b.iter().copied()).collect()
    }

    #[test]
    fn banded_cholesky_matches_dense_on_random_tri_and_pentadiagonal_systems() {
        let mut rng = SeedRng::new(11);
        for bw in [1usize, 2] {
            for n in [1usize, 2, 3, 5, 8, 16] {
                for _ in 0..5 {
                    let a = random_banded(&mut rng, n, bw);
                    let rhs = random_rhs(&mut rng, n);
                    let expect = dense_solve(&dense(&a), &flat(&rhs, n));
                    let mut f = BandedCholesky::new();
                    f.factor(&a, n).unwrap();
                    let mut x = rhs;
                    f.solve(&mut x);
                    let got = flat(&x, n);
                    let scale = expect.iter().fold(1.0f64, |m, v| m.max(v.abs()));
                    for (g, e) in got.iter().zip(&expect) {
                        assert!((g - e).abs() <= 1e-9 * scale, "bw {bw} n {n}: {g} vs {e}");
                    }
                    // And the residual A x - b is small.
                    let mut ax = [VecN::zeros(); MAX_BLOCKS];
                    a.mul_vec(&x, &mut ax);
                    for b in 0..n {
                        assert!((ax[b] - rhs[b]).amax() < 1e-8, "residual");
                    }
                }
            }
        }
    }

    #[test]
    fn schur_complement_path_matches_the_full_solve() {
        let mut rng = SeedRng::new(5);
        for bw in [1usize, 2] {
            for n in [2usize, 3, 8, 16] {
                let a = random_banded(&mut rng, n, bw);
                let rhs = random_rhs(&mut rng, n);
                let expect = dense_solve(&dense(&a), &flat(&rhs, n));
                let mut f = BandedCholesky::new();
                f.factor(&a, n - 1).unwrap();
                let mut y = rhs;
                let r = f.forward(&mut y);
                let s = *f.schur();
                let x_last = s.cholesky().expect("Schur complement of an SPD matrix is SPD").solve(&r);
                f.backward(&mut y, &x_last);
                let got = flat(&y, n);
                for (g, e) in got.iter().zip(&expect) {
                    assert!((g - e).abs() <= 1e-9 * (1.0 + e.abs()), "bw {bw} n {n}: {g} vs {e}");
                }
            }
        }
    }

    #[test]
    fn rejects_indefinite_and_bad_shapes() {
        let mut a = BandedMatrix::zeros(3);
        for b in 0..3 {
            a.diag[b] = MatN::identity();
        }
        a.diag[1][(2, 2)] = -1.0;
        let mut f = BandedCholesky::new();
        assert_eq!(f.factor(&a, 3), Err(BandedError::NotPositiveDefinite));
        assert_eq!(f.factor(&a, 1), Err(BandedError::BadShape));
        assert_eq!(f.factor(&BandedMatrix::zeros(0), 0), Err(BandedError::BadShape));
        a.diag[1][(2, 2)] = f64::NAN;
        assert_eq!(f.factor(&a, 3), Err(BandedError::NotPositiveDefinite));
    }
}
