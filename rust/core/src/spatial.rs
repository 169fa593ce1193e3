//! Fit of the spatial parameters `theta_S = (gamma, xi, beta, alpha)` to identified knots (identification
//! step 7): box-bounded Levenberg-Marquardt on `sum_k (b(k * bin_width; theta) - knots[k])^2` with the analytic
//! Jacobian, from several starts. Variables held at a bound by the gradient are frozen for the step, and every
//! trial point is projected onto the box, so iterates always respect the bounds.

use crate::error::{check_finite, check_len, check_shape, CoreError, Result};
use nalgebra::{Matrix4, Vector4};
use std::f64::consts::PI;

/// `phi(r) = gamma exp(-alpha r^2) cos(pi r)` and its derivative in `r`, without the factor gamma.
#[inline]
fn phi_parts(r: f64, alpha: f64) -> (f64, f64) {
    let ex = (-alpha * r * r).exp();
    let (s, c) = (PI * r).sin_cos();
    (ex * c, ex * (-2.0 * alpha * r * c - PI * s))
}

/// `b(x; theta)` of the spatial response (SPEC section 1).
pub fn response(x: f64, theta: &[f64; 4]) -> f64 {
    let [gamma, xi, beta, alpha] = *theta;
    let (rp, rm) = (x / xi + beta, x / xi - beta);
    0.5 * gamma * (phi_parts(rp, alpha).0 + phi_parts(rm, alpha).0)
}

/// Residual and gradient row `(db/dgamma, db/dxi, db/dbeta, db/dalpha)` at `x`.
#[inline]
fn response_jac(x: f64, theta: &Vector4<f64>) -> (f64, Vector4<f64>) {
    let (gamma, xi, beta, alpha) = (theta[0], theta[1], theta[2], theta[3]);
    let (rp, rm) = (x / xi + beta, x / xi - beta);
    let (ep, dp) = phi_parts(rp, alpha);
    let (em, dm) = phi_parts(rm, alpha);
    let b = 0.5 * gamma * (ep + em);
    let jac = Vector4::new(
        0.5 * (ep + em),
        0.5 * gamma * (dp + dm) * (-x / (xi * xi)),
        0.5 * gamma * (dp - dm),
        -0.5 * gamma * (rp * rp * ep + rm * rm * em),
    );
    (b, jac)
}

fn cost(knots: &[f64], bin_width: f64, th: &Vector4<f64>) -> f64 {
    let arr = [th[0], th[1], th[2], th[3]];
    knots
        .iter()
        .enumerate()
        .map(|(k, &kv)| {
            let r = response(k as f64 * bin_width, &arr) - kv;
            r * r
        })
        .sum()
}

fn project(th: &Vector4<f64>, lo: &Vector4<f64>, hi: &Vector4<f64>) -> Vector4<f64> {
    Vector4::from_fn(|i, _| th[i].max(lo[i]).min(hi[i]))
}

/// One bounded LM run from `start`; returns the final point and cost (the cost may be non-finite only if it
/// was non-finite at the start and no finite point was found).
fn lm(
    knots: &[f64],
    bin_width: f64,
    start: Vector4<f64>,
    lo: &Vector4<f64>,
    hi: &Vector4<f64>,
) -> (Vector4<f64>, f64) {
    let mut th = project(&start, lo, hi);
    let mut c = cost(knots, bin_width, &th);
    let mut lambda = 1e-3;
    for _ in 0..500 {
        let mut jtj = Matrix4::<f64>::zeros();
        let mut g = Vector4::<f64>::zeros();
        for (k, &kv) in knots.iter().enumerate() {
            let (b, j) = response_jac(k as f64 * bin_width, &th);
            let r = b - kv;
            jtj += j * j.transpose();
            g += j * r;
        }
        if !jtj.iter().all(|v| v.is_finite()) || !g.iter().all(|v| v.is_finite()) {
            break;
        }
        let free: [bool; 4] = std::array::from_fn(|i| {
            !((th[i] <= lo[i] && g[i] > 0.0) || (th[i] >= hi[i] && g[i] < 0.0))
        });
        let mut accepted = false;
        let mut step_small = false;
        for _ in 0..40 {
            let mut a = jtj;
            let mut rhs = -g;
            for i in 0..4 {
                let dgi = jtj[(i, i)].max(1e-12 * (1.0 + jtj.diagonal().max()));
                a[(i, i)] += lambda * dgi;
            }
            for i in 0..4 {
                if !free[i] {
                    for j in 0..4 {
                        a[(i, j)] = 0.0;
                        a[(j, i)] = 0.0;
                    }
                    a[(i, i)] = 1.0;
                    rhs[i] = 0.0;
                }
            }
            let delta = match a.cholesky() {
                Some(ch) => ch.solve(&rhs),
                None => {
                    lambda *= 4.0;
                    continue;
                }
            };
            let trial = project(&(th + delta), lo, hi);
            let ct = cost(knots, bin_width, &trial);
            let moved = (trial - th).abs();
            step_small = (0..4).all(|i| moved[i] <= 1e-15 * (1.0 + th[i].abs()));
            if ct.is_finite() && (ct < c || !c.is_finite()) {
                let rel = (c - ct) / c.max(f64::MIN_POSITIVE);
                th = trial;
                c = ct;
                lambda = (lambda / 3.0).max(1e-15);
                accepted = true;
                // Converged: the cost no longer moves (relative 1e-12, well below scipy's ftol = 1e-8) or the
                // step is at rounding level.
                let tiny = (0..4).all(|i| moved[i] <= 1e-12 * (1e-3 + th[i].abs()));
                if rel < 1e-12 || tiny {
                    step_small = true;
                }
                break;
            }
            if step_small {
                break;
            }
            lambda *= 4.0;
            if lambda > 1e16 {
                break;
            }
        }
        if !accepted || step_small || c == 0.0 {
            break;
        }
    }
    (th, c)
}

/// Best bounded least-squares fit of `theta_S` over the start rows (`starts` row-major `(k, 4)`).
/// Returns `(theta, cost)`; the cost is `inf` (and theta the projected first start) only if no start ever
/// reached a finite cost. Never NaN.
pub fn fit_spatial(
    knots: &[f64],
    bin_width: f64,
    starts: &[f64],
    lower: &[f64],
    upper: &[f64],
) -> Result<([f64; 4], f64)> {
    check_finite("knots", knots, 1)?;
    if knots.is_empty() {
        return Err(CoreError::Dimension {
            name: "knots",
            expected: "(p,) with p >= 1".into(),
            got: "(0,)".into(),
        });
    }
    if !(bin_width.is_finite() && bin_width > 0.0) {
        return Err(CoreError::InvalidArgument {
            name: "bin_width",
            value: bin_width.to_string(),
            reason: "must be finite and > 0".into(),
        });
    }
    check_len("lower", lower.len(), 4)?;
    check_len("upper", upper.len(), 4)?;
    if starts.is_empty() || starts.len() % 4 != 0 {
        return Err(CoreError::Dimension {
            name: "starts",
            expected: "(k, 4) with k >= 1".into(),
            got: format!("{} values", starts.len()),
        });
    }
    check_shape("starts", starts.len(), starts.len() / 4, 4)?;
    check_finite("starts", starts, 4)?;
    for i in 0..4 {
        if lower[i].is_nan() || upper[i].is_nan() || lower[i] > upper[i] {
            return Err(CoreError::InvalidArgument {
                name: "lower/upper",
                value: format!("[{}, {}] at index {i}", lower[i], upper[i]),
                reason: "bounds must satisfy lower <= upper".into(),
            });
        }
    }
    // xi divides x: keep it away from zero even if the caller's box allows it.
    let lo = Vector4::new(
        lower[0],
        lower[1].max(f64::MIN_POSITIVE.sqrt()),
        lower[2],
        lower[3],
    );
    let hi = Vector4::from_column_slice(upper);
    if lo[1] > hi[1] {
        return Err(CoreError::InvalidArgument {
            name: "upper[1]",
            value: upper[1].to_string(),
            reason: "the width xi must be allowed to be > 0".into(),
        });
    }
    let mut best: Option<(Vector4<f64>, f64)> = None;
    let mut first: Option<Vector4<f64>> = None;
    for row in starts.chunks_exact(4) {
        let s = Vector4::from_column_slice(row);
        first.get_or_insert(project(&s, &lo, &hi));
        let (th, c) = lm(knots, bin_width, s, &lo, &hi);
        if c.is_finite() && th.iter().all(|v| v.is_finite()) && best.map_or(true, |(_, bc)| c < bc)
        {
            best = Some((th, c));
        }
    }
    let (th, c) = match best {
        Some(b) => b,
        None => (first.unwrap_or(lo), f64::INFINITY),
    };
    Ok(([th[0], th[1], th[2], th[3]], c))
}

/// The generalised least-squares fit of step 7: `theta_S` minimising `|W (b(theta) - knots)|^2` within the box,
/// from `start`, by Levenberg-Marquardt with the analytic Jacobian and each trial point clipped to the box (the
/// width kept at or above 1e-12). `w` is the whitener, row-major `(p, p)`. The rule, step for step, of the NumPy
/// reference `cdmpm.reference.whitened_fit`: damping `lam` from 1e-3, divided by 3 (at least 1e-12) after a step
/// that lowers the cost and multiplied by 4 after one that does not (by 10 when the damped system is singular),
/// until `lam >= 1e10`; at most `max_iter` accepted steps; stop when a step lowers the cost by at most 1e-12 of
/// it. Returns `(theta, cost)`.
pub fn fit_spatial_whitened(
    knots: &[f64],
    w: &[f64],
    bin_width: f64,
    start: &[f64],
    lower: &[f64],
    upper: &[f64],
    max_iter: usize,
) -> Result<([f64; 4], f64)> {
    let p = knots.len();
    check_finite("knots", knots, 1)?;
    check_shape("w", w.len(), p, p)?;
    check_finite("w", w, p.max(1))?;
    check_len("start", start.len(), 4)?;
    check_len("lower", lower.len(), 4)?;
    check_len("upper", upper.len(), 4)?;
    check_finite("start", start, 4)?;
    if !(bin_width.is_finite() && bin_width > 0.0) {
        return Err(CoreError::InvalidArgument {
            name: "bin_width",
            value: bin_width.to_string(),
            reason: "must be finite and > 0".into(),
        });
    }
    let (lo, hi) = (
        Vector4::from_column_slice(lower),
        Vector4::from_column_slice(upper),
    );
    let clip = |x: &Vector4<f64>| {
        let mut y = Vector4::from_fn(|i, _| x[i].max(lo[i]).min(hi[i]));
        y[1] = y[1].max(1e-12);
        y
    };
    // r = W (b - knots) and Jw = W J, with J the (p, 4) Jacobian of the knots.
    let evaluate = |x: &Vector4<f64>| {
        let mut d = vec![0.0; p];
        let mut jac = vec![Vector4::zeros(); p];
        for k in 0..p {
            let (b, j) = response_jac(k as f64 * bin_width, x);
            d[k] = b - knots[k];
            jac[k] = j;
        }
        let mut r = vec![0.0; p];
        let mut jw = vec![Vector4::zeros(); p];
        for i in 0..p {
            let row = &w[i * p..(i + 1) * p];
            let (mut ri, mut ji) = (0.0, Vector4::zeros());
            for k in 0..p {
                ri += row[k] * d[k];
                ji += row[k] * jac[k];
            }
            r[i] = ri;
            jw[i] = ji;
        }
        let cost: f64 = r.iter().map(|v| v * v).sum();
        (r, jw, cost)
    };
    let mut x = clip(&Vector4::from_column_slice(start));
    let (mut r, mut jw, mut cost) = evaluate(&x);
    let mut lam = 1e-3;
    for _ in 0..max_iter {
        let mut a = Matrix4::zeros();
        let mut g = Vector4::zeros();
        for (ri, ji) in r.iter().zip(&jw) {
            a += ji * ji.transpose();
            g += ji * *ri;
        }
        let mut improved = false;
        let mut done = false;
        while lam < 1e10 {
            let mut damped = a;
            for i in 0..4 {
                damped[(i, i)] += lam * a[(i, i)].max(1e-300);
            }
            let Some(step) = damped.lu().solve(&(-g)) else {
                lam *= 10.0;
                continue;
            };
            let xn = clip(&(x + step));
            let (rn, jn, cn) = evaluate(&xn);
            if cn < cost {
                done = cost - cn <= 1e-12 * cost.max(1e-300);
                (x, r, jw, cost, improved) = (xn, rn, jn, cn, true);
                lam = (lam / 3.0).max(1e-12);
                break;
            }
            lam *= 4.0;
        }
        if !improved || done {
            break;
        }
    }
    Ok(([x[0], x[1], x[2], x[3]], cost))
}

#[cfg(test)]
mod tests {
    use super::*;

    const TRUE: [f64; 4] = [0.38, 269.0, 0.10, 1.5];
    const BW: f64 = 20.8398;

    fn knots(theta: &[f64; 4], p: usize) -> Vec<f64> {
        (0..p).map(|k| response(k as f64 * BW, theta)).collect()
    }

    #[test]
    fn recovers_paper_theta_from_exact_knots() {
        let kn = knots(&TRUE, 30);
        let (th, c) = fit_spatial(
            &kn,
            BW,
            &[0.3, 200.0, 0.2, 4.0],
            &[1e-6, 1.0, 0.0, 0.0],
            &[10.0, 5000.0, 1.0, 50.0],
        )
        .unwrap(); // ok: test
        assert!(c < 1e-20, "cost {c}");
        for i in 0..4 {
            assert!(
                (th[i] - TRUE[i]).abs() < 1e-6 * (1.0 + TRUE[i].abs()),
                "{th:?}"
            );
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let th = Vector4::new(0.4, 250.0, 0.15, 2.0);
        for &x in &[0.0, 37.0, 210.0, 500.0] {
            let (_, j) = response_jac(x, &th);
            for i in 0..4 {
                let hstep = 1e-6 * (1.0 + th[i].abs());
                let (mut tp, mut tm) = (th, th);
                tp[i] += hstep;
                tm[i] -= hstep;
                let fd = (response(x, &[tp[0], tp[1], tp[2], tp[3]])
                    - response(x, &[tm[0], tm[1], tm[2], tm[3]]))
                    / (2.0 * hstep);
                assert!(
                    (fd - j[i]).abs() < 1e-6 * (1.0 + fd.abs()),
                    "x={x} i={i}: {fd} vs {}",
                    j[i]
                );
            }
        }
    }

    #[test]
    fn respects_bounds_and_never_nan() {
        let kn = knots(&TRUE, 30);
        let (th, c) = fit_spatial(
            &kn,
            BW,
            &[0.3, 200.0, 0.2, 4.0, 1e3, 1e4, 5.0, 1e3],
            &[0.0, 1.0, 0.0, 2.0],
            &[0.3, 300.0, 0.05, 50.0],
        )
        .unwrap(); // ok: test
        assert!(c.is_finite());
        assert!(th[0] <= 0.3 && th[2] <= 0.05 && th[3] >= 2.0);
        assert!(matches!(
            fit_spatial(&kn, BW, &[1.0, 2.0, 3.0], &[0.0; 4], &[1.0; 4]),
            Err(CoreError::Dimension { .. })
        ));
        assert!(matches!(
            fit_spatial(&kn, -1.0, &[1.0; 4], &[0.0; 4], &[1.0; 4]),
            Err(CoreError::InvalidArgument { .. })
        ));
    }
}
