//! Symmetric positive-definite banded matrices and their Cholesky factors, for the constrained MPC's banded QP
//! path ([`crate::qp`]): one factorisation per interior-point iteration, so it is the floor of that path.
//!
//! Storage: the lower band by rows. Row `i` holds `A[i, i - bw ..= i]` in `bw + 1` consecutive slots, the
//! diagonal last, with the slots left of column 0 unused (zero). In that layout the factorisation's updates run
//! along contiguous slices of rows, and both triangular solves run along rows.

// Loops over several arrays by one row/entry counter, on purpose (as in `kernels`).
#![allow(clippy::needless_range_loop)]

use crate::error::{CoreError, Result};
use crate::kernels;

/// Columns a factorisation step takes at once (see [`BandMatrix::cholesky_in_place`]).
const PANEL: usize = 4;

/// A symmetric `n x n` matrix of bandwidth `bw` (`A[i, j] = 0` for `|i - j| > bw`), lower band stored by rows.
#[derive(Debug, Clone, PartialEq)]
pub struct BandMatrix {
    n: usize,
    bw: usize,
    data: Vec<f64>,
}

impl BandMatrix {
    /// The zero matrix.
    pub fn zeros(n: usize, bw: usize) -> Self {
        BandMatrix {
            n,
            bw,
            data: vec![0.0; n * (bw + 1)],
        }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn bandwidth(&self) -> usize {
        self.bw
    }

    /// Position of `A[i, j]` (`j <= i <= j + bw`) in the storage.
    #[inline]
    pub fn slot(&self, i: usize, j: usize) -> usize {
        debug_assert!(j <= i && i - j <= self.bw);
        i * (self.bw + 1) + self.bw - (i - j)
    }

    /// The stored values (see the module docs), for adding entries by [`BandMatrix::slot`].
    pub fn data_mut(&mut self) -> &mut [f64] {
        &mut self.data
    }

    pub fn data(&self) -> &[f64] {
        &self.data
    }

    /// `A x` (the full symmetric matrix): each stored row once, as a dot product with `x` (the lower part) and
    /// an `axpy` into `out` (the upper part).
    pub fn matvec(&self, x: &[f64], out: &mut [f64]) {
        let (n, w) = (self.n, self.bw + 1);
        out[..n].fill(0.0);
        for i in 0..n {
            let lo = i.saturating_sub(self.bw);
            let row = &self.data[i * w + self.bw - (i - lo)..(i + 1) * w];
            let (off, diag) = row.split_at(row.len() - 1);
            let xi = x[i];
            for (o, &a) in out[lo..i].iter_mut().zip(off) {
                *o += a * xi;
            }
            out[i] += diag[0] * xi + short_dot(off, &x[lo..i]);
        }
    }

    /// The Cholesky factor `L` (`A = L L^T`, lower, the same band) in place of `A`.
    ///
    /// Right-looking in panels of four columns: a panel's columns (from its diagonal to the band's end) are
    /// copied to contiguous buffers and factored there, written back, and the rows below take the panel's
    /// rank-4 update in one pass ([`kernels::band_panel_update`]: each row a contiguous slice, one load and store
    /// of `A` for four multiply-adds). The row-oriented form, a dot product per entry, does the same arithmetic
    /// but waits on each dot's sum, and the rank-1 form stores every entry once per column: both about 1.5 times
    /// slower here. The reciprocals of the diagonal are kept in `inv_diag` for the solves. `Err(Singular)` names
    /// the first pivot that is not positive (the matrix is numerically not positive definite).
    pub fn cholesky_in_place(&mut self, inv_diag: &mut Vec<f64>) -> Result<()> {
        let (n, bw, w) = (self.n, self.bw, self.bw + 1);
        inv_diag.clear();
        inv_diag.resize(n, 0.0);
        // Column k + q of the panel, rows k .. k + PANEL + bw (zero outside the band and the matrix).
        let len = PANEL + bw;
        let mut buf: [Vec<f64>; PANEL] = std::array::from_fn(|_| vec![0.0; len]);
        let data = &mut self.data;
        let mut k = 0;
        while k < n {
            let p = PANEL.min(n - k);
            let rows = len.min(n - k); // rows k .. k + rows of the matrix
            for (q, b) in buf.iter_mut().enumerate() {
                b.fill(0.0);
                if q < p {
                    let c = k + q;
                    for t in q..rows.min(q + bw + 1) {
                        let i = k + t;
                        b[t] = data[i * w + bw - (i - c)];
                    }
                }
            }
            // The panel's own factorisation, column by column, on the buffers.
            for q in 0..p {
                let (left, right) = buf.split_at_mut(q + 1);
                let col = &mut left[q];
                let s = col[q];
                if !(s > 0.0 && s.is_finite()) {
                    return Err(CoreError::Singular {
                        name: "banded Newton matrix",
                        reason: format!("not positive definite (pivot {} is {s:e})", k + q),
                    });
                }
                let d = s.sqrt();
                let inv = 1.0 / d;
                inv_diag[k + q] = inv;
                col[q] = d;
                col[q + 1..].iter_mut().for_each(|v| *v *= inv);
                for (q2, other) in right.iter_mut().enumerate().take(p - q - 1) {
                    let q2 = q + 1 + q2;
                    let l = col[q2];
                    for (o, &v) in other[q2..].iter_mut().zip(&col[q2..]) {
                        *o -= l * v;
                    }
                }
            }
            for (q, b) in buf.iter().enumerate().take(p) {
                let c = k + q;
                for t in q..rows.min(q + bw + 1) {
                    let i = k + t;
                    data[i * w + bw - (i - c)] = b[t];
                }
            }
            // Rows r0 ..= last below the panel: A[i, r0 ..= i] -= sum_q L[i, k + q] L[r0 ..= i, k + q].
            let r0 = k + p;
            if r0 < n && bw > 0 {
                let last = (k + p - 1 + bw).min(n - 1);
                let cols: [&[f64]; PANEL] = std::array::from_fn(|q| &buf[q][p..]);
                // Row r0 + t starts its slice at slot bw - t: data[(r0 + t) * w + bw - t ..].
                kernels::band_panel_update(data, r0 * w + bw, w, last - r0, cols);
            }
            k += p;
        }
        Ok(())
    }

    /// Solve `L L^T x = b` in place, `self` holding `L` from [`BandMatrix::cholesky_in_place`].
    pub fn cholesky_solve_in_place(&self, inv_diag: &[f64], x: &mut [f64]) {
        let (n, bw, w) = (self.n, self.bw, self.bw + 1);
        // L y = b, along rows.
        for i in 0..n {
            let lo = i.saturating_sub(bw);
            let row = &self.data[i * w + bw - (i - lo)..i * w + bw];
            let s = x[i] - short_dot(row, &x[lo..i]);
            x[i] = s * inv_diag[i];
        }
        // L^T x = y: row i of L holds column i of L^T; eliminate it from the rows above.
        for i in (0..n).rev() {
            x[i] *= inv_diag[i];
            let xi = x[i];
            let lo = i.saturating_sub(bw);
            let row = &self.data[i * w + bw - (i - lo)..i * w + bw];
            for (xk, &l) in x[lo..i].iter_mut().zip(row) {
                *xk -= l * xi;
            }
        }
    }
}

/// Dot product of two short rows (at most a bandwidth long) with four partial sums, inline: the kernels'
/// dispatched `dot` costs more than such a row's work.
#[inline]
fn short_dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..4 {
            acc[l] += x[l] * y[l];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A random SPD banded matrix (dense copy and band form).
    fn random_spd(n: usize, bw: usize, seed: u64) -> (Vec<f64>, BandMatrix) {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        let mut dense = vec![0.0; n * n];
        for i in 0..n {
            for j in i.saturating_sub(bw)..i {
                let v = next();
                dense[i * n + j] = v;
                dense[j * n + i] = v;
            }
            dense[i * n + i] = 2.0 * bw as f64 + 1.0 + next();
        }
        let mut band = BandMatrix::zeros(n, bw);
        for i in 0..n {
            for j in i.saturating_sub(bw)..=i {
                let s = band.slot(i, j);
                band.data_mut()[s] = dense[i * n + j];
            }
        }
        (dense, band)
    }

    #[test]
    fn matvec_and_solve_match_the_dense_matrix() {
        for &(n, bw) in &[
            (1usize, 0usize),
            (7, 0),
            (9, 3),
            (40, 11),
            (13, 20),
            (50, 5),
            (101, 30),
            (64, 7),
            (9, 8),
        ] {
            let bw = bw.min(n.saturating_sub(1));
            let (dense, band) = random_spd(n, bw, (n * 31 + bw) as u64);
            let x: Vec<f64> = (0..n).map(|k| (k as f64 * 0.7).sin()).collect();
            let mut ax = vec![0.0; n];
            band.matvec(&x, &mut ax);
            for i in 0..n {
                let want: f64 = (0..n).map(|j| dense[i * n + j] * x[j]).sum();
                assert!(
                    (ax[i] - want).abs() <= 1e-12 * (1.0 + want.abs()),
                    "{n} {bw}"
                );
            }
            let mut fac = band.clone();
            let mut inv = Vec::new();
            fac.cholesky_in_place(&mut inv).unwrap(); // ok: test
            let mut sol = ax.clone();
            fac.cholesky_solve_in_place(&inv, &mut sol);
            for (s, xi) in sol.iter().zip(&x) {
                assert!((s - xi).abs() <= 1e-12, "{n} {bw}: {s} vs {xi}");
            }
        }
    }

    #[test]
    fn an_indefinite_matrix_is_an_error_not_a_panic() {
        let mut band = BandMatrix::zeros(3, 1);
        for (i, j, v) in [
            (0, 0, 1.0),
            (1, 0, 2.0),
            (1, 1, 1.0),
            (2, 1, 0.0),
            (2, 2, 1.0),
        ] {
            let s = band.slot(i, j);
            band.data_mut()[s] = v;
        }
        let mut inv = Vec::new();
        assert!(matches!(
            band.cholesky_in_place(&mut inv),
            Err(CoreError::Singular { .. })
        ));
    }
}
