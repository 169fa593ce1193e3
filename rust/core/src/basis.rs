//! The sparse spatial basis `G(c) = sum_k c_k E_k`: for each (bin, actuator) pair within reach, the linear
//! interpolation of the distance `|i - centres[j]|` (in bins) onto the knots `0..p`, knot `p` being an implicit zero.
//! The rule is the one of `cdmpm.model._interp_weights`, reproduced operation for operation.

use crate::error::{check_finite, check_len, check_shape, CoreError, Result};

/// Largest number of knots accepted (the step-3 Gram matrix is `p x p`).
pub const MAX_KNOTS: usize = 1 << 16;
/// Largest number of bins a basis accepts.
pub const MAX_BINS: usize = 10_000_000;

/// One (bin, actuator) pair within reach: weight `w_lo` on knot `k_lo`, weight `w_hi` on knot `k_lo + 1`
/// (`w_hi == 0` when that entry does not exist).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    pub actuator: usize,
    pub k_lo: usize,
    pub w_lo: f64,
    pub w_hi: f64,
}

impl Pair {
    /// `G(c)_ij` of this pair.
    #[inline]
    pub fn value(&self, c: &[f64]) -> f64 {
        let mut g = self.w_lo * c[self.k_lo];
        if self.w_hi != 0.0 {
            g += self.w_hi * c[self.k_lo + 1];
        }
        g
    }
}

/// The basis of one mapping. Pairs are stored per bin (compressed rows), actuators ascending within a bin.
#[derive(Debug, Clone)]
pub struct Basis {
    n_bins: usize,
    n_actuators: usize,
    p: usize,
    centres: Vec<f64>,
    row_ptr: Vec<usize>,
    pairs: Vec<Pair>,
}

impl Basis {
    /// Build the basis of `n_bins` bins, actuator response centres `centres` (bin coordinates) and `p` knots.
    pub fn new(n_bins: usize, centres: &[f64], p: usize) -> Result<Self> {
        // The upper bound keeps a mistaken size from turning into an allocation failure, which aborts the
        // process instead of raising: no scanner measures ten million bins.
        if !(1..=MAX_BINS).contains(&n_bins) {
            return Err(CoreError::InvalidArgument {
                name: "n_bins",
                value: n_bins.to_string(),
                reason: format!("must be in 1..={MAX_BINS}"),
            });
        }
        if !(1..=MAX_KNOTS).contains(&p) {
            return Err(CoreError::InvalidArgument {
                name: "p",
                value: p.to_string(),
                reason: format!("must be in 1..={MAX_KNOTS}"),
            });
        }
        check_finite("centres", centres, 1)?;
        let mut row_ptr = Vec::with_capacity(n_bins + 1);
        let mut pairs = Vec::new();
        row_ptr.push(0);
        let reach = p as f64;
        for i in 0..n_bins {
            let x = i as f64;
            for (j, &centre) in centres.iter().enumerate() {
                let dd = (x - centre).abs();
                if dd < reach {
                    let k0 = dd.floor();
                    let fr = dd - k0;
                    let k0 = k0 as usize;
                    // fr < 1 always holds for a finite dd; kept as in the Python rule.
                    let w_lo = if fr < 1.0 { 1.0 - fr } else { 0.0 };
                    let w_hi = if fr > 0.0 && k0 + 1 < p { fr } else { 0.0 };
                    if w_lo != 0.0 || w_hi != 0.0 {
                        pairs.push(Pair {
                            actuator: j,
                            k_lo: k0,
                            w_lo,
                            w_hi,
                        });
                    }
                }
            }
            row_ptr.push(pairs.len());
        }
        Ok(Basis {
            n_bins,
            n_actuators: centres.len(),
            p,
            centres: centres.to_vec(),
            row_ptr,
            pairs,
        })
    }

    pub fn n_bins(&self) -> usize {
        self.n_bins
    }
    pub fn n_actuators(&self) -> usize {
        self.n_actuators
    }
    pub fn p(&self) -> usize {
        self.p
    }
    pub fn centres(&self) -> &[f64] {
        &self.centres
    }
    /// All pairs, bin by bin; `row_range(i)` indexes those of bin `i`.
    pub fn pairs(&self) -> &[Pair] {
        &self.pairs
    }
    pub fn row_range(&self, bin: usize) -> std::ops::Range<usize> {
        self.row_ptr[bin]..self.row_ptr[bin + 1]
    }
    /// Number of (bin, actuator) pairs within reach (the non-zeros of `G(c)` for a generic `c`).
    pub fn n_pairs(&self) -> usize {
        self.pairs.len()
    }

    pub(crate) fn check_knots(&self, c: &[f64]) -> Result<()> {
        check_len("c", c.len(), self.p)?;
        check_finite("c", c, 1)
    }

    /// `G(c)_ij` of every pair, in the order of `pairs()`.
    pub fn pair_values(&self, c: &[f64]) -> Result<Vec<f64>> {
        self.check_knots(c)?;
        Ok(self.pairs.iter().map(|pr| pr.value(c)).collect())
    }

    /// Dense `G(c)`, row-major (n_bins, n_actuators).
    pub fn dense(&self, c: &[f64]) -> Result<Vec<f64>> {
        let g = self.pair_values(c)?;
        let n = self.n_actuators;
        let mut out = vec![0.0; self.n_bins * n];
        for i in 0..self.n_bins {
            for q in self.row_range(i) {
                out[i * n + self.pairs[q].actuator] += g[q];
            }
        }
        Ok(out)
    }

    /// Row `t` of the result is `G(c) x(t)`; `x` is row-major (t_len, n_actuators), the result (t_len, n_bins).
    pub fn apply(&self, c: &[f64], x: &[f64], t_len: usize) -> Result<Vec<f64>> {
        let g = self.pair_values(c)?;
        check_shape("x", x.len(), t_len, self.n_actuators)?;
        let (m, n) = (self.n_bins, self.n_actuators);
        let mut out = vec![0.0; t_len * m];
        if let Some(columns) = self.columns(&g) {
            // Column by column, actuators ascending: each bin sums its pairs in the order of the rows below (the
            // same bits), but the inner loop runs over contiguous bins and vectorises instead of gathering.
            for (xt, ot) in x.chunks_exact(n.max(1)).zip(out.chunks_exact_mut(m)) {
                for (&xj, (lo, vals)) in xt.iter().zip(&columns) {
                    for (o, &gv) in ot[*lo..*lo + vals.len()].iter_mut().zip(vals) {
                        *o += gv * xj;
                    }
                }
            }
            return Ok(out);
        }
        self.apply_rows(&g, x, &mut out);
        Ok(out)
    }

    /// [`Basis::apply`] bin by bin, gathering each bin's actuators.
    fn apply_rows(&self, g: &[f64], x: &[f64], out: &mut [f64]) {
        let (m, n) = (self.n_bins, self.n_actuators);
        for (xt, ot) in x.chunks_exact(n.max(1)).zip(out.chunks_exact_mut(m)) {
            for (i, oi) in ot.iter_mut().enumerate() {
                let mut s = 0.0;
                for q in self.row_range(i) {
                    s += g[q] * xt[self.pairs[q].actuator];
                }
                *oi = s;
            }
        }
    }

    /// `G(c)` by columns, `(first bin, values)` per actuator, when every actuator's pairs cover a contiguous run
    /// of bins (always for the linear interpolation of one mapping); None otherwise.
    fn columns(&self, g: &[f64]) -> Option<Vec<(usize, Vec<f64>)>> {
        let n = self.n_actuators;
        let (mut lo, mut hi) = (vec![usize::MAX; n], vec![0usize; n]);
        let mut count = vec![0usize; n];
        for i in 0..self.n_bins {
            for q in self.row_range(i) {
                let j = self.pairs[q].actuator;
                lo[j] = lo[j].min(i);
                hi[j] = hi[j].max(i + 1);
                count[j] += 1;
            }
        }
        let mut cols: Vec<(usize, Vec<f64>)> = (0..n)
            .map(|j| {
                if count[j] == 0 {
                    (0, Vec::new())
                } else {
                    (lo[j], vec![0.0; hi[j] - lo[j]])
                }
            })
            .collect();
        for j in 0..n {
            if count[j] != 0 && count[j] != hi[j] - lo[j] {
                return None;
            }
        }
        for i in 0..self.n_bins {
            for q in self.row_range(i) {
                let j = self.pairs[q].actuator;
                cols[j].1[i - lo[j]] = g[q];
            }
        }
        Some(cols)
    }

    /// Row `t` of the result is `G(c)^T y(t)`; `y` is row-major (t_len, n_bins), the result (t_len, n_actuators).
    pub fn apply_transpose(&self, c: &[f64], y: &[f64], t_len: usize) -> Result<Vec<f64>> {
        let g = self.pair_values(c)?;
        check_shape("y", y.len(), t_len, self.n_bins)?;
        let (m, n) = (self.n_bins, self.n_actuators);
        let mut out = vec![0.0; t_len * n];
        if n == 0 {
            return Ok(out);
        }
        for (yt, ot) in y.chunks_exact(m).zip(out.chunks_exact_mut(n)) {
            for (i, &yi) in yt.iter().enumerate() {
                for q in self.row_range(i) {
                    ot[self.pairs[q].actuator] += g[q] * yi;
                }
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The interpolation rule written out the slow way (a dense E of shape (p, m, n)).
    pub(crate) fn dense_basis(m: usize, centres: &[f64], p: usize) -> Vec<Vec<Vec<f64>>> {
        let n = centres.len();
        let mut e = vec![vec![vec![0.0; n]; m]; p];
        for (j, &cj) in centres.iter().enumerate() {
            for (i, _) in (0..m).enumerate() {
                let d = (i as f64 - cj).abs();
                if d < p as f64 {
                    let k = d.floor() as usize;
                    let fr = d - d.floor();
                    if fr < 1.0 {
                        e[k][i][j] += 1.0 - fr;
                    }
                    if fr > 0.0 && k + 1 < p {
                        e[k + 1][i][j] += fr;
                    }
                }
            }
        }
        e
    }

    #[test]
    fn dense_matches_rule_with_fractional_centres() {
        let centres = [0.3, 2.5, 4.75, 7.0, 9.99];
        let (m, p) = (12, 4);
        let c = [1.0, 0.7, -0.2, 0.05];
        let b = Basis::new(m, &centres, p).unwrap(); // ok: test
        let g = b.dense(&c).unwrap(); // ok: test
        let e = dense_basis(m, &centres, p);
        for i in 0..m {
            for j in 0..centres.len() {
                let want: f64 = (0..p).map(|k| c[k] * e[k][i][j]).sum();
                assert!((g[i * centres.len() + j] - want).abs() < 1e-15, "({i},{j})");
            }
        }
    }

    #[test]
    fn integer_distances_give_the_zero_one_basis() {
        let b = Basis::new(9, &[4.0], 3).unwrap(); // ok: test
        let g = b.dense(&[10.0, 20.0, 30.0]).unwrap(); // ok: test
        assert_eq!(g, vec![0.0, 0.0, 30.0, 20.0, 10.0, 20.0, 30.0, 0.0, 0.0]);
    }

    #[test]
    fn apply_by_columns_gives_the_bits_of_apply_by_rows() {
        // A non-uniform, non-integer mapping, more bins than reach, and knots of mixed signs.
        let centres = [1.3, 4.9, 5.2, 9.75, 14.0, 20.5];
        let b = Basis::new(24, &centres, 5).unwrap(); // ok: test
        let c = [1.0, -0.35, 0.6, 0.125, -1e-3];
        let x: Vec<f64> = (0..3 * centres.len())
            .map(|k| ((k * 7919) % 113) as f64 / 17.0 - 3.0)
            .collect();
        let by_columns = b.apply(&c, &x, 3).unwrap(); // ok: test
        let mut by_rows = vec![0.0; 3 * 24];
        b.apply_rows(&b.pair_values(&c).unwrap(), &x, &mut by_rows); // ok: test
        assert!(b.columns(&b.pair_values(&c).unwrap()).is_some()); // ok: test
        assert_eq!(
            by_columns.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            by_rows.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn apply_and_transpose_match_dense() {
        let centres = [0.5, 3.2, 5.9];
        let b = Basis::new(8, &centres, 3).unwrap(); // ok: test
        let c = [0.9, -0.4, 0.3];
        let g = b.dense(&c).unwrap(); // ok: test
        let x = [1.0, 2.0, -1.0, 0.5, 0.0, 3.0];
        let y = b.apply(&c, &x, 2).unwrap(); // ok: test
        for t in 0..2 {
            for i in 0..8 {
                let want: f64 = (0..3).map(|j| g[i * 3 + j] * x[t * 3 + j]).sum();
                assert!((y[t * 8 + i] - want).abs() < 1e-14);
            }
        }
        let yt: Vec<f64> = (0..16).map(|v| (v as f64).sin()).collect();
        let xt = b.apply_transpose(&c, &yt, 2).unwrap(); // ok: test
        for t in 0..2 {
            for j in 0..3 {
                let want: f64 = (0..8).map(|i| g[i * 3 + j] * yt[t * 8 + i]).sum();
                assert!((xt[t * 3 + j] - want).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn errors() {
        assert!(matches!(
            Basis::new(0, &[1.0], 3),
            Err(CoreError::InvalidArgument { name: "n_bins", .. })
        ));
        assert!(matches!(
            Basis::new(4, &[1.0], 0),
            Err(CoreError::InvalidArgument { name: "p", .. })
        ));
        assert!(matches!(
            Basis::new(4, &[f64::NAN], 2),
            Err(CoreError::NotFinite {
                name: "centres",
                ..
            })
        ));
        let b = Basis::new(4, &[1.0], 2).unwrap(); // ok: test
        assert!(matches!(
            b.dense(&[1.0]),
            Err(CoreError::Dimension { name: "c", .. })
        ));
        assert!(matches!(
            b.apply(&[1.0, 0.0], &[1.0, 2.0], 1),
            Err(CoreError::Dimension { name: "x", .. })
        ));
    }
}
