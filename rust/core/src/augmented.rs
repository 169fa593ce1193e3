//! Stage 3 of the banded QP path ([`crate::qp`]), its fallback: the augmented Lagrangian
//! `phi(x) = x^T P x / 2 + q^T x + (rho / 2) sum_i dist(a_i x + y_i / rho, [lo_i, hi_i])^2`, minimised by
//! semismooth Newton steps with an exact line search, then the multiplier update
//! `y = rho (z - clip(z, lo, hi))`. Globally convergent and slower; it finishes 76 of the 2,000 steps of issue
//! 11's reproduction (the polish's multipliers of a wrong sign on a degenerate vertex, docs/mpc.md).

// Loops over several arrays by one row/entry counter, on purpose (as in `kernels`).
#![allow(clippy::needless_range_loop)]

use crate::qp::{max_abs, BandedQp};

/// What [`minimise`] reached.
#[derive(Debug, Clone, PartialEq)]
pub struct Minimised {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub certified: bool,
    pub newton_steps: usize,
}

/// The distance-to-box residual `psi(z) = max(z - hi, 0) + min(z - lo, 0)`.
fn psi(z: f64, lo: f64, hi: f64) -> f64 {
    (z - hi).max(0.0) + (z - lo).min(0.0)
}

fn outside(z: f64, lo: f64, hi: f64) -> bool {
    z > hi || z < lo
}

/// Minimise from `(x, y)` within `max_newton` Newton steps; certified by the same KKT check as the other stages.
#[allow(clippy::too_many_arguments)]
pub(crate) fn minimise(
    qp: &BandedQp,
    q: &[f64],
    lo: &[f64],
    hi: &[f64],
    mut x: Vec<f64>,
    mut y: Vec<f64>,
    max_newton: usize,
    feas_tol: f64,
) -> Minimised {
    let (n, r, rho) = (qp.n(), qp.n_rows(), qp.rho());
    let gscale = 1.0 + max_abs(q);
    let mut newton = 0;
    let mut ax = vec![0.0; r];
    qp.a_mul(&x, &mut ax);
    let (mut z, mut ps, mut w) = (vec![0.0; r], vec![0.0; r], vec![0.0; r]);
    let (mut grad, mut tmp, mut d) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut out = vec![false; r];
    let done = |x, y, certified, newton_steps| Minimised {
        x,
        y,
        certified,
        newton_steps,
    };
    while newton < max_newton {
        let shift: Vec<f64> = y.iter().map(|v| v / rho).collect();
        while newton < max_newton {
            for i in 0..r {
                z[i] = ax[i] + shift[i];
                ps[i] = psi(z[i], lo[i], hi[i]);
                out[i] = ps[i] != 0.0;
            }
            qp.p_mul(&x, &mut grad);
            qp.at_mul(&ps, &mut tmp);
            for k in 0..n {
                grad[k] += q[k] + rho * tmp[k];
            }
            if max_abs(&grad) <= 1e-13 * gscale {
                break;
            }
            d.copy_from_slice(&grad);
            if qp.penalty_solve(&out, &mut d).is_err() {
                return done(x, y, false, newton);
            }
            d.iter_mut().for_each(|v| *v = -*v);
            newton += 1;
            qp.a_mul(&d, &mut w);
            if (0..r).all(|i| outside(z[i] + w[i], lo[i], hi[i]) == out[i]) {
                // The full step keeps the same rows outside: phi is the quadratic the step minimised on that
                // piece, so x + d is its exact minimiser (and, phi being convex, the global one).
                for k in 0..n {
                    x[k] += d[k];
                }
                for i in 0..r {
                    ax[i] += w[i];
                }
                break;
            }
            qp.p_mul(&d, &mut tmp);
            let slope0: f64 = d.iter().zip(&grad).map(|(a, b)| a * b).sum();
            let curv: f64 = d.iter().zip(&tmp).map(|(a, b)| a * b).sum();
            let tau = line_search(slope0, curv, &z, &w, lo, hi, rho);
            for k in 0..n {
                x[k] += tau * d[k];
            }
            for i in 0..r {
                ax[i] += tau * w[i];
            }
        }
        for i in 0..r {
            y[i] = rho * psi(ax[i] + shift[i], lo[i], hi[i]);
        }
        if qp.certified(&x, &y, q, &ax, lo, hi, feas_tol) {
            return done(x, y, true, newton);
        }
    }
    done(x, y, false, newton)
}

/// Exact minimiser `tau >= 0` of `phi(x + tau d)`, a piecewise quadratic along the Newton direction.
///
/// `phi'(tau) = slope0 + curv tau + rho sum_i w_i [psi_i(z_i + tau w_i) - psi_i(z_i)]`: piecewise linear and
/// nondecreasing, so the root follows from walking the sorted breakpoints (where a row crosses one of its
/// bounds). `slope0` already holds `rho w^T psi(z)`.
pub(crate) fn line_search(
    slope0: f64,
    curv: f64,
    z: &[f64],
    w: &[f64],
    lo: &[f64],
    hi: &[f64],
    rho: f64,
) -> f64 {
    if slope0 >= 0.0 {
        return 0.0;
    }
    // Slope of phi' at tau = 0+: rows outside (or leaving) the box along w contribute rho w^2. Breakpoints: a
    // row outside moving in becomes free at the bound it crosses; a free row becomes outside at the bound it
    // reaches; a row may cross both (from above hi to below lo): free at t_hi, outside at t_lo.
    let mut slope = curv;
    let mut bps: Vec<(f64, f64)> = Vec::new();
    for i in 0..z.len() {
        let (zi, wi) = (z[i], w[i]);
        if wi == 0.0 {
            continue;
        }
        let out0 =
            zi > hi[i] || (zi == hi[i] && wi > 0.0) || zi < lo[i] || (zi == lo[i] && wi < 0.0);
        let rw2 = rho * wi * wi;
        if out0 {
            slope += rw2;
        }
        let t_hi = (hi[i] - zi) / wi;
        let t_lo = (lo[i] - zi) / wi;
        // Moving up: enters the box at t_lo and leaves it at t_hi; moving down the other way round.
        let (t_in, t_out) = if wi > 0.0 { (t_lo, t_hi) } else { (t_hi, t_lo) };
        if t_in > 0.0 && t_in.is_finite() {
            bps.push((t_in, -rw2));
        }
        if t_out > 0.0 && t_out.is_finite() {
            bps.push((t_out, rw2));
        }
    }
    bps.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Walk the segments: phi' at the segment's start and its slope; the root lies in the first segment whose end
    // has phi' >= 0 (the last segment is unbounded).
    let (mut start, mut dphi) = (0.0, slope0);
    for &(t, dl) in &bps {
        let end = dphi + slope * (t - start);
        if end >= 0.0 {
            break;
        }
        start = t;
        dphi = end;
        slope += dl;
    }
    start - dphi / slope.max(1e-300)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// phi' along tau by brute force, for the line search's check.
    fn dphi(tau: f64, slope0: f64, curv: f64, z: &[f64], w: &[f64], lo: &[f64], hi: &[f64]) -> f64 {
        let rho = 2.0;
        slope0
            + curv * tau
            + rho
                * (0..z.len())
                    .map(|i| {
                        w[i] * (psi(z[i] + tau * w[i], lo[i], hi[i]) - psi(z[i], lo[i], hi[i]))
                    })
                    .sum::<f64>()
    }

    #[test]
    fn the_line_search_finds_the_root_of_the_piecewise_linear_slope() {
        let z = [2.0, -0.5, 0.3, -3.0, 0.0];
        let w = [-1.0, 0.7, 2.0, 4.0, 0.0];
        let lo = [-1.0, -1.0, -1.0, -1.0, -1.0];
        let hi = [1.0, 1.0, 1.0, 1.0, 1.0];
        for &(slope0, curv) in &[(-3.0, 0.5), (-20.0, 0.1), (-0.01, 1.0), (-50.0, 0.0)] {
            let tau = line_search(slope0, curv, &z, &w, &lo, &hi, 2.0);
            assert!(tau > 0.0);
            assert!(
                dphi(tau, slope0, curv, &z, &w, &lo, &hi).abs() < 1e-9,
                "{slope0} {curv}: {tau}"
            );
        }
        assert_eq!(line_search(1.0, 1.0, &z, &w, &lo, &hi, 2.0), 0.0);
    }
}
