//! The regularised least-squares solve of both alternating steps: `x = (gram + penalty)^{-1} rhs` by Cholesky,
//! with a symmetric-eigendecomposition pseudo-inverse as the fall-back, and the condition number of
//! `gram + penalty` as the ratio of its extreme eigenvalues (computed exactly: the systems are at most a few
//! hundred unknowns, `L = na + nb + 1` or `p`).

use crate::error::{check_finite, check_len, check_shape, CoreError, Result};
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

/// Solution and diagnostics of [`solve_regularised`].
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    pub x: Vec<f64>,
    /// `lambda_max / lambda_min` of `gram + penalty`; `inf` when `lambda_min <= 0`.
    pub condition: f64,
    /// True when Cholesky failed and the pseudo-inverse was used.
    pub used_fallback: bool,
}

/// `x = (gram + penalty)^{-1} rhs`; `gram` and `penalty` row-major `(l, l)`, symmetric (the lower triangle is read).
pub fn solve_regularised(gram: &[f64], rhs: &[f64], penalty: &[f64]) -> Result<Solution> {
    solve_regularised_with(gram, rhs, penalty, true)
}

/// [`solve_regularised`]; with `condition == false` the eigendecomposition is skipped when Cholesky succeeds
/// (the condition number is then NaN). The fall-back still uses it.
pub fn solve_regularised_with(
    gram: &[f64],
    rhs: &[f64],
    penalty: &[f64],
    condition: bool,
) -> Result<Solution> {
    let l = rhs.len();
    check_shape("gram", gram.len(), l, l)?;
    check_shape("penalty", penalty.len(), l, l)?;
    check_finite("gram", gram, l)?;
    check_finite("rhs", rhs, 1)?;
    check_finite("penalty", penalty, l)?;
    check_len("rhs", rhs.len(), l)?;
    if l == 0 {
        return Ok(Solution {
            x: Vec::new(),
            condition: 1.0,
            used_fallback: false,
        });
    }
    // Symmetrise from the lower triangle so both factorisations see the same matrix.
    let a = Mat::from_fn(l, l, |r, c| {
        let (r, c) = if r >= c { (r, c) } else { (c, r) };
        gram[r * l + c] + penalty[r * l + c]
    });
    let b = Mat::from_fn(l, 1, |r, _| rhs[r]);

    let mut used_fallback = false;
    let mut x: Option<Vec<f64>> = match a.llt(Side::Lower) {
        Ok(llt) => {
            let sol = llt.solve(&b);
            let v: Vec<f64> = (0..l).map(|r| sol[(r, 0)]).collect();
            v.iter().all(|t| t.is_finite()).then_some(v)
        }
        Err(_) => None,
    };
    if !condition {
        if let Some(x) = x {
            return Ok(Solution {
                x,
                condition: f64::NAN,
                used_fallback: false,
            });
        }
    }
    let eig = a
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| CoreError::Singular {
            name: "gram + penalty",
            reason: format!("eigendecomposition did not converge ({e:?})"),
        })?;
    let s: Vec<f64> = (0..l).map(|k| eig.S()[k]).collect();
    if x.is_none() {
        used_fallback = true;
        let u = eig.U();
        let smax = s.iter().fold(0.0f64, |acc, v| acc.max(v.abs()));
        let cut = smax * (l as f64) * f64::EPSILON;
        let mut out = vec![0.0; l];
        for k in 0..l {
            if s[k].abs() > cut {
                let proj: f64 = (0..l).map(|r| u[(r, k)] * rhs[r]).sum::<f64>() / s[k];
                for (r, o) in out.iter_mut().enumerate() {
                    *o += u[(r, k)] * proj;
                }
            }
        }
        if !out.iter().all(|t| t.is_finite()) {
            return Err(CoreError::Singular {
                name: "gram + penalty",
                reason: "the pseudo-inverse solution is not finite".into(),
            });
        }
        x = Some(out);
    }
    let (lo, hi) = (s[0], s[l - 1]);
    let condition = if lo > 0.0 { hi / lo } else { f64::INFINITY };
    Ok(Solution {
        x: x.unwrap_or_default(),
        condition,
        used_fallback,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn solves_spd_system() {
        let gram = [4.0, 1.0, 1.0, 3.0];
        let pen = [0.0, 0.0, 0.0, 0.0];
        let sol = solve_regularised(&gram, &[1.0, 2.0], &pen).unwrap(); // ok: test
        assert!((sol.x[0] - 1.0 / 11.0).abs() < 1e-14 && (sol.x[1] - 7.0 / 11.0).abs() < 1e-14);
        let (l1, l2) = ((7.0 - 5f64.sqrt()) / 2.0, (7.0 + 5f64.sqrt()) / 2.0);
        assert!((sol.condition - l2 / l1).abs() < 1e-12);
        assert!(!sol.used_fallback);
    }

    #[test]
    fn without_condition_number() {
        let gram = [4.0, 1.0, 1.0, 3.0];
        let full = solve_regularised(&gram, &[1.0, 2.0], &[0.0; 4]).unwrap(); // ok: test
        let fast = solve_regularised_with(&gram, &[1.0, 2.0], &[0.0; 4], false).unwrap(); // ok: test
        assert_eq!(full.x, fast.x);
        assert!(fast.condition.is_nan() && !fast.used_fallback);
        // Singular: the fall-back runs (and reports its condition number) either way.
        let sing = solve_regularised_with(&[1.0; 4], &[2.0, 2.0], &[0.0; 4], false).unwrap(); // ok: test
        assert!(sing.used_fallback);
        assert!((sing.x[0] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn singular_falls_back_to_pseudo_inverse() {
        let gram = [1.0, 1.0, 1.0, 1.0];
        let sol = solve_regularised(&gram, &[2.0, 2.0], &[0.0; 4]).unwrap(); // ok: test
        assert!(sol.used_fallback);
        assert!((sol.x[0] - 1.0).abs() < 1e-12 && (sol.x[1] - 1.0).abs() < 1e-12);
        assert!(sol.condition.is_infinite() || sol.condition > 1e15);
    }

    #[test]
    fn errors() {
        assert!(matches!(
            solve_regularised(&[1.0; 3], &[1.0, 1.0], &[0.0; 4]),
            Err(CoreError::Dimension { name: "gram", .. })
        ));
        assert!(matches!(
            solve_regularised(&[1.0, 0.0, 0.0, f64::INFINITY], &[1.0, 1.0], &[0.0; 4]),
            Err(CoreError::NotFinite { name: "gram", .. })
        ));
    }
}
