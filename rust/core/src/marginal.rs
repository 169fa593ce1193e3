//! The marginal likelihood of kernel-regularised FIR blocks, and its gradient: the objective of the
//! empirical-Bayes tuning of steps 1 and 3 (Chen, Ohlsson and Ljung 2012).
//!
//! Each block gets a Gaussian prior `N(0, scale K)` with a stable-spline kernel (indices from 1):
//! TC `K_ij = decay^max(i, j)`, DC `K_ij = decay^((i + j) / 2) corr^|i - j|`. With the block-diagonal prior
//! `P = L L'` (closed-form square roots) and `S = I + L' G L / s2`, from the normal equations alone:
//!
//! `-2 log p(Y) = (y'y - r' theta) / s2 + log det S + n_rows log s2`.
//!
//! The gradient is in the tuning's packed coordinates per block: `log scale`, `logit decay` and (DC)
//! `atanh corr`. Along a change `dP` of the prior it is `tr(W dP) - g' dP g`, with `W = Phi' Sigma^-1 Phi` and
//! `g = Phi' Sigma^-1 y` formed from the Gram matrix. The NumPy reference is `cdmpm.regularization._nlml`.

use crate::error::{CoreError, Result};
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Mat, Par, Side};

/// The two stable-spline kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelKind {
    /// Tuned/correlated: `decay^max(i, j)`.
    Tc,
    /// Diagonal/correlated: `decay^((i + j) / 2) corr^|i - j|`.
    Dc,
}

/// The prior `N(0, scale K(decay, corr))` of one block of `size` coefficients.
#[derive(Clone, Copy, Debug)]
pub struct KernelPrior {
    pub kind: KernelKind,
    pub size: usize,
    pub scale: f64,
    pub decay: f64,
    pub corr: f64,
}

/// `-2 log p(Y)` and, when asked, its gradient (one entry per packed hyperparameter, blocks in order).
#[derive(Clone, Debug)]
pub struct MarginalLikelihood {
    /// `+inf` when `S` is not numerically positive definite (the tuning then steps back).
    pub value: f64,
    pub gradient: Option<Vec<f64>>,
}

impl KernelPrior {
    /// Number of packed hyperparameters (2 for TC, 3 for DC).
    pub fn n_params(&self) -> usize {
        match self.kind {
            KernelKind::Tc => 2,
            KernelKind::Dc => 3,
        }
    }

    /// The unit-scale kernel, row-major `(size, size)`.
    pub(crate) fn kernel(&self) -> Vec<f64> {
        let n = self.size;
        let t = Powers::new(self);
        let mut k = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                k[i * n + j] = match self.kind {
                    KernelKind::Tc => t.decay[i.max(j) + 1],
                    KernelKind::Dc => t.root[i + j + 2] * t.corr[i.abs_diff(j)],
                };
            }
        }
        k
    }

    /// The unit-scale kernel and its derivatives in `logit decay` [and `atanh corr`], each row-major.
    fn kernel_and_derivatives(&self) -> Vec<Vec<f64>> {
        let n = self.size;
        let k = self.kernel();
        let d = self.decay;
        match self.kind {
            KernelKind::Tc => {
                let mut dd = vec![0.0; n * n];
                for i in 0..n {
                    for j in 0..n {
                        dd[i * n + j] = k[i * n + j] * (i.max(j) + 1) as f64 * (1.0 - d);
                    }
                }
                vec![k, dd]
            }
            KernelKind::Dc => {
                let t = Powers::new(self);
                let c = self.corr;
                let (mut dd, mut dc) = (vec![0.0; n * n], vec![0.0; n * n]);
                for i in 0..n {
                    for j in 0..n {
                        let at = i * n + j;
                        dd[at] = k[at] * (i + j + 2) as f64 * 0.5 * (1.0 - d);
                        // d corr^l / d atanh(corr) = l corr^(l-1) (1 - corr^2), written without dividing by corr.
                        let lag = i.abs_diff(j);
                        if lag > 0 {
                            dc[at] =
                                t.root[i + j + 2] * lag as f64 * t.corr[lag - 1] * (1.0 - c * c);
                        }
                    }
                }
                vec![k, dd, dc]
            }
        }
    }
}

/// The powers a kernel of this prior reads, each `x.powi(k)` as the closed forms write them (so the tables give
/// the same bits as the elementwise powers, at `O(size)` calls instead of `O(size^2)`): `decay^k` and
/// `sqrt(decay)^k` for `k <= 2 size + 2`, `corr^k` for `k <= size`.
struct Powers {
    decay: Vec<f64>,
    root: Vec<f64>,
    corr: Vec<f64>,
}

impl Powers {
    fn new(p: &KernelPrior) -> Self {
        let top = 2 * p.size + 2;
        let sq = p.decay.sqrt();
        Powers {
            decay: (0..=top).map(|k| p.decay.powi(k as i32)).collect(),
            root: (0..=top).map(|k| sq.powi(k as i32)).collect(),
            corr: (0..=p.size).map(|k| p.corr.powi(k as i32)).collect(),
        }
    }
}

/// The scaled square root `L` (`L L' = scale K`) of one prior block, kept in its structured form:
/// TC's `L_ij = r step_j` for `i <= j`; DC's `L = diag(r decay^((i+1)/2)) A` with `A x` the AR(1) recursion
/// `y_0 = x_0`, `y_i = corr y_(i-1) + sqrt(1 - corr^2) x_i`: TC is a Brownian motion run backwards through
/// the times `decay^i`, DC an AR(1) scaled by `decay^(i/2)`.
enum Root {
    Tc {
        steps: Vec<f64>,
    },
    Dc {
        rows: Vec<f64>,
        corr: f64,
        root: f64,
    },
}

impl Root {
    fn new(p: &KernelPrior) -> Self {
        let (n, r) = (p.size, p.scale.sqrt());
        match p.kind {
            KernelKind::Tc => {
                let s = |k: usize| {
                    if k < n {
                        p.decay.powi(k as i32 + 1)
                    } else {
                        0.0
                    }
                };
                Root::Tc {
                    steps: (0..n)
                        .map(|j| r * (s(j) - s(j + 1)).max(0.0).sqrt())
                        .collect(),
                }
            }
            KernelKind::Dc => Root::Dc {
                rows: (0..n)
                    .map(|i| r * p.decay.powf((i as f64 + 1.0) / 2.0))
                    .collect(),
                corr: p.corr,
                root: (1.0 - p.corr * p.corr).max(0.0).sqrt(),
            },
        }
    }

    fn size(&self) -> usize {
        match self {
            Root::Tc { steps } => steps.len(),
            Root::Dc { rows, .. } => rows.len(),
        }
    }

    /// `x <- L x`.
    fn l_mul(&self, x: &mut [f64]) {
        match self {
            Root::Tc { steps } => {
                let mut acc = 0.0;
                for (xi, &st) in x.iter_mut().zip(steps).rev() {
                    acc += st * *xi;
                    *xi = acc;
                }
            }
            Root::Dc { rows, corr, root } => {
                let mut prev = 0.0;
                for (i, xi) in x.iter_mut().enumerate() {
                    prev = if i == 0 {
                        *xi
                    } else {
                        corr * prev + root * *xi
                    };
                    *xi = prev * rows[i];
                }
            }
        }
    }

    /// `x <- L' x`.
    fn lt_mul(&self, x: &mut [f64]) {
        match self {
            Root::Tc { steps } => {
                let mut acc = 0.0;
                for (xi, &st) in x.iter_mut().zip(steps) {
                    acc += *xi;
                    *xi = st * acc;
                }
            }
            Root::Dc { rows, corr, root } => {
                let mut next = 0.0;
                for i in (0..x.len()).rev() {
                    next = rows[i] * x[i] + corr * next;
                    x[i] = if i == 0 { next } else { root * next };
                }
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

/// `-2 log p(Y)` of the pooled regression with block-diagonal kernel priors (see the module docs), from its
/// normal equations `gram` (row-major `(n, n)`), `rhs`, `yty` and `n_rows`, at noise variance `s2`.
pub fn neg_log_marginal_likelihood(
    gram: &[f64],
    rhs: &[f64],
    yty: f64,
    n_rows: f64,
    s2: f64,
    priors: &[KernelPrior],
    gradient: bool,
) -> Result<MarginalLikelihood> {
    let n = rhs.len();
    if gram.len() != n * n {
        return Err(CoreError::Dimension {
            name: "gram",
            expected: format!("({n}, {n})"),
            got: format!("{} values", gram.len()),
        });
    }
    let total: usize = priors.iter().map(|p| p.size).sum();
    if total != n {
        return Err(invalid(
            "priors",
            format!("blocks of {total} coefficients"),
            &format!("the regression has {n} columns"),
        ));
    }
    if !(s2 > 0.0 && s2.is_finite()) {
        return Err(invalid("s2", s2.to_string(), "must be positive and finite"));
    }
    for p in priors {
        if !(p.scale > 0.0 && p.decay > 0.0 && p.decay < 1.0 && p.corr.abs() < 1.0) {
            return Err(invalid(
                "priors",
                format!("(scale {}, decay {}, corr {})", p.scale, p.decay, p.corr),
                "need scale > 0, 0 < decay < 1 and |corr| < 1",
            ));
        }
    }
    // The block-diagonal square root of the prior, scaled, one block at a time. Both kernels' roots are
    // structured (TC: constant columns of an upper triangle; DC: an AR(1) recursion scaled by rows), so a
    // product with a block costs O(size) per vector instead of O(size^2).
    let roots: Vec<Root> = priors.iter().map(Root::new).collect();
    let mut starts = Vec::with_capacity(priors.len());
    let mut at = 0;
    for p in priors {
        starts.push(at);
        at += p.size;
    }
    let g = Mat::from_fn(n, n, |i, j| gram[i * n + j]);
    // L' G, column by column of G: each block of rows gets its L_b'.
    let mut ltg_rm = gram.to_vec(); // row-major
    let mut col = Vec::new();
    for (root, &s0) in roots.iter().zip(&starts) {
        let m = root.size();
        for j in 0..n {
            col.clear();
            col.extend((0..m).map(|i| ltg_rm[(s0 + i) * n + j]));
            root.lt_mul(&mut col);
            for (i, &v) in col.iter().enumerate() {
                ltg_rm[(s0 + i) * n + j] = v;
            }
        }
    }
    // I + (L' G) L / s2, row by row: each block of columns of a row v gets (L_b' v_b')'.
    let mut s_rm = ltg_rm.clone();
    for row in s_rm.chunks_exact_mut(n) {
        for (root, &s0) in roots.iter().zip(&starts) {
            root.lt_mul(&mut row[s0..s0 + root.size()]);
        }
    }
    let mut s = Mat::from_fn(n, n, |i, j| s_rm[i * n + j] / s2);
    for i in 0..n {
        s[(i, i)] += 1.0;
    }
    let ltg = Mat::from_fn(n, n, |i, j| ltg_rm[i * n + j]);
    // L x and L' x for a column x, block by block.
    let apply = |x: &[f64], transpose: bool| {
        let mut out = x.to_vec();
        for (root, &s0) in roots.iter().zip(&starts) {
            let seg = &mut out[s0..s0 + root.size()];
            if transpose {
                root.lt_mul(seg);
            } else {
                root.l_mul(seg);
            }
        }
        Mat::from_fn(n, 1, |i, _| out[i])
    };
    let Ok(llt) = s.llt(Side::Lower) else {
        return Ok(MarginalLikelihood {
            value: f64::INFINITY,
            gradient: None,
        });
    };
    let ch = llt.L();
    let mut v = apply(rhs, true); // L' r, then ch^-1 L' r
    solve_lower_triangular_in_place(ch, v.as_mut(), Par::Seq);
    let vv: f64 = (0..n).map(|i| v[(i, 0)] * v[(i, 0)]).sum();
    let logdet: f64 = (0..n).map(|i| ch[(i, i)].ln()).sum();
    let value = (yty - vv / s2) / s2 + 2.0 * logdet + n_rows * s2.ln();
    if !value.is_finite() || !gradient {
        return Ok(MarginalLikelihood {
            value: if value.is_nan() { f64::INFINITY } else { value },
            gradient: None,
        });
    }
    // theta = L ch^-T v / s2 and g = (r - G theta) / s2.
    let mut w = v;
    solve_upper_triangular_in_place(ch.transpose(), w.as_mut(), Par::Seq);
    let wv: Vec<f64> = (0..n).map(|i| w[(i, 0)]).collect();
    let theta = apply(&wv, false);
    let gt = &g * &theta;
    let gvec: Vec<f64> = (0..n).map(|i| (rhs[i] - gt[(i, 0)] / s2) / s2).collect();
    // X = ch^-1 L' G; the diagonal blocks of W = Phi' Sigma^-1 Phi are G_bb / s2 - X_b' X_b / s2^2.
    let mut x = ltg;
    solve_lower_triangular_in_place(ch, x.as_mut(), Par::Seq);
    let mut grad = Vec::with_capacity(priors.iter().map(KernelPrior::n_params).sum());
    for (p, &s0) in priors.iter().zip(&starts) {
        let m = p.size;
        let xb = x.as_ref().subcols(s0, m);
        let xx = xb.transpose() * xb;
        let gb = &gvec[s0..s0 + m];
        let dps = p.kernel_and_derivatives();
        for dp in &dps {
            let (mut tr, mut quad) = (0.0, 0.0);
            for i in 0..m {
                for j in 0..m {
                    let wij = gram[(s0 + i) * n + s0 + j] / s2 - xx[(i, j)] / (s2 * s2);
                    tr += wij * dp[i * m + j];
                    quad += gb[i] * dp[i * m + j] * gb[j];
                }
            }
            grad.push(p.scale * (tr - quad));
        }
    }
    Ok(MarginalLikelihood {
        value,
        gradient: Some(grad),
    })
}

/// Stopping rules of [`tune`], those of scipy's L-BFGS-B as `tune_priors` calls it.
#[derive(Clone, Copy, Debug)]
pub struct TuneOptions {
    /// Iterations at most.
    pub max_iter: usize,
    /// Stop when an iteration lowers the objective by less than `ftol * max(|f|, |f_new|, 1)`.
    pub ftol: f64,
    /// Stop when the projected gradient's largest entry is at most `gtol`.
    pub gtol: f64,
}

impl Default for TuneOptions {
    fn default() -> Self {
        TuneOptions {
            max_iter: 200,
            ftol: 1e-9,
            gtol: 1e-4,
        }
    }
}

/// The optimum [`tune`] found, in the packed coordinates.
#[derive(Clone, Debug)]
pub struct Tuned {
    pub x: Vec<f64>,
    pub value: f64,
    pub iterations: usize,
    pub evaluations: usize,
    pub success: bool,
    pub message: String,
}

/// The priors at the packed point `x` (per block `log scale`, `logit decay`[, `atanh corr`]).
pub fn unpack(blocks: &[(KernelKind, usize)], x: &[f64]) -> Vec<KernelPrior> {
    let mut i = 0;
    blocks
        .iter()
        .map(|&(kind, size)| {
            let corr = if kind == KernelKind::Dc {
                x[i + 2].tanh()
            } else {
                0.0
            };
            let p = KernelPrior {
                kind,
                size,
                scale: x[i].exp(),
                decay: 1.0 / (1.0 + (-x[i + 1]).exp()),
                corr,
            };
            i += p.n_params();
            p
        })
        .collect()
}

fn project(x: &mut [f64], lower: &[f64], upper: &[f64]) {
    for ((v, lo), hi) in x.iter_mut().zip(lower).zip(upper) {
        *v = v.clamp(*lo, *hi);
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Minimise `-2 log p(Y)` over the packed hyperparameters of `blocks` within `[lower, upper]`, from `x0`.
///
/// A projected quasi-Newton method for the few (at most a handful) hyperparameters: the variables held at a
/// bound by the gradient are fixed, the others move along the BFGS direction (inverse-Hessian update, reset
/// to steepest descent when it is not a descent direction), with a projected backtracking (Armijo) search.
/// It stops on the rules of scipy's L-BFGS-B (`TuneOptions`), which `cdmpm.regularization.tune_priors` uses as
/// the NumPy reference: the optimum agrees to the tuning's tolerance, not bit for bit.
#[allow(clippy::too_many_arguments)]
pub fn tune(
    gram: &[f64],
    rhs: &[f64],
    yty: f64,
    n_rows: f64,
    s2: f64,
    blocks: &[(KernelKind, usize)],
    x0: &[f64],
    lower: &[f64],
    upper: &[f64],
    options: TuneOptions,
) -> Result<Tuned> {
    let k: usize = blocks
        .iter()
        .map(|&(kind, _)| if kind == KernelKind::Dc { 3 } else { 2 })
        .sum();
    for (name, v) in [("x0", x0), ("lower", lower), ("upper", upper)] {
        if v.len() != k {
            return Err(CoreError::Dimension {
                name,
                expected: format!("({k},)"),
                got: format!("({},)", v.len()),
            });
        }
    }
    if lower
        .iter()
        .zip(upper)
        .any(|(lo, hi)| lo.is_nan() || hi.is_nan() || lo > hi)
        || x0.iter().any(|v| !v.is_finite())
    {
        return Err(invalid(
            "bounds",
            format!("{lower:?} .. {upper:?}, x0 {x0:?}"),
            "need finite x0 and lower <= upper",
        ));
    }
    let mut evaluations = 0;
    let mut evaluate = |x: &[f64]| -> Result<(f64, Vec<f64>)> {
        evaluations += 1;
        let out =
            neg_log_marginal_likelihood(gram, rhs, yty, n_rows, s2, &unpack(blocks, x), true)?;
        Ok(match out.gradient {
            Some(g) if out.value.is_finite() && g.iter().all(|v| v.is_finite()) => (out.value, g),
            _ => (f64::INFINITY, vec![0.0; x.len()]),
        })
    };
    let mut x = x0.to_vec();
    project(&mut x, lower, upper);
    let (mut f, mut g) = evaluate(&x)?;
    let done = |x: Vec<f64>, f, it, ev, ok: bool, msg: &str| Tuned {
        x,
        value: f,
        iterations: it,
        evaluations: ev,
        success: ok,
        message: msg.into(),
    };
    if !f.is_finite() {
        return Ok(done(
            x,
            f,
            0,
            evaluations,
            false,
            "objective not finite at the start",
        ));
    }
    let eye = |n: usize| {
        let mut h = vec![0.0; n * n];
        (0..n).for_each(|i| h[i * n + i] = 1.0);
        h
    };
    let mut h = eye(k); // inverse-Hessian approximation
    let mut first = true;
    let mut stalled = false;
    for it in 0..options.max_iter {
        // Projected gradient: the step to the box of a unit steepest-descent move.
        let pg = (0..k)
            .map(|i| ((x[i] - g[i]).clamp(lower[i], upper[i]) - x[i]).abs())
            .fold(0.0f64, f64::max);
        if pg <= options.gtol {
            return Ok(done(
                x,
                f,
                it,
                evaluations,
                true,
                "projected gradient <= gtol",
            ));
        }
        let free: Vec<bool> = (0..k)
            .map(|i| !((x[i] <= lower[i] && g[i] > 0.0) || (x[i] >= upper[i] && g[i] < 0.0)))
            .collect();
        let direction = |h: &[f64]| -> Vec<f64> {
            (0..k)
                .map(|i| {
                    if !free[i] {
                        return 0.0;
                    }
                    -(0..k)
                        .filter(|&j| free[j])
                        .map(|j| h[i * k + j] * g[j])
                        .sum::<f64>()
                })
                .collect()
        };
        // The quasi-Newton direction, and steepest descent if that one finds no decrease (a poor curvature
        // model, or a projection onto the bounds that bends it away from descent).
        let mut accepted = None;
        let mut full_step = true;
        for attempt in 0..2 {
            if attempt == 1 {
                h = eye(k);
                first = true;
            }
            let mut d = direction(&h);
            if dot(&d, &g) >= 0.0 {
                h = eye(k);
                first = true;
                d = direction(&h);
            }
            let dn = dot(&d, &d).sqrt();
            let mut alpha = if first { (1.0 / dn).min(1.0) } else { 1.0 };
            full_step = true;
            for _ in 0..50 {
                let mut xn: Vec<f64> = x.iter().zip(&d).map(|(a, b)| a + alpha * b).collect();
                project(&mut xn, lower, upper);
                let step: Vec<f64> = xn.iter().zip(&x).map(|(a, b)| a - b).collect();
                let decrease = dot(&g, &step);
                if decrease < 0.0 {
                    let (fnew, gnew) = evaluate(&xn)?;
                    if fnew.is_finite() && fnew <= f + 1e-4 * decrease {
                        accepted = Some((xn, fnew, gnew, step));
                        break;
                    }
                }
                alpha *= 0.5;
                full_step = false;
            }
            if accepted.is_some() {
                break;
            }
        }
        let Some((xn, fnew, gnew, s)) = accepted else {
            return Ok(done(
                x,
                f,
                it,
                evaluations,
                false,
                "line search found no decrease",
            ));
        };
        let yv: Vec<f64> = gnew.iter().zip(&g).map(|(a, b)| a - b).collect();
        let sy = dot(&s, &yv);
        if sy > 1e-10 * dot(&s, &s).sqrt() * dot(&yv, &yv).sqrt() {
            if first {
                let scale = sy / dot(&yv, &yv);
                h.iter_mut().for_each(|v| *v *= scale);
            }
            // H <- (I - rho s y') H (I - rho y s') + rho s s'
            let rho = 1.0 / sy;
            let hy: Vec<f64> = (0..k).map(|i| dot(&h[i * k..(i + 1) * k], &yv)).collect();
            let yhy = dot(&yv, &hy);
            for i in 0..k {
                for j in 0..k {
                    h[i * k + j] += -rho * (hy[i] * s[j] + s[i] * hy[j])
                        + (rho * rho * yhy + rho) * s[i] * s[j];
                }
            }
            first = false;
        }
        let reduction = f - fnew;
        let rel = f.abs().max(fnew.abs()).max(1.0);
        x = xn;
        f = fnew;
        g = gnew;
        if reduction <= options.ftol * rel {
            if full_step || stalled {
                return Ok(done(
                    x,
                    f,
                    it + 1,
                    evaluations,
                    true,
                    "relative reduction of f <= ftol",
                ));
            }
            // A backtracked step that barely helps says more about the direction than about the optimum:
            // restart from steepest descent once before stopping.
            stalled = true;
            h = eye(k);
            first = true;
        } else {
            stalled = false;
        }
    }
    Ok(done(
        x,
        f,
        options.max_iter,
        evaluations,
        false,
        "iteration limit reached",
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prior(kind: KernelKind, size: usize, decay: f64, corr: f64) -> KernelPrior {
        KernelPrior {
            kind,
            size,
            scale: 0.7,
            decay,
            corr,
        }
    }

    /// The dense `L` of a root, column by column (`L e_j`), row-major.
    fn dense(root: &Root) -> Vec<f64> {
        let n = root.size();
        let mut l = vec![0.0; n * n];
        for j in 0..n {
            let mut e = vec![0.0; n];
            e[j] = 1.0;
            root.l_mul(&mut e);
            for i in 0..n {
                l[i * n + j] = e[i];
            }
        }
        l
    }

    #[test]
    fn square_roots_reproduce_the_kernels() {
        for p in [
            prior(KernelKind::Tc, 6, 0.8, 0.0),
            prior(KernelKind::Dc, 6, 0.7, 0.6),
            prior(KernelKind::Dc, 5, 0.9, -0.4),
            prior(KernelKind::Dc, 4, 0.9, 0.0),
            prior(KernelKind::Tc, 51, 0.95, 0.0),
            prior(KernelKind::Dc, 30, 0.8, 0.9),
        ] {
            let (n, l, k) = (p.size, dense(&Root::new(&p)), p.kernel());
            for i in 0..n {
                for j in 0..n {
                    let llt: f64 = (0..n).map(|q| l[i * n + q] * l[j * n + q]).sum();
                    assert!(
                        (llt - p.scale * k[i * n + j]).abs() < 1e-12,
                        "{p:?} ({i}, {j})"
                    );
                }
            }
        }
    }

    #[test]
    fn the_transposed_root_is_the_adjoint() {
        let mut rng = crate::testutil::Rng::new(11);
        for (kind, corr) in [
            (KernelKind::Tc, 0.0),
            (KernelKind::Dc, 0.9),
            (KernelKind::Dc, -0.4),
        ] {
            for n in [1, 2, 7, 51] {
                let root = Root::new(&prior(kind, n, 0.85, corr));
                let (x, z) = (rng.vec(n), rng.vec(n));
                let (mut lz, mut ltx) = (z.clone(), x.clone());
                root.l_mul(&mut lz);
                root.lt_mul(&mut ltx);
                // <L' x, z> = <x, L z>
                let (a, b) = (dot(&ltx, &z), dot(&x, &lz));
                assert!(
                    (a - b).abs() < 1e-12 * (1.0 + a.abs()),
                    "{kind:?} {n}: {a} {b}"
                );
            }
        }
    }

    /// A small well-posed regression: gram = X'X + I, rhs = X'y.
    fn problem(n: usize) -> (Vec<f64>, Vec<f64>, f64) {
        let x: Vec<f64> = (0..3 * n * n)
            .map(|i| (i * 7919 % 101) as f64 / 50.0 - 1.0)
            .collect();
        let rows = 3 * n;
        let y: Vec<f64> = (0..rows)
            .map(|i| (i * 31 % 17) as f64 / 8.0 - 1.0)
            .collect();
        let mut gram = vec![0.0; n * n];
        let mut rhs = vec![0.0; n];
        for r in 0..rows {
            for i in 0..n {
                rhs[i] += x[r * n + i] * y[r];
                for j in 0..n {
                    gram[i * n + j] += x[r * n + i] * x[r * n + j];
                }
            }
        }
        (gram, rhs, y.iter().map(|v| v * v).sum())
    }

    fn pack(ps: &[KernelPrior]) -> Vec<f64> {
        ps.iter()
            .flat_map(|p| {
                let mut v = vec![p.scale.ln(), (p.decay / (1.0 - p.decay)).ln()];
                if p.kind == KernelKind::Dc {
                    v.push(p.corr.atanh());
                }
                v
            })
            .collect()
    }

    fn unpack(template: &[KernelPrior], x: &[f64]) -> Vec<KernelPrior> {
        let mut i = 0;
        template
            .iter()
            .map(|p| {
                let mut q = *p;
                q.scale = x[i].exp();
                q.decay = 1.0 / (1.0 + (-x[i + 1]).exp());
                if p.kind == KernelKind::Dc {
                    q.corr = x[i + 2].tanh();
                }
                i += p.n_params();
                q
            })
            .collect()
    }

    #[test]
    fn gradient_matches_central_differences() {
        let (gram, rhs, yty) = problem(9);
        let priors = [
            prior(KernelKind::Tc, 4, 0.6, 0.0),
            prior(KernelKind::Dc, 5, 0.75, 0.5),
        ];
        let at = |x: &[f64]| {
            neg_log_marginal_likelihood(&gram, &rhs, yty, 27.0, 0.3, &unpack(&priors, x), false)
                .unwrap() // ok: test
                .value
        };
        let x0 = pack(&priors);
        let got = neg_log_marginal_likelihood(&gram, &rhs, yty, 27.0, 0.3, &priors, true).unwrap(); // ok: test
        let grad = got.gradient.unwrap(); // ok: test
        assert_eq!(grad.len(), 5);
        for (i, g) in grad.iter().enumerate() {
            let h = 1e-5;
            let (mut up, mut dn) = (x0.clone(), x0.clone());
            up[i] += h;
            dn[i] -= h;
            let num = (at(&up) - at(&dn)) / (2.0 * h);
            assert!(
                (num - g).abs() < 1e-5 * (1.0 + g.abs()),
                "{i}: {num} vs {g}"
            );
        }
    }

    #[test]
    fn tuning_reaches_a_stationary_point_within_the_bounds() {
        let (gram, rhs, yty) = problem(9);
        let blocks = [(KernelKind::Tc, 4), (KernelKind::Dc, 5)];
        let x0 = [0.0, 1.4, 0.0, 1.4, 1.5];
        let lower = [-60.0, -5.0, -60.0, -5.0, -3.0];
        let upper = [60.0, 5.3, 60.0, 5.3, 3.0];
        let t = tune(
            &gram,
            &rhs,
            yty,
            27.0,
            0.3,
            &blocks,
            &x0,
            &lower,
            &upper,
            TuneOptions::default(),
        )
        .unwrap(); // ok: test
        assert!(t.success, "{}", t.message);
        let at = |x: &[f64]| {
            neg_log_marginal_likelihood(
                &gram,
                &rhs,
                yty,
                27.0,
                0.3,
                &super::unpack(&blocks, x),
                true,
            )
            .unwrap() // ok: test
        };
        assert!(t.value <= at(&x0).value);
        let g = at(&t.x).gradient.unwrap(); // ok: test
        for i in 0..5 {
            assert!(lower[i] <= t.x[i] && t.x[i] <= upper[i]);
            let pg = (t.x[i] - g[i]).clamp(lower[i], upper[i]) - t.x[i];
            assert!(pg.abs() < 1e-2, "{i}: projected gradient {pg}");
        }
        let bad = tune(
            &gram,
            &rhs,
            yty,
            27.0,
            0.3,
            &blocks,
            &x0[..4],
            &lower,
            &upper,
            TuneOptions::default(),
        );
        assert!(bad.is_err());
    }

    #[test]
    fn rejects_bad_arguments() {
        let (gram, rhs, yty) = problem(4);
        let p = [prior(KernelKind::Tc, 3, 0.5, 0.0)];
        assert!(neg_log_marginal_likelihood(&gram, &rhs, yty, 12.0, 0.3, &p, false).is_err());
        let p = [prior(KernelKind::Tc, 4, 1.5, 0.0)];
        assert!(neg_log_marginal_likelihood(&gram, &rhs, yty, 12.0, 0.3, &p, false).is_err());
        let p = [prior(KernelKind::Tc, 4, 0.5, 0.0)];
        assert!(neg_log_marginal_likelihood(&gram, &rhs, yty, 12.0, -1.0, &p, false).is_err());
        assert!(neg_log_marginal_likelihood(&gram[..15], &rhs, yty, 12.0, 0.3, &p, false).is_err());
    }
}
