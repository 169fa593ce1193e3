//! The constrained CD-MPC's banded QP path: `minimise x^T P x / 2 + q^T x  subject to  lo <= A x <= hi`, with
//! `P` symmetric positive definite and banded (in the variable order the caller chose), `A` sparse, both fixed;
//! `q`, `lo`, `hi` new every solve (one MPC step each). The method, its certificate and its measurements are in
//! `docs/mpc.md`; the Python front is `cdmpm.qp.BandedQP`, and clarabel (`cdmpm.qp.ClarabelQP`) is the oracle
//! the tests compare against.
//!
//! Three stages, each ending in the same KKT check:
//! 1. Mehrotra's predictor-corrector interior point on the rows stacked one-sided, one banded factorisation of
//!    `P + A^T diag(w) A` per iteration; rows spanning more than the band ("dense" rows: the MPC's average
//!    limits) enter by a Woodbury correction. It stops at `mu <= ipm_tol`, where the active set is evident.
//! 2. The polish: the guessed active rows held at their bounds, by the method of multipliers with one
//!    factorisation of `P + rho A_W^T A_W` (copes with dependent rows); a guarded block exchange.
//! 3. The fallback ([`crate::augmented`]): the augmented Lagrangian by semismooth Newton steps.
//!
//! A result is `certified` only when `(x, y)` satisfies, with the exact `P`: every row within `feas_tol`,
//! stationarity `||P x + q + A^T y||_inf <= 1e-9 (1 + ||q||_inf)`, multipliers of the sign of their side
//! (`y > 0` only at an upper bound) and complementarity to `feas_tol`.

// Loops over several arrays by one row/entry counter, on purpose (as in `kernels`).
#![allow(clippy::needless_range_loop)]

use crate::augmented;
use crate::banded::BandMatrix;
use crate::error::{check_finite, check_len, CoreError, Result};
use crate::kernels::dot;
use crate::sparse::CsrMatrix;
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

/// Stationarity a certificate accepts, relative to `1 + ||q||_inf`: the polish solves with a matrix of condition
/// up to ~1e8 (the penalty), so its rounding sits near 1e-10; 1e-9 bounds the move error by ~1e-8.
pub const STAT_TOL: f64 = 1e-9;

/// Tolerances and budgets of one solve (the Python front's attributes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QpSettings {
    /// Largest bound violation (and complementarity gap) of a certified solution, in units of `A x`.
    pub feas_tol: f64,
    /// Where the interior point hands over to the polish (`mu` and relative residuals).
    pub ipm_tol: f64,
    pub max_ipm: usize,
    pub max_polish: usize,
    pub max_newton: usize,
    /// The interior point leaves out dense rows whose weight `w ||a||^2` is below this fraction of the mean
    /// diagonal of `P` (inactive average rows; 98 % of the reproduction's factorisations skip the Woodbury term).
    pub ipm_drop: f64,
}

impl Default for QpSettings {
    fn default() -> Self {
        QpSettings {
            feas_tol: 1e-9,
            ipm_tol: 1e-8,
            max_ipm: 50,
            max_polish: 5,
            max_newton: 60,
            ipm_drop: 1e-3,
        }
    }
}

/// What a solve found (in the caller's variable order).
#[derive(Debug, Clone, PartialEq)]
pub struct QpSolution {
    pub x: Vec<f64>,
    /// Multipliers of the rows (positive at an upper bound, negative at a lower bound, zero off the bounds).
    pub y: Vec<f64>,
    pub certified: bool,
    pub ipm_iterations: usize,
    pub polish_factorisations: usize,
    pub newton_steps: usize,
    pub max_violation: f64,
    pub stationarity: f64,
    pub complementarity: f64,
}

/// The fixed part of the QP and everything derived from it once: the band of `P` (full, and the narrower one
/// the interior point's Newton matrices use), where each local row's outer product lands in the band, the dense
/// rows, and the penalty of the polish.
#[derive(Debug, Clone)]
pub struct BandedQp {
    n: usize,
    a: CsrMatrix,
    at: CsrMatrix,
    /// `P` in its full band (residuals, certificates, the polish).
    p_full: BandMatrix,
    /// `P` without the entries below `ipm_band_tol` of their diagonal's geometric mean, where that narrows the
    /// band (the interior point's Newton matrices only: it needs its directions to a small relative error).
    p_ipm: BandMatrix,
    /// Outer products `a_i a_i^T` of the local rows: row, value, slot in the full and in the narrow band.
    ent_row: Vec<usize>,
    ent_val: Vec<f64>,
    ent_slot_full: Vec<usize>,
    ent_slot_ipm: Vec<usize>,
    dense_rows: Vec<usize>,
    /// The dense rows, row-major `(dense_rows.len(), n)`, and their squared norms.
    dense: Vec<f64>,
    dense_sq: Vec<f64>,
    diag_mean: f64,
    rho: f64,
    wcap: f64,
}

/// A factorisation of `P + A^T diag(w) A`: the banded part and the Woodbury term of the dense rows kept.
struct Factor {
    l: BandMatrix,
    inv_diag: Vec<f64>,
    /// Columns of `U = A_d^T diag(sqrt w_d)` (one per kept dense row), `B^-1 U`, and the inverse of
    /// `I + U^T B^-1 U` (row-major).
    u: Vec<Vec<f64>>,
    biu: Vec<Vec<f64>>,
    cap: Vec<f64>,
}

impl Factor {
    fn new() -> Self {
        Factor {
            l: BandMatrix::zeros(0, 0),
            inv_diag: Vec::new(),
            u: Vec::new(),
            biu: Vec::new(),
            cap: Vec::new(),
        }
    }

    /// `(P + A^T diag(w) A)^-1 r` in place.
    fn apply(&self, x: &mut [f64]) {
        self.l.cholesky_solve_in_place(&self.inv_diag, x);
        let p = self.u.len();
        if p == 0 {
            return;
        }
        let t: Vec<f64> = self.u.iter().map(|u| dot(u, x)).collect();
        let c: Vec<f64> = self.cap.chunks_exact(p).map(|row| dot(row, &t)).collect();
        for (b, &c) in self.biu.iter().zip(&c) {
            for (xi, &bi) in x.iter_mut().zip(b) {
                *xi -= bi * c;
            }
        }
    }
}

fn invalid(name: &'static str, value: String, reason: &str) -> CoreError {
    CoreError::InvalidArgument {
        name,
        value,
        reason: reason.into(),
    }
}

impl BandedQp {
    /// From `P` (CSR, `n x n`, symmetric: the lower triangle is read) and the rows `A` (CSR, `r x n`), both in
    /// the banded variable order.
    ///
    /// `ipm_band_tol`: entries of `P` below this fraction of the geometric mean of their diagonal entries are left
    /// out of the interior point's Newton matrices where that narrows the band (docs/mpc.md: 3e-4 narrows it from
    /// 79 to 52 at paper size for 2 % more iterations); 0 keeps the full band.
    pub fn new(p: &CsrMatrix, a: &CsrMatrix, ipm_band_tol: f64) -> Result<Self> {
        let n = p.n_rows();
        if p.n_cols() != n {
            return Err(CoreError::Dimension {
                name: "P",
                expected: format!("({n}, {n})"),
                got: format!("({n}, {})", p.n_cols()),
            });
        }
        if a.n_cols() != n {
            return Err(CoreError::Dimension {
                name: "A",
                expected: format!("({}, {n})", a.n_rows()),
                got: format!("({}, {})", a.n_rows(), a.n_cols()),
            });
        }
        if !(ipm_band_tol >= 0.0 && ipm_band_tol.is_finite()) {
            return Err(invalid(
                "ipm_band_tol",
                ipm_band_tol.to_string(),
                "must be finite and >= 0",
            ));
        }
        let r = a.n_rows();
        // The lower triangle of P, its diagonal and its bandwidth.
        let mut lower: Vec<(usize, usize, f64)> = Vec::new();
        let mut diag = vec![0.0; n];
        for i in 0..n {
            let (cols, vals) = p.row(i);
            for (&j, &v) in cols.iter().zip(vals) {
                if j <= i && v != 0.0 {
                    lower.push((i, j, v));
                    if j == i {
                        diag[i] += v;
                    }
                }
            }
        }
        if let Some(i) = diag.iter().position(|&d| d.is_nan() || d <= 0.0) {
            return Err(invalid(
                "P",
                format!("diagonal entry {i} = {}", diag[i]),
                "must be positive (P is positive definite)",
            ));
        }
        let bw = lower.iter().map(|&(i, j, _)| i - j).max().unwrap_or(0);
        // Rows whose variables lie further apart than the band are dense (Woodbury); the others are local.
        let mut dense_rows = Vec::new();
        let mut local = Vec::new();
        for i in 0..r {
            let (cols, _) = a.row(i);
            let lo = cols.iter().copied().min().unwrap_or(0);
            let hi = cols.iter().copied().max().unwrap_or(0);
            if hi - lo > bw {
                dense_rows.push(i);
            } else {
                local.push(i);
            }
        }
        let mut dense = vec![0.0; dense_rows.len() * n];
        for (k, &i) in dense_rows.iter().enumerate() {
            let (cols, vals) = a.row(i);
            for (&j, &v) in cols.iter().zip(vals) {
                dense[k * n + j] += v;
            }
        }
        let dense_sq: Vec<f64> = dense.chunks(n.max(1)).map(|d| dot(d, d)).collect();
        let mut ent_row = Vec::new();
        let mut ent_val = Vec::new();
        let mut ent_ij = Vec::new();
        for &i in &local {
            let (cols, vals) = a.row(i);
            for (ka, (&ca, &va)) in cols.iter().zip(vals).enumerate() {
                for (&cb, &vb) in cols[..=ka].iter().zip(&vals[..=ka]) {
                    // Each unordered pair once, at (max, min); a diagonal pair once.
                    let (hi, lo) = if ca >= cb { (ca, cb) } else { (cb, ca) };
                    let v = va * vb;
                    ent_row.push(i);
                    ent_val.push(v);
                    ent_ij.push((hi, lo));
                }
            }
        }
        let span = lower
            .iter()
            .filter(|&&(i, j, v)| v.abs() > ipm_band_tol * (diag[i] * diag[j]).sqrt())
            .map(|&(i, j, _)| i - j)
            .max()
            .unwrap_or(0);
        let local_span = ent_ij.iter().map(|&(i, j)| i - j).max().unwrap_or(0);
        let bi = span.max(local_span).min(bw);
        let mut p_full = BandMatrix::zeros(n, bw);
        let mut p_ipm = BandMatrix::zeros(n, bi);
        for &(i, j, v) in &lower {
            let s = p_full.slot(i, j);
            p_full.data_mut()[s] += v;
            if i - j <= bi {
                let s = p_ipm.slot(i, j);
                p_ipm.data_mut()[s] += v;
            }
        }
        let ent_slot_full = ent_ij.iter().map(|&(i, j)| p_full.slot(i, j)).collect();
        let ent_slot_ipm = ent_ij.iter().map(|&(i, j)| p_ipm.slot(i, j)).collect();
        let diag_mean = diag.iter().sum::<f64>() / n.max(1) as f64;
        let row_sq = if r > 0 {
            (0..r)
                .map(|i| {
                    let (_, v) = a.row(i);
                    dot(v, v)
                })
                .sum::<f64>()
                / r as f64
        } else {
            1.0
        };
        let scale = diag_mean / row_sq.max(1e-300);
        Ok(BandedQp {
            n,
            at: transpose(a)?,
            a: a.clone(),
            p_full,
            p_ipm,
            ent_row,
            ent_val,
            ent_slot_full,
            ent_slot_ipm,
            dense_rows,
            dense,
            dense_sq,
            diag_mean,
            // The polish's penalty: large against P, so its multiplier iteration contracts by ~1e-6 a step.
            rho: 1e6 * scale,
            // Interior-point weights of rows at their bounds grow like 1/mu; the cap only guards the factor.
            wcap: 1e14 * scale,
        })
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn n_rows(&self) -> usize {
        self.a.n_rows()
    }

    pub fn bandwidth(&self) -> usize {
        self.p_full.bandwidth()
    }

    pub fn ipm_bandwidth(&self) -> usize {
        self.p_ipm.bandwidth()
    }

    pub fn dense_rows(&self) -> &[usize] {
        &self.dense_rows
    }

    pub fn rho(&self) -> f64 {
        self.rho
    }

    /// `P x`.
    pub(crate) fn p_mul(&self, x: &[f64], out: &mut [f64]) {
        self.p_full.matvec(x, out);
    }

    pub(crate) fn a_mul(&self, x: &[f64], out: &mut [f64]) {
        self.a.matvec_into(x, out);
    }

    pub(crate) fn at_mul(&self, y: &[f64], out: &mut [f64]) {
        self.at.matvec_into(y, out);
    }

    /// Checks the vectors of a solve: `q` (n), `lo`, `hi` (rows) with `lo < hi`, finite `q`.
    fn check(&self, q: &[f64], lo: &[f64], hi: &[f64]) -> Result<()> {
        check_len("q", q.len(), self.n)?;
        check_len("lo", lo.len(), self.n_rows())?;
        check_len("hi", hi.len(), self.n_rows())?;
        check_finite("q", q, 1)?;
        if let Some(i) =
            (0..lo.len()).find(|&i| lo[i].partial_cmp(&hi[i]) != Some(std::cmp::Ordering::Less))
        {
            return Err(invalid(
                "lo",
                format!("lo[{i}] = {}, hi[{i}] = {}", lo[i], hi[i]),
                "every row needs lo < hi",
            ));
        }
        Ok(())
    }

    /// Factor `P + A^T diag(weight) A` into `f` (the narrow band with `ipm`); dense rows whose term
    /// `weight ||a||^2` is at most `drop` times the mean diagonal of `P` are left out.
    fn factor(&self, weight: &[f64], drop: f64, ipm: bool, f: &mut Factor) -> Result<()> {
        let (base, slots) = if ipm {
            (&self.p_ipm, &self.ent_slot_ipm)
        } else {
            (&self.p_full, &self.ent_slot_full)
        };
        if f.l.n() != base.n() || f.l.bandwidth() != base.bandwidth() {
            f.l = base.clone();
        } else {
            f.l.data_mut().copy_from_slice(base.data());
        }
        let data = f.l.data_mut();
        for ((&s, &v), &row) in slots.iter().zip(&self.ent_val).zip(&self.ent_row) {
            data[s] += v * weight[row];
        }
        f.l.cholesky_in_place(&mut f.inv_diag)?;
        f.u.clear();
        f.biu.clear();
        let n = self.n;
        for (k, &row) in self.dense_rows.iter().enumerate() {
            let w = weight[row];
            if w * self.dense_sq[k] > drop * self.diag_mean {
                let sw = w.sqrt();
                let u: Vec<f64> = self.dense[k * n..(k + 1) * n]
                    .iter()
                    .map(|&v| v * sw)
                    .collect();
                let mut b = u.clone();
                f.l.cholesky_solve_in_place(&f.inv_diag, &mut b);
                f.u.push(u);
                f.biu.push(b);
            }
        }
        let p = f.u.len();
        f.cap.clear();
        if p > 0 {
            // (I + U^T B^-1 U)^-1, p x p with p <= the dense rows (the control horizon for the CD-MPC).
            let m = Mat::from_fn(p, p, |i, j| {
                dot(&f.u[i], &f.biu[j]) + if i == j { 1.0 } else { 0.0 }
            });
            let llt = m.llt(Side::Lower).map_err(|_| CoreError::Singular {
                name: "Woodbury capacitance matrix",
                reason: "not positive definite".into(),
            })?;
            let inv = llt.solve(Mat::<f64>::identity(p, p));
            f.cap.extend((0..p * p).map(|k| inv[(k / p, k % p)]));
        }
        Ok(())
    }

    /// `(max violation, relative stationarity, complementarity gap)` of `(x, y)`, `ax = A x`.
    pub(crate) fn kkt(
        &self,
        x: &[f64],
        y: &[f64],
        q: &[f64],
        ax: &[f64],
        lo: &[f64],
        hi: &[f64],
    ) -> (f64, f64, f64) {
        let mut viol = f64::NEG_INFINITY;
        let mut comp: f64 = 0.0;
        for i in 0..ax.len() {
            viol = viol.max((ax[i] - hi[i]).max(lo[i] - ax[i]));
            if y[i] > 0.0 {
                comp = comp.max((hi[i] - ax[i]).abs());
            } else if y[i] < 0.0 {
                comp = comp.max((ax[i] - lo[i]).abs());
            }
        }
        let gscale = 1.0 + max_abs(q);
        let mut px = vec![0.0; self.n];
        let mut aty = vec![0.0; self.n];
        self.p_mul(x, &mut px);
        self.at_mul(y, &mut aty);
        let stat = (0..self.n)
            .map(|k| (px[k] + q[k] + aty[k]).abs())
            .fold(0.0, f64::max)
            / gscale;
        (viol, stat, comp)
    }

    #[allow(clippy::too_many_arguments)]
    pub(crate) fn certified(
        &self,
        x: &[f64],
        y: &[f64],
        q: &[f64],
        ax: &[f64],
        lo: &[f64],
        hi: &[f64],
        feas_tol: f64,
    ) -> bool {
        let (viol, stat, comp) = self.kkt(x, y, q, ax, lo, hi);
        passes((viol, stat, comp), feas_tol)
    }

    /// Minimise `x^T P x / 2 + q^T x` subject to `lo <= A x <= hi` (infinite bounds allowed, `lo < hi`).
    ///
    /// `warm`: `(x, y)` of a similar QP (the previous MPC step): the interior point starts there with slacks and
    /// multipliers pushed 0.1 into the interior (12 instead of 13.5 iterations on issue 11's reproduction).
    pub fn solve(
        &self,
        q: &[f64],
        lo: &[f64],
        hi: &[f64],
        warm: Option<(&[f64], &[f64])>,
        set: &QpSettings,
    ) -> Result<QpSolution> {
        self.check(q, lo, hi)?;
        if let Some((wx, wy)) = warm {
            check_len("warm x", wx.len(), self.n)?;
            check_len("warm y", wy.len(), self.n_rows())?;
            check_finite("warm x", wx, 1)?;
            check_finite("warm y", wy, 1)?;
        }
        let mut f = Factor::new();
        let mut st = self.ipm_start(q, lo, hi, warm);
        let n_ipm = self.ipm_iterate(&mut st, q, set, &mut f);
        let (x0, y0, side) = st.guess();
        let polished = self.polish(q, lo, hi, x0.clone(), y0.clone(), side, set, &mut f);
        let n_polish = polished.factorisations;
        let (mut x, mut y, mut certified) = (polished.x, polished.y, polished.certified);
        let mut n_newton = 0;
        if !certified {
            // The globally convergent augmented Lagrangian finishes the job. The polish's feasible point of least
            // stationarity is usually the optimum with multipliers of the wrong sign on dependent rows (a
            // degenerate vertex): from there it takes 1-5 Newton steps where it takes 7-28 from the interior
            // point (issue 11's reproduction, docs/mpc.md). So a short attempt there, then the interior point
            // (not the polish's last set, which may be far off) with the rest of the budget.
            if let Some((bx, by)) = polished.best_feasible {
                let budget = BEST_START_NEWTON.min(set.max_newton);
                let al = augmented::minimise(self, q, lo, hi, bx, by, budget, set.feas_tol);
                n_newton = al.newton_steps;
                (x, y, certified) = (al.x, al.y, al.certified);
            }
            if !certified {
                let budget = set.max_newton - n_newton;
                let al = augmented::minimise(self, q, lo, hi, x0, y0, budget, set.feas_tol);
                n_newton += al.newton_steps;
                (x, y, certified) = (al.x, al.y, al.certified);
            }
        }
        let mut ax = vec![0.0; self.n_rows()];
        self.a_mul(&x, &mut ax);
        let (max_violation, stationarity, complementarity) = self.kkt(&x, &y, q, &ax, lo, hi);
        Ok(QpSolution {
            x,
            y,
            certified,
            ipm_iterations: n_ipm,
            polish_factorisations: n_polish,
            newton_steps: n_newton,
            max_violation,
            stationarity,
            complementarity,
        })
    }

    /// Stage 3 alone from `(x, y)` (tests; [`BandedQp::solve`] runs it when the polish gives no certificate).
    pub fn augmented_lagrangian(
        &self,
        q: &[f64],
        lo: &[f64],
        hi: &[f64],
        x: &[f64],
        y: &[f64],
        set: &QpSettings,
    ) -> Result<augmented::Minimised> {
        self.check(q, lo, hi)?;
        check_len("x", x.len(), self.n)?;
        check_len("y", y.len(), self.n_rows())?;
        Ok(augmented::minimise(
            self,
            q,
            lo,
            hi,
            x.to_vec(),
            y.to_vec(),
            set.max_newton,
            set.feas_tol,
        ))
    }

    /// Factor `P + rho A_out^T A_out` (`out`: the rows outside their box) and solve with `rhs` in place; for
    /// the fallback's Newton steps.
    pub(crate) fn penalty_solve(&self, out: &[bool], rhs: &mut [f64]) -> Result<()> {
        let weight: Vec<f64> = out
            .iter()
            .map(|&o| if o { self.rho } else { 0.0 })
            .collect();
        let mut f = Factor::new();
        self.factor(&weight, 0.0, false, &mut f)?;
        f.apply(rhs);
        Ok(())
    }

    // -- stage 1: interior point ----------------------------------------------------------------------------

    fn ipm_start(&self, q: &[f64], lo: &[f64], hi: &[f64], warm: Option<(&[f64], &[f64])>) -> Ipm {
        let (n, r) = (self.n, self.n_rows());
        let fin: Vec<bool> = hi.iter().chain(lo).map(|v| v.is_finite()).collect();
        let d: Vec<f64> = (0..2 * r)
            .map(|k| match (fin[k], k < r) {
                (false, _) => 0.0,
                (true, true) => hi[k],
                (true, false) => -lo[k - r],
            })
            .collect();
        let (x, ax, s, z) = match warm {
            None => (
                vec![0.0; n],
                vec![0.0; r],
                (0..2 * r)
                    .map(|k| if fin[k] { d[k].max(1.0) } else { 1.0 })
                    .collect(),
                (0..2 * r).map(|k| if fin[k] { 1.0 } else { 0.0 }).collect(),
            ),
            Some((wx, wy)) => {
                let mut ax = vec![0.0; r];
                self.a_mul(wx, &mut ax);
                let s = (0..2 * r)
                    .map(|k| {
                        let cx = if k < r { ax[k] } else { -ax[k - r] };
                        if fin[k] {
                            (d[k] - cx).max(0.1)
                        } else {
                            1.0
                        }
                    })
                    .collect();
                let z = (0..2 * r)
                    .map(|k| {
                        let yk = if k < r { wy[k] } else { -wy[k - r] };
                        if fin[k] {
                            yk.max(0.0) + 0.1
                        } else {
                            0.0
                        }
                    })
                    .collect();
                (wx.to_vec(), ax, s, z)
            }
        };
        let m = fin.iter().filter(|&&f| f).count().max(1) as f64;
        Ipm {
            x,
            ax,
            s,
            z,
            bscale: 1.0 + max_abs(&d),
            gscale: 1.0 + max_abs(q),
            d,
            fin,
            m,
        }
    }

    /// Mehrotra predictor-corrector iterations on `st` until `mu` and the residuals are below `ipm_tol`
    /// (relative); returns the iterations taken.
    ///
    /// The two sides of every row are one-sided rows `C x <= d`, `C = [A; -A]`, `d = [hi; -lo]`, with slacks
    /// `s` and multipliers `z`; a side with an infinite bound keeps `s = 1, z = 0`. Each iteration factors
    /// `P + A^T diag(z_hi / s_hi + z_lo / s_lo) A` once and solves with it twice.
    fn ipm_iterate(&self, st: &mut Ipm, q: &[f64], set: &QpSettings, f: &mut Factor) -> usize {
        let (n, r) = (self.n, self.n_rows());
        let k2 = 2 * r;
        let mut rd = vec![0.0; n];
        let mut rp = vec![0.0; k2];
        let mut tmp_n = vec![0.0; n];
        let mut tmp_r = vec![0.0; r];
        let mut weight = vec![0.0; r];
        let mut rc = vec![0.0; k2];
        let mut dir = Direction::new(n, r);
        let mut taken = 0;
        while taken < set.max_ipm {
            self.p_mul(&st.x, &mut rd);
            for i in 0..r {
                tmp_r[i] = st.z[i] - st.z[r + i];
            }
            self.at_mul(&tmp_r, &mut tmp_n);
            for k in 0..n {
                rd[k] += q[k] + tmp_n[k];
            }
            for k in 0..k2 {
                let cx = if k < r { st.ax[k] } else { -st.ax[k - r] };
                rp[k] = if st.fin[k] {
                    cx + st.s[k] - st.d[k]
                } else {
                    0.0
                };
            }
            let mu = dot(&st.s, &st.z) / st.m;
            if mu <= set.ipm_tol
                && max_abs(&rd) <= set.ipm_tol * st.gscale
                && max_abs(&rp) <= set.ipm_tol * st.bscale
            {
                break;
            }
            for i in 0..r {
                weight[i] = (st.z[i] / st.s[i] + st.z[r + i] / st.s[r + i]).min(self.wcap);
            }
            if self.factor(&weight, set.ipm_drop, true, f).is_err() {
                break;
            }
            taken += 1;
            // Predictor: the complementarity target s z.
            for k in 0..k2 {
                rc[k] = st.s[k] * st.z[k];
            }
            self.direction(f, st, &rd, &rp, &rc, &mut dir);
            let alpha = st.max_step(&dir);
            let mut mu_aff = 0.0;
            for k in 0..k2 {
                mu_aff += (st.s[k] + alpha * dir.ds[k]) * (st.z[k] + alpha * dir.dz[k]);
            }
            mu_aff /= st.m;
            let sigma = (mu_aff / mu).powi(3);
            // Corrector: s z + ds dz - sigma mu.
            for k in 0..k2 {
                rc[k] = st.s[k] * st.z[k] + dir.ds[k] * dir.dz[k] - sigma * mu;
            }
            self.direction(f, st, &rd, &rp, &rc, &mut dir);
            let alpha = (0.995 * st.max_step(&dir)).min(1.0);
            for k in 0..n {
                st.x[k] += alpha * dir.dx[k];
            }
            for i in 0..r {
                st.ax[i] += alpha * dir.adx[i];
            }
            for k in 0..k2 {
                st.s[k] += alpha * dir.ds[k];
                st.z[k] += alpha * dir.dz[k];
            }
        }
        taken
    }

    /// The Newton direction for the complementarity target `rc` into `dir`.
    fn direction(
        &self,
        f: &Factor,
        st: &Ipm,
        rd: &[f64],
        rp: &[f64],
        rc: &[f64],
        dir: &mut Direction,
    ) {
        let r = self.n_rows();
        for i in 0..r {
            let t_hi = (st.z[i] * rp[i] - rc[i]) / st.s[i];
            let t_lo = (st.z[r + i] * rp[r + i] - rc[r + i]) / st.s[r + i];
            dir.t[i] = t_hi - t_lo;
        }
        self.at_mul(&dir.t, &mut dir.dx);
        for (dx, &g) in dir.dx.iter_mut().zip(rd) {
            *dx = -g - *dx;
        }
        f.apply(&mut dir.dx);
        self.a_mul(&dir.dx, &mut dir.adx);
        for k in 0..2 * r {
            if !st.fin[k] {
                dir.ds[k] = 0.0;
                dir.dz[k] = 0.0;
                continue;
            }
            let adx = if k < r { dir.adx[k] } else { -dir.adx[k - r] };
            let ds = -rp[k] - adx;
            dir.ds[k] = ds;
            dir.dz[k] = -(st.z[k] * ds + rc[k]) / st.s[k];
        }
    }

    // -- stage 2: the exact solve on the identified active set ------------------------------------------------

    /// Solve with the rows `side != 0` held at their bounds by the method of multipliers (one factorisation of
    /// `P + rho A_W^T A_W`, converging at `1 / (1 + rho mu)` a step even when `A_W` has dependent rows), and
    /// certify; up to `max_polish` sets by a block exchange kept only while it reduces the offending rows.
    #[allow(clippy::too_many_arguments)]
    fn polish(
        &self,
        q: &[f64],
        lo: &[f64],
        hi: &[f64],
        mut x: Vec<f64>,
        mut y: Vec<f64>,
        mut side: Vec<i8>,
        set: &QpSettings,
        f: &mut Factor,
    ) -> Polished {
        let (n, r) = (self.n, self.n_rows());
        let mut best_feasible = None;
        let mut best_stat = f64::INFINITY;
        for i in 0..r {
            y[i] = match side[i] {
                1 => y[i].max(0.0),
                -1 => y[i].min(0.0),
                _ => 0.0,
            };
        }
        let mut n_fac = 0;
        let mut worst = r + 1;
        let mut ax = vec![0.0; r];
        let mut rhs_r = vec![0.0; r];
        let mut weight = vec![0.0; r];
        let mut t = vec![0.0; r];
        for _ in 0..set.max_polish {
            for i in 0..r {
                (t[i], weight[i]) = match side[i] {
                    1 => (hi[i], self.rho),
                    -1 => (lo[i], self.rho),
                    _ => (0.0, 0.0),
                };
            }
            if self.factor(&weight, 0.0, false, f).is_err() {
                break;
            }
            n_fac += 1;
            let tscale = 1e-14 * (1.0 + max_abs(&t));
            for _ in 0..30 {
                for i in 0..r {
                    rhs_r[i] = y[i] - weight[i] * t[i];
                }
                self.at_mul(&rhs_r, &mut x);
                for k in 0..n {
                    x[k] = -q[k] - x[k];
                }
                f.apply(&mut x);
                self.a_mul(&x, &mut ax);
                let mut res: f64 = 0.0;
                for i in 0..r {
                    if side[i] != 0 {
                        let ri = ax[i] - t[i];
                        y[i] += weight[i] * ri;
                        res = res.max(ri.abs());
                    }
                }
                if res <= tscale {
                    break;
                }
            }
            // Multipliers of dependent rows may come out with a tiny wrong sign: clipped, the certificate
            // (stationarity with the clipped y) decides whether that was harmless.
            let wrong: Vec<bool> = (0..r).map(|i| f64::from(side[i]) * y[i] < 0.0).collect();
            let yc: Vec<f64> = (0..r).map(|i| if wrong[i] { 0.0 } else { y[i] }).collect();
            let (viol, stat, comp) = self.kkt(&x, &yc, q, &ax, lo, hi);
            if passes((viol, stat, comp), set.feas_tol) {
                return Polished {
                    x,
                    y: yc,
                    certified: true,
                    factorisations: n_fac,
                    best_feasible: None,
                };
            }
            if viol <= set.feas_tol && stat < best_stat {
                best_stat = stat;
                best_feasible = Some((x.clone(), yc.clone()));
            }
            let mut offending = 0;
            for i in 0..r {
                let over = ax[i] - hi[i] > set.feas_tol;
                let under = lo[i] - ax[i] > set.feas_tol;
                offending += usize::from(wrong[i]) + usize::from(over) + usize::from(under);
                if wrong[i] {
                    side[i] = 0;
                }
                if over {
                    side[i] = 1;
                }
                if under {
                    side[i] = -1;
                }
            }
            if offending >= worst {
                break;
            }
            worst = offending;
            for i in 0..r {
                y[i] = if side[i] == 0 { 0.0 } else { yc[i] };
            }
        }
        Polished {
            x,
            y,
            certified: false,
            factorisations: n_fac,
            best_feasible,
        }
    }
}

/// Newton steps the fallback spends from the polish's best feasible point before it starts from the interior
/// point's (see [`BandedQp::solve`]).
const BEST_START_NEWTON: usize = 10;

/// What the polish (stage 2) reached.
struct Polished {
    x: Vec<f64>,
    y: Vec<f64>,
    certified: bool,
    factorisations: usize,
    /// Of the sets tried, the feasible point (with its clipped multipliers) of least stationarity.
    best_feasible: Option<(Vec<f64>, Vec<f64>)>,
}

/// The interior point's iterate.
struct Ipm {
    x: Vec<f64>,
    /// `A x` (the one-sided rows are `[A x; -A x]`).
    ax: Vec<f64>,
    s: Vec<f64>,
    z: Vec<f64>,
    d: Vec<f64>,
    fin: Vec<bool>,
    m: f64,
    gscale: f64,
    bscale: f64,
}

impl Ipm {
    /// Largest `alpha <= 1` keeping the slacks and multipliers of the finite sides nonnegative.
    fn max_step(&self, dir: &Direction) -> f64 {
        let mut t = f64::NEG_INFINITY;
        for k in 0..self.s.len() {
            if self.fin[k] {
                t = t.max(-dir.ds[k] / self.s[k]).max(-dir.dz[k] / self.z[k]);
            }
        }
        if t <= 1.0 {
            1.0
        } else {
            1.0 / t
        }
    }

    /// `(x, y, side)`: `y = z_hi - z_lo`, `side` (+1 / -1 / 0 per row) the bound whose slack is below its
    /// multiplier (the active set's guess).
    fn guess(&self) -> (Vec<f64>, Vec<f64>, Vec<i8>) {
        let r = self.ax.len();
        let y = (0..r).map(|i| self.z[i] - self.z[r + i]).collect();
        let side = (0..r)
            .map(|i| {
                if self.s[r + i] < self.z[r + i] {
                    -1
                } else if self.s[i] < self.z[i] {
                    1
                } else {
                    0
                }
            })
            .collect();
        (self.x.clone(), y, side)
    }
}

/// Work arrays of one Newton direction.
struct Direction {
    t: Vec<f64>,
    dx: Vec<f64>,
    adx: Vec<f64>,
    ds: Vec<f64>,
    dz: Vec<f64>,
}

impl Direction {
    fn new(n: usize, r: usize) -> Self {
        Direction {
            t: vec![0.0; r],
            dx: vec![0.0; n],
            adx: vec![0.0; r],
            ds: vec![0.0; 2 * r],
            dz: vec![0.0; 2 * r],
        }
    }
}

/// The certificate on `kkt`'s `(max violation, relative stationarity, complementarity gap)`.
fn passes((viol, stat, comp): (f64, f64, f64), feas_tol: f64) -> bool {
    viol <= feas_tol && stat <= STAT_TOL && comp <= feas_tol
}

pub(crate) fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// `A^T` in CSR form (each row's entries in increasing column order, as SciPy's transpose).
fn transpose(a: &CsrMatrix) -> Result<CsrMatrix> {
    let (r, n) = (a.n_rows(), a.n_cols());
    let mut count = vec![0i64; n + 1];
    for i in 0..r {
        for &j in a.row(i).0 {
            count[j + 1] += 1;
        }
    }
    for j in 0..n {
        count[j + 1] += count[j];
    }
    let nnz = count[n] as usize;
    let mut next: Vec<usize> = count[..n].iter().map(|&c| c as usize).collect();
    let mut indices = vec![0i64; nnz];
    let mut data = vec![0.0; nnz];
    for i in 0..r {
        let (cols, vals) = a.row(i);
        for (&j, &v) in cols.iter().zip(vals) {
            indices[next[j]] = i as i64;
            data[next[j]] = v;
            next[j] += 1;
        }
    }
    // Consistent by construction; the checks run anyway, and an error would be returned, not a panic.
    CsrMatrix::new(n, r, &count, &indices, &data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn csr(rows: usize, cols: usize, entries: &[(usize, usize, f64)]) -> CsrMatrix {
        let mut indptr = vec![0i64; rows + 1];
        let (mut indices, mut data) = (Vec::new(), Vec::new());
        for r in 0..rows {
            for &(i, j, v) in entries.iter().filter(|e| e.0 == r) {
                debug_assert_eq!(i, r);
                indices.push(j as i64);
                data.push(v);
            }
            indptr[r + 1] = indices.len() as i64;
        }
        CsrMatrix::new(rows, cols, &indptr, &indices, &data).unwrap() // ok: test
    }

    /// `min ||x||^2 / 2 - sum_i i x_i` s.t. `x_i <= 2` (no lower bounds) and `sum x <= 3`: worked by hand,
    /// x = i - 2.75 below the cap, the last two at it. The sum row spans the whole (diagonal) band: Woodbury.
    #[test]
    fn a_small_qp_with_a_dense_row_has_its_known_optimum_certified() {
        let n = 6;
        let p = csr(n, n, &(0..n).map(|i| (i, i, 1.0)).collect::<Vec<_>>());
        let mut rows: Vec<(usize, usize, f64)> = (0..n).map(|i| (i, i, 1.0)).collect();
        rows.extend((0..n).map(|j| (n, j, 1.0)));
        let a = csr(n + 1, n, &rows);
        let qp = BandedQp::new(&p, &a, 1e-4).unwrap(); // ok: test
        assert_eq!(qp.bandwidth(), 0);
        assert_eq!(qp.dense_rows(), &[n]);
        let q: Vec<f64> = (1..=n).map(|i| -(i as f64)).collect();
        let lo = vec![f64::NEG_INFINITY; n + 1];
        let mut hi = vec![2.0; n + 1];
        hi[n] = 3.0;
        let out = qp
            .solve(&q, &lo, &hi, None, &QpSettings::default())
            .unwrap(); // ok: test
        assert!(out.certified, "{out:?}");
        let want = [-1.75, -0.75, 0.25, 1.25, 2.0, 2.0];
        for (x, w) in out.x.iter().zip(&want) {
            assert!((x - w).abs() < 1e-8, "{:?}", out.x);
        }
        // Multipliers: the sum row's is 2.75; the caps take the rest of the gradient; the free rows none.
        assert!((out.y[n] - 2.75).abs() < 1e-8);
        assert!(out.y[..4].iter().all(|&y| y == 0.0));
        assert!(out.y[4] > 0.0 && out.y[5] > 0.0);
        // From the optimum as a warm start, the same answer.
        let warm = qp
            .solve(&q, &lo, &hi, Some((&out.x, &out.y)), &QpSettings::default())
            .unwrap(); // ok: test
        assert!(warm.certified);
        for (x, w) in warm.x.iter().zip(&want) {
            assert!((x - w).abs() < 1e-8);
        }
    }

    #[test]
    fn bad_arguments_are_errors_that_name_them() {
        let p = csr(2, 2, &[(0, 0, 1.0), (1, 1, 1.0)]);
        let a = csr(1, 2, &[(0, 0, 1.0)]);
        let qp = BandedQp::new(&p, &a, 1e-4).unwrap(); // ok: test
        let set = QpSettings::default();
        let name = |r: Result<QpSolution>| match r {
            Err(CoreError::Dimension { name, .. })
            | Err(CoreError::InvalidArgument { name, .. })
            | Err(CoreError::NotFinite { name, .. }) => name,
            other => panic!("unexpected {other:?}"),
        };
        assert_eq!(name(qp.solve(&[0.0], &[0.0], &[1.0], None, &set)), "q");
        assert_eq!(
            name(qp.solve(&[0.0, f64::NAN], &[0.0], &[1.0], None, &set)),
            "q"
        );
        assert_eq!(name(qp.solve(&[0.0; 2], &[1.0], &[1.0], None, &set)), "lo");
        assert_eq!(
            name(qp.solve(&[0.0; 2], &[f64::NAN], &[1.0], None, &set)),
            "lo"
        );
        let bad = [f64::INFINITY, 0.0];
        assert_eq!(
            name(qp.solve(&[0.0; 2], &[0.0], &[1.0], Some((&bad, &[0.0])), &set)),
            "warm x"
        );
        let neg = csr(2, 2, &[(0, 0, -1.0), (1, 1, 1.0)]);
        assert!(matches!(
            BandedQp::new(&neg, &a, 1e-4),
            Err(CoreError::InvalidArgument { name: "P", .. })
        ));
        assert!(matches!(
            BandedQp::new(&p, &csr(1, 3, &[(0, 2, 1.0)]), 1e-4),
            Err(CoreError::Dimension { name: "A", .. })
        ));
    }
}
