//! Steps 1-3 of the paper's Table 1, repeated: the alternating regularised least squares of one window in one
//! call, with the priors' marginal-likelihood tuning of the first iteration inside it.
//!
//! The rules are those of the NumPy backend's loop (`cdmpm.identify._alternate`, the oracle), step for step:
//!
//! - the noise variance `s2` is the residual variance of a barely regularised least-squares fit of step 1 in the
//!   first iteration (ridge `1e-8` of the mean diagonal), floored relative to the data;
//! - penalties follow the scale-invariant criterion: step 1's `b` block gets `|c|^2 s2 K_b^-1` (plus
//!   `c' s2 K_c^-1 c I` once `c`'s prior exists), step 3 gets `|b|^2 s2 K_c^-1 + b' s2 K_b^-1 b I`;
//! - `b` is normalised to `|b| = 1` with the sign of its first nonzero coefficient (or of its sum);
//! - the loop stops when the loss changes by less than `tol` of itself.
//!
//! The penalties `s2 K^-1` are formed in closed form ([`KernelPrior::precision`]): both kernels have tridiagonal
//! (scaled) inverses.

use crate::error::{check_len, CoreError, Result};
use crate::marginal::{tune, unpack, KernelKind, KernelPrior, TuneOptions};
use crate::solve::solve_regularised_with;
use crate::window::{Normal, Window};
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

/// Hyperparameters are kept where the penalty `s2 K^-1` stays usable: `decay^size >= MIN_DECAY_POWER`.
const MIN_DECAY_POWER: f64 = 1e-10;
/// The largest decay the tuning may reach.
const MAX_DECAY: f64 = 0.995;

/// How the FIR blocks of the alternating fit are regularised.
#[derive(Debug, Clone)]
pub enum Priors {
    /// No penalty: plain alternating least squares.
    None,
    /// Tuned by marginal likelihood in the window: `(a, b)` on step 1 of the first iteration, `c` on its step 3.
    /// With `noise` false, `a` (the noise model) gets no prior: it is left unpenalised, and `b`'s prior is tuned
    /// on the marginal likelihood with `a` integrated out under a flat prior (the normal equations' Schur
    /// complement, [`profile_out`]).
    Tuned { options: TuneOptions, noise: bool },
    /// Held fixed: `a` (None when `na = 0`, or to leave the noise model unpenalised), `b` for `|c| = 1`, and `c`.
    Fixed {
        a: Option<KernelPrior>,
        b: KernelPrior,
        c: KernelPrior,
    },
}

/// One marginal-likelihood tuning of the loop.
#[derive(Debug, Clone)]
pub struct Tuning {
    /// `"a, b"` (step 1) or `"c"` (step 3).
    pub blocks: &'static str,
    pub success: bool,
    pub message: String,
}

/// What [`alternate`] returns: the estimates, the loop's history and the last iteration's normal equations
/// (for the posterior covariances).
#[derive(Debug, Clone)]
pub struct Alternated {
    pub a: Vec<f64>,
    /// `b` normalised to `|b| = 1`.
    pub b: Vec<f64>,
    /// `b` as step 1 of the last iteration solved it, before the normalisation.
    pub b_raw: Vec<f64>,
    pub c: Vec<f64>,
    /// `(fit + penalty) / n_rows` after each iteration.
    pub losses: Vec<f64>,
    /// `fit / n_rows` after each iteration.
    pub fits: Vec<f64>,
    pub converged: bool,
    pub s2: f64,
    pub step1: Normal,
    /// Step 1's penalty, row-major `(na + nb + 1, na + nb + 1)`.
    pub penalty1: Vec<f64>,
    pub step3: Normal,
    /// Step 3's penalty, row-major `(p, p)`.
    pub penalty3: Vec<f64>,
    /// `lambda_max / lambda_min` of `gram + penalty` of the last iteration's steps (inf if not positive).
    pub condition1: f64,
    pub condition3: f64,
    /// `c' G3 c / (s2 (nb + 1 + p))`.
    pub excitation: f64,
    /// The posterior covariances `s2 (gram + penalty)^-1` of `(a, b)` (step 1, `b` before its normalisation) and
    /// of `c` (step 3) at the last iteration, row-major, symmetric.
    pub covariance1: Vec<f64>,
    pub covariance3: Vec<f64>,
    /// Solves that fell back to the pseudo-inverse.
    pub fallbacks: usize,
    /// The priors used (`a`, `b` for `|c| = 1`, `c`); None without regularisation.
    pub priors: Option<(Option<KernelPrior>, KernelPrior, KernelPrior)>,
    pub tunings: Vec<Tuning>,
}

impl KernelPrior {
    /// `(scale K)^-1`, row-major `(size, size)`, in closed form (see the module docs).
    pub fn precision(&self) -> Vec<f64> {
        let mut out = unit_precision(self.kind, self.size, self.decay, self.corr);
        out.iter_mut().for_each(|v| *v /= self.scale);
        out
    }
}

/// Inverse of the unit-scale kernel. TC is the covariance of a Brownian motion run backwards through the times
/// `decay^i`, DC an AR(1) correlation between `decay^(i/2)` scalings: both inverses are tridiagonal.
fn unit_precision(kind: KernelKind, n: usize, decay: f64, corr: f64) -> Vec<f64> {
    let mut p = vec![0.0; n * n];
    if n == 0 {
        return p;
    }
    match kind {
        KernelKind::Tc => {
            let s: Vec<f64> = (1..=n).map(|i| decay.powf(i as f64)).collect();
            if n == 1 {
                p[0] = 1.0 / s[0];
                return p;
            }
            let gaps: Vec<f64> = (0..n - 1).map(|i| s[i] - s[i + 1]).collect();
            for i in 0..n {
                p[i * n + i] = if i == 0 {
                    1.0 / gaps[0]
                } else if i == n - 1 {
                    1.0 / s[n - 1] + 1.0 / gaps[n - 2]
                } else {
                    1.0 / gaps[i] + 1.0 / gaps[i - 1]
                };
            }
            for i in 0..n - 1 {
                p[i * n + i + 1] = -1.0 / gaps[i];
                p[(i + 1) * n + i] = -1.0 / gaps[i];
            }
        }
        KernelKind::Dc => {
            if n == 1 {
                p[0] = 1.0 / decay;
                return p;
            }
            let scale: Vec<f64> = (1..=n).map(|i| decay.powf(-(i as f64) / 2.0)).collect();
            let one_minus = 1.0 - corr * corr;
            for i in 0..n {
                let diag = if i == 0 || i == n - 1 {
                    1.0
                } else {
                    1.0 + corr * corr
                };
                p[i * n + i] = scale[i] * (diag / one_minus) * scale[i];
            }
            for i in 0..n - 1 {
                let v = scale[i] * (-corr / one_minus) * scale[i + 1];
                p[i * n + i + 1] = v;
                p[(i + 1) * n + i] = scale[i + 1] * (-corr / one_minus) * scale[i];
            }
        }
    }
    p
}

/// Bounds of the packed hyperparameters of one block (`log scale`, `logit decay`[, `atanh corr`]).
fn bounds(kind: KernelKind, size: usize, lower: &mut Vec<f64>, upper: &mut Vec<f64>) {
    let logit = |d: f64| (d / (1.0 - d)).ln();
    let min_decay = MIN_DECAY_POWER.powf(1.0 / size.max(1) as f64);
    lower.extend([-60.0, logit(min_decay)]);
    upper.extend([60.0, logit(MAX_DECAY)]);
    if kind == KernelKind::Dc {
        lower.push(-3.0); // |corr| <= 0.995
        upper.push(3.0);
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// `x' M x` for a row-major square `M`.
fn quad(m: &[f64], x: &[f64]) -> f64 {
    let n = x.len();
    (0..n).map(|i| x[i] * dot(&m[i * n..(i + 1) * n], x)).sum()
}

/// The barely regularised least-squares fit `(gram + 1e-8 mean(diag) I)^-1 rhs` (LU with partial pivoting).
fn least_squares(nm: &Normal) -> Vec<f64> {
    let l = nm.rhs.len();
    let trace: f64 = (0..l).map(|i| nm.gram[i * l + i]).sum();
    let ridge = 1e-8 * (trace / l.max(1) as f64).max(1e-300);
    let a = Mat::from_fn(l, l, |r, c| {
        nm.gram[r * l + c] + if r == c { ridge } else { 0.0 }
    });
    let b = Mat::from_fn(l, 1, |r, _| nm.rhs[r]);
    let x = a.partial_piv_lu().solve(&b);
    (0..l).map(|r| x[(r, 0)]).collect()
}

/// Tune the priors of `blocks` on the normal equations `nm` (start: the scale of the least-squares fit `ls`,
/// decay 0.8, corr 0.9), as `cdmpm.regularization.tune_priors` does.
fn tune_blocks(
    nm: &Normal,
    ls: &[f64],
    n_rows: f64,
    s2: f64,
    blocks: &[(KernelKind, usize)],
    options: TuneOptions,
) -> Result<(Vec<KernelPrior>, bool, String)> {
    let (mut x0, mut lower, mut upper) = (Vec::new(), Vec::new(), Vec::new());
    let mut start = 0;
    for &(kind, size) in blocks {
        let head = &ls[start..start + size.clamp(1, 3)];
        let scale = (head.iter().map(|v| v * v).sum::<f64>() / head.len() as f64).max(1e-12);
        x0.extend([scale.ln(), (0.8f64 / (1.0 - 0.8)).ln()]);
        if kind == KernelKind::Dc {
            x0.push(0.9f64.atanh());
        }
        bounds(kind, size, &mut lower, &mut upper);
        start += size;
    }
    for i in 0..x0.len() {
        x0[i] = x0[i].clamp(lower[i], upper[i]);
    }
    let t = tune(
        &nm.gram, &nm.rhs, nm.yty, n_rows, s2, blocks, &x0, &lower, &upper, options,
    )?;
    Ok((unpack(blocks, &t.x), t.success, t.message))
}

/// The normal equations of the trailing coefficients with the first `k` integrated out under a flat prior: the
/// Schur complement `G_bb - G_ba G_aa^-1 G_ab`, `r_b - G_ba G_aa^-1 r_a`, `y'y - r_a' G_aa^-1 r_a` (the
/// regression of the data projected off the first `k` columns). Its marginal likelihood differs from the full
/// one with `a ~ N(0, K_a)`, `K_a -> inf`, by a constant, so tuning the trailing priors on it is that limit.
/// `G_aa` is solved with the same tiny ridge as [`least_squares`] so that a singular block does not fail.
fn profile_out(nm: &Normal, k: usize) -> Normal {
    let l = nm.rhs.len();
    let n = l - k;
    let trace: f64 = (0..k).map(|i| nm.gram[i * l + i]).sum();
    let ridge = 1e-8 * (trace / k.max(1) as f64).max(1e-300);
    let gaa = Mat::from_fn(k, k, |r, c| {
        nm.gram[r * l + c] + if r == c { ridge } else { 0.0 }
    });
    // [G_aa^-1 G_ab | G_aa^-1 r_a] in one solve.
    let rhs = Mat::from_fn(k, n + 1, |r, c| {
        if c < n {
            nm.gram[r * l + k + c]
        } else {
            nm.rhs[r]
        }
    });
    let x = gaa.partial_piv_lu().solve(&rhs);
    let mut gram = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            let cross: f64 = (0..k).map(|t| nm.gram[(k + i) * l + t] * x[(t, j)]).sum();
            gram[i * n + j] = nm.gram[(k + i) * l + k + j] - cross;
        }
    }
    // Symmetrise: the two triangles differ by rounding only.
    for i in 0..n {
        for j in 0..i {
            let v = 0.5 * (gram[i * n + j] + gram[j * n + i]);
            gram[i * n + j] = v;
            gram[j * n + i] = v;
        }
    }
    let rhs_b: Vec<f64> = (0..n)
        .map(|i| {
            nm.rhs[k + i]
                - (0..k)
                    .map(|t| nm.gram[(k + i) * l + t] * x[(t, n)])
                    .sum::<f64>()
        })
        .collect();
    let yty = nm.yty - (0..k).map(|t| nm.rhs[t] * x[(t, n)]).sum::<f64>();
    Normal {
        gram,
        rhs: rhs_b,
        yty,
    }
}

/// `lambda_max / lambda_min` of the symmetric part of `gram + penalty` (inf when not positive definite).
fn condition(gram: &[f64], penalty: &[f64], l: usize) -> f64 {
    if l == 0 {
        return 1.0;
    }
    let m = Mat::from_fn(l, l, |r, c| {
        0.5 * ((gram[r * l + c] + penalty[r * l + c]) + (gram[c * l + r] + penalty[c * l + r]))
    });
    match m.self_adjoint_eigenvalues(Side::Lower) {
        Ok(ev) if !ev.is_empty() && ev[0] > 0.0 => ev[ev.len() - 1] / ev[0],
        _ => f64::INFINITY,
    }
}

/// `s2 M^-1` with `M` the symmetric part of `gram + penalty`, symmetrised: by Cholesky, or when `M` is not
/// numerically positive definite by the pseudo-inverse of its eigendecomposition (eigenvalues below `1e-15` of
/// the largest in magnitude dropped), as `cdmpm.uncertainty.posterior_covariance` does with NumPy.
fn posterior_covariance(gram: &[f64], penalty: &[f64], l: usize, s2: f64) -> Vec<f64> {
    let m = Mat::from_fn(l, l, |r, c| {
        0.5 * ((gram[r * l + c] + penalty[r * l + c]) + (gram[c * l + r] + penalty[c * l + r]))
    });
    let inverse = match m.llt(Side::Lower) {
        Ok(llt) => Some(llt.solve(Mat::<f64>::identity(l, l))),
        Err(_) => None,
    }
    .filter(|inv| (0..l).all(|r| (0..l).all(|c| inv[(r, c)].is_finite())))
    .or_else(|| {
        let eig = m.self_adjoint_eigen(Side::Lower).ok()?;
        let (w, v) = (eig.S(), eig.U());
        let top = (0..l).map(|k| w[k].abs()).fold(0.0f64, f64::max);
        let keep: Vec<usize> = (0..l).filter(|&k| w[k].abs() > 1e-15 * top).collect();
        Some(Mat::from_fn(l, l, |r, c| {
            keep.iter().map(|&k| v[(r, k)] * v[(c, k)] / w[k]).sum()
        }))
    });
    let Some(inv) = inverse else {
        return vec![f64::NAN; l * l];
    };
    let mut out = vec![0.0; l * l];
    for r in 0..l {
        for c in 0..l {
            out[r * l + c] = 0.5 * (s2 * inv[(r, c)] + s2 * inv[(c, r)]);
        }
    }
    out
}

/// `s2 (scale K)^-1` of a prior.
fn scaled_precision(prior: &KernelPrior, s2: f64) -> Vec<f64> {
    prior.precision().into_iter().map(|v| s2 * v).collect()
}

/// `m` (row-major, `v.len()` square) with the direction `v` left unpenalised: `m - m v (v' m v)^-1 v' m`, the
/// penalty of a prior that is flat along `v` (unchanged when `v' m v` is not positive).
fn flat_along(m: &mut [f64], v: &[f64]) {
    let p = v.len();
    let mv: Vec<f64> = (0..p).map(|i| dot(&m[i * p..(i + 1) * p], v)).collect();
    let vmv = dot(v, &mv);
    if !(vmv > 0.0 && vmv.is_finite()) {
        return;
    }
    for i in 0..p {
        for j in 0..p {
            m[i * p + j] -= mv[i] * mv[j] / vmv;
        }
    }
    for i in 0..p {
        for j in 0..i {
            let s = 0.5 * (m[i * p + j] + m[j * p + i]);
            m[i * p + j] = s;
            m[j * p + i] = s;
        }
    }
}

/// Steps 1-3 of Table 1, at most `n_iter` times from the knots `c0`, stopping once the loss changes by less than
/// `tol` of itself (module docs). `shape`: a direction of the knots along which step 3's penalty is flat, so the
/// priors shrink the knots toward multiples of it instead of toward zero (None: the paper's penalty).
///
/// # Errors
/// `Dimension` for knots or a shape of the wrong length or priors whose sizes do not match the window's orders;
/// `InvalidArgument` for a shape that is zero or not finite; `NotIdentifiable` when step 1 gives `B = 0`.
pub fn alternate(
    win: &Window,
    c0: &[f64],
    priors: &Priors,
    shape: Option<&[f64]>,
    n_iter: usize,
    tol: f64,
) -> Result<Alternated> {
    let orders = win.orders();
    let (na, nb) = (orders.na, orders.nb);
    let p = win.basis().p();
    let l = na + nb + 1;
    let nw = nb + 1;
    check_len("c0", c0.len(), p)?;
    if let Some(v) = shape {
        check_len("shape", v.len(), p)?;
        if !(v.iter().all(|x| x.is_finite()) && dot(v, v) > 0.0) {
            return Err(CoreError::InvalidArgument {
                name: "shape",
                value: format!("{v:?}"),
                reason: "need finite knots, not all zero".into(),
            });
        }
    }
    if let Priors::Fixed { a, b, c } = priors {
        for prior in [a.as_ref(), Some(b), Some(c)].into_iter().flatten() {
            if !(prior.scale > 0.0
                && prior.scale.is_finite()
                && prior.decay > 0.0
                && prior.decay < 1.0
                && prior.corr.abs() < 1.0)
            {
                return Err(CoreError::InvalidArgument {
                    name: "priors",
                    value: format!("{prior:?}"),
                    reason: "need a finite scale > 0, 0 < decay < 1 and |corr| < 1".into(),
                });
            }
        }
        // `a` None: the noise model unpenalised (any `na`).
        let a_size = if na == 0 { 0 } else { a.map_or(na, |a| a.size) };
        if a_size != na || b.size != nw || c.size != p {
            return Err(CoreError::Dimension {
                name: "priors",
                expected: format!("sizes ({na}, {nw}, {p})"),
                got: format!("({a_size}, {}, {})", b.size, c.size),
            });
        }
    }
    let n_rows = win.n_rows() as f64;
    let plain = matches!(priors, Priors::None);
    let mut c = c0.to_vec();
    let (mut a, mut b, mut b_raw) = (vec![0.0; na], vec![0.0; nw], vec![0.0; nw]);
    let mut s2: Option<f64> = None;
    // The penalties s2 K^-1 of a, b (for |c| = 1) and c, and the priors they come from, once known.
    let [mut prec_a, mut prec_b, mut prec_c]: [Option<Vec<f64>>; 3] = [None, None, None];
    let mut used: [Option<KernelPrior>; 3] = [None; 3];
    let (mut losses, mut fits, mut tunings) = (Vec::new(), Vec::new(), Vec::new());
    let mut converged = false;
    let mut fallbacks = 0;
    let (mut last1, mut last3) = (None, None);
    let (mut penalty1, mut penalty3) = (vec![0.0; l * l], vec![0.0; p * p]);
    for _ in 0..n_iter {
        let nm1 = win.step1(&c)?;
        let noise = match s2 {
            Some(v) => v,
            None => {
                let ls = least_squares(&nm1);
                let dof = (n_rows - l as f64).max(1.0);
                let v = ((nm1.yty - dot(&nm1.rhs, &ls)) / dof)
                    .max(1e-12 * nm1.yty / n_rows)
                    .max(1e-300);
                s2 = Some(v);
                if let Priors::Tuned { options, noise } = priors {
                    let tune_a = *noise && na > 0;
                    let (tuned, success, message) = if tune_a || na == 0 {
                        let mut blocks = Vec::with_capacity(2);
                        if na > 0 {
                            blocks.push((KernelKind::Tc, na));
                        }
                        blocks.push((KernelKind::Tc, nw));
                        tune_blocks(&nm1, &ls, n_rows, v, &blocks, *options)?
                    } else {
                        let reduced = profile_out(&nm1, na);
                        tune_blocks(
                            &reduced,
                            &ls[na..],
                            n_rows,
                            v,
                            &[(KernelKind::Tc, nw)],
                            *options,
                        )?
                    };
                    tunings.push(Tuning {
                        blocks: if tune_a || na == 0 { "a, b" } else { "b" },
                        success,
                        message,
                    });
                    // b's prior is stored for |c| = 1, so the penalty follows the scale of c.
                    let pb = tuned[tuned.len() - 1];
                    let prior_b = KernelPrior {
                        scale: pb.scale * dot(&c, &c),
                        ..pb
                    };
                    let prior_a = if tune_a { Some(tuned[0]) } else { None };
                    prec_a = prior_a.map(|pa| scaled_precision(&pa, v));
                    prec_b = Some(scaled_precision(&prior_b, v));
                    used[0] = prior_a;
                    used[1] = Some(prior_b);
                }
                if let Priors::Fixed {
                    a: pa,
                    b: pb,
                    c: pc,
                } = priors
                {
                    let pa = if na > 0 { *pa } else { None };
                    prec_a = pa.map(|pa| scaled_precision(&pa, v));
                    prec_b = Some(scaled_precision(pb, v));
                    prec_c = Some(scaled_precision(pc, v));
                    used = [pa, Some(*pb), Some(*pc)];
                }
                v
            }
        };
        let cc = dot(&c, &c);
        let mut p1 = vec![0.0; l * l];
        if !plain {
            if let Some(pa) = &prec_a {
                for i in 0..na {
                    p1[i * l..i * l + na].copy_from_slice(&pa[i * na..(i + 1) * na]);
                }
            }
            let pb = prec_b.as_deref().unwrap_or(&[]);
            let ridge_c = prec_c.as_ref().map_or(0.0, |pc| quad(pc, &c));
            for j in 0..nw {
                for k in 0..nw {
                    p1[(na + j) * l + na + k] = cc * pb[j * nw + k];
                }
                if prec_c.is_some() {
                    p1[(na + j) * l + na + j] += ridge_c;
                }
            }
        }
        let sol = solve_regularised_with(&nm1.gram, &nm1.rhs, &p1, false)?;
        fallbacks += usize::from(sol.used_fallback);
        a.copy_from_slice(&sol.x[..na]);
        b.copy_from_slice(&sol.x[na..]);
        let norm = dot(&b, &b).sqrt();
        if !norm.is_finite() || norm == 0.0 {
            return Err(CoreError::NotIdentifiable {
                reason: "step 1 gave B = 0: the input holds no usable excitation in this window"
                    .into(),
            });
        }
        let sign = if b[0] != 0.0 {
            b[0].signum()
        } else {
            let total: f64 = b.iter().sum();
            if total != 0.0 {
                total.signum()
            } else {
                1.0
            }
        };
        b_raw.copy_from_slice(&b);
        b.iter_mut().for_each(|v| *v *= sign / norm);

        let nm3 = win.step3(&a, &b)?;
        if let (Priors::Tuned { options, .. }, None) = (priors, &prec_c) {
            let ls = least_squares(&nm3);
            let (tuned, success, message) =
                tune_blocks(&nm3, &ls, n_rows, noise, &[(KernelKind::Dc, p)], *options)?;
            tunings.push(Tuning {
                blocks: "c",
                success,
                message,
            });
            // |b| = 1 here, so the scale is already the scale-free one.
            prec_c = Some(scaled_precision(&tuned[0], noise));
            used[2] = Some(tuned[0]);
        }
        let mut p3 = vec![0.0; p * p];
        let mut bpb = 0.0;
        if !plain {
            let (pb, pc) = (
                prec_b.as_deref().unwrap_or(&[]),
                prec_c.as_deref().unwrap_or(&[]),
            );
            let bb = dot(&b, &b);
            bpb = quad(pb, &b);
            for (dst, &v) in p3.iter_mut().zip(pc) {
                *dst = bb * v;
            }
            for i in 0..p {
                p3[i * p + i] += bpb;
            }
            if let Some(v) = shape {
                flat_along(&mut p3, v);
            }
        }
        let sol = solve_regularised_with(&nm3.gram, &nm3.rhs, &p3, false)?;
        fallbacks += usize::from(sol.used_fallback);
        c = sol.x;

        let fit = nm3.yty - 2.0 * dot(&c, &nm3.rhs) + quad(&nm3.gram, &c);
        let mut penalty = 0.0;
        if !plain {
            penalty = if shape.is_some() {
                quad(&p3, &c)
            } else {
                let cpc = quad(prec_c.as_deref().unwrap_or(&[]), &c);
                dot(&c, &c) * bpb + dot(&b, &b) * cpc
            };
            if let Some(pa) = &prec_a {
                penalty += quad(pa, &a);
            }
        }
        losses.push((fit + penalty) / n_rows);
        fits.push(fit / n_rows);
        penalty1 = p1;
        penalty3 = p3;
        last1 = Some(nm1);
        last3 = Some(nm3);
        let k = losses.len();
        if k > 1 && (losses[k - 2] - losses[k - 1]).abs() < tol * losses[k - 2].abs() {
            converged = true;
            break;
        }
    }
    let (Some(step1), Some(step3), Some(s2)) = (last1, last3, s2) else {
        return Err(CoreError::InvalidArgument {
            name: "n_iter",
            value: n_iter.to_string(),
            reason: "at least one iteration is needed".into(),
        });
    };
    // Diagnostics once, on the last iteration's matrices (the eigenvalues cost more than the solves).
    let condition1 = condition(&step1.gram, &penalty1, l);
    let condition3 = condition(&step3.gram, &penalty3, p);
    let excitation = quad(&step3.gram, &c) / (s2 * (nw + p) as f64);
    let covariance1 = posterior_covariance(&step1.gram, &penalty1, l, s2);
    let covariance3 = posterior_covariance(&step3.gram, &penalty3, p, s2);
    let priors_used = match (plain, used) {
        (false, [pa, Some(pb), Some(pc)]) => Some((pa, pb, pc)),
        _ => None,
    };
    Ok(Alternated {
        a,
        b,
        b_raw,
        c,
        losses,
        fits,
        converged,
        s2,
        step1,
        penalty1,
        step3,
        penalty3,
        condition1,
        condition3,
        excitation,
        covariance1,
        covariance3,
        fallbacks,
        priors: priors_used,
        tunings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn posterior_covariance_inverts_or_pseudo_inverts() {
        // Positive definite: s2 M^-1 M = s2 I.
        let g = [4.0, 1.0, 0.0, 1.0, 3.0, 0.5, 0.0, 0.5, 2.0];
        let z = [0.0; 9];
        let cov = posterior_covariance(&g, &z, 3, 2.0);
        for i in 0..3 {
            for j in 0..3 {
                let v: f64 = (0..3).map(|k| cov[i * 3 + k] * g[k * 3 + j]).sum();
                assert!((v - if i == j { 2.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        // Singular (rank 1): the pseudo-inverse, M X M = M with X = cov / s2.
        let g = [1.0, 2.0, 2.0, 4.0];
        let cov = posterior_covariance(&g, &[0.0; 4], 2, 1.0);
        assert!(cov.iter().all(|v| v.is_finite()));
        let mx =
            |i: usize, j: usize| -> f64 { (0..2).map(|k| g[i * 2 + k] * cov[k * 2 + j]).sum() };
        for i in 0..2 {
            for j in 0..2 {
                let mxm: f64 = (0..2).map(|k| mx(i, k) * g[k * 2 + j]).sum();
                assert!((mxm - g[i * 2 + j]).abs() < 1e-10, "{i} {j} {mxm}");
            }
        }
    }

    #[test]
    fn a_penalty_flat_along_a_shape_leaves_it_free_and_the_rest_as_it_was() {
        // M = K^-1 of a DC prior (positive definite); the flat penalty M' has M' v = 0, is symmetric positive
        // semi-definite, and equals M on the directions M-orthogonal to v (x' M v = 0 gives x' M' x = x' M x).
        let p = 6;
        let m = KernelPrior {
            kind: KernelKind::Dc,
            size: p,
            scale: 1.0,
            decay: 0.8,
            corr: 0.6,
        }
        .precision();
        let v: Vec<f64> = (0..p).map(|i| 0.9f64.powi(i as i32)).collect();
        let mut flat = m.clone();
        flat_along(&mut flat, &v);
        let mul = |a: &[f64], x: &[f64]| -> Vec<f64> {
            (0..p).map(|i| dot(&a[i * p..(i + 1) * p], x)).collect()
        };
        let scale = m.iter().fold(0.0f64, |s, x| s.max(x.abs()));
        assert!(mul(&flat, &v)
            .iter()
            .all(|x| x.abs() < 1e-12 * scale * dot(&v, &v).sqrt()));
        for i in 0..p {
            for j in 0..p {
                assert_eq!(flat[i * p + j], flat[j * p + i]);
            }
        }
        let x: Vec<f64> = (0..p).map(|i| ((i * 37 % 11) as f64) - 5.0).collect();
        let mv = mul(&m, &v);
        let t = dot(&x, &mv) / dot(&v, &mv);
        let xo: Vec<f64> = x.iter().zip(&v).map(|(a, b)| a - t * b).collect();
        assert!((quad(&flat, &xo) - quad(&m, &xo)).abs() < 1e-10 * quad(&m, &xo));
        assert!(quad(&flat, &x) >= -1e-12 * scale);
    }

    #[test]
    fn profiling_out_keeps_the_trailing_least_squares_solution() {
        // G = X'X of a 5-column X; the reduced equations of the last 3 give the full solution's last 3 (the
        // Frisch-Waugh-Lovell theorem) and the full fit's residual sum of squares.
        let (rows, l, k) = (12, 5, 2);
        let x: Vec<f64> = (0..rows * l)
            .map(|i| {
                ((i * 7919 % 97) as f64 / 97.0 - 0.5) + if i % l == i / l % l { 1.0 } else { 0.0 }
            })
            .collect();
        let y: Vec<f64> = (0..rows).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut gram = vec![0.0; l * l];
        let mut rhs = vec![0.0; l];
        for r in 0..rows {
            for i in 0..l {
                rhs[i] += x[r * l + i] * y[r];
                for j in 0..l {
                    gram[i * l + j] += x[r * l + i] * x[r * l + j];
                }
            }
        }
        let nm = Normal {
            gram,
            rhs,
            yty: dot(&y, &y),
        };
        let full = least_squares(&nm);
        let reduced = profile_out(&nm, k);
        let part = least_squares(&reduced);
        for i in 0..l - k {
            assert!(
                (part[i] - full[k + i]).abs() < 1e-6,
                "{i}: {} {}",
                part[i],
                full[k + i]
            );
        }
        let sse_full = nm.yty - dot(&nm.rhs, &full);
        let sse_reduced = reduced.yty - dot(&reduced.rhs, &part);
        assert!(
            (sse_full - sse_reduced).abs() < 1e-6 * nm.yty,
            "{sse_full} {sse_reduced}"
        );
    }

    #[test]
    fn precisions_invert_the_kernels() {
        for (kind, corr) in [
            (KernelKind::Tc, 0.0),
            (KernelKind::Dc, 0.9),
            (KernelKind::Dc, -0.3),
        ] {
            for (n, decay) in [(1, 0.7), (2, 0.5), (30, 0.8), (51, 0.95)] {
                let prior = KernelPrior {
                    kind,
                    size: n,
                    scale: 2.5,
                    decay,
                    corr,
                };
                let k = prior.kernel();
                let p = prior.precision();
                for i in 0..n {
                    for j in 0..n {
                        let v: f64 = (0..n).map(|l| 2.5 * k[i * n + l] * p[l * n + j]).sum();
                        let want = if i == j { 1.0 } else { 0.0 };
                        // K^-1 grows like decay^-n: the products carry its condition number's rounding.
                        assert!(
                            (v - want).abs() < 1e-9 * decay.powi(-(n as i32)),
                            "{kind:?} {n} {i} {j} {v}"
                        );
                    }
                }
            }
        }
    }
}
