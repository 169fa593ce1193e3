//! Linear filters along time: `lfilter` (scipy.signal.lfilter semantics, zero initial state) and the FIR/AR
//! polynomial filters of the identification steps, applied to channel-major signals over runs of times.

use crate::error::{check_finite, check_shape, CoreError, Result};

/// `y = (num(q^-1) / den(q^-1)) x` along time for each column of the row-major `(t_len, k)` array `x`,
/// zero initial state, `den` normalised by `den[0]` (as `scipy.signal.lfilter(num, den, x, axis=0)`).
pub fn lfilter(num: &[f64], den: &[f64], x: &[f64], t_len: usize, k: usize) -> Result<Vec<f64>> {
    check_shape("x", x.len(), t_len, k)?;
    if num.is_empty() {
        return Err(CoreError::Dimension {
            name: "num",
            expected: "at least one coefficient".into(),
            got: "(0,)".into(),
        });
    }
    if den.is_empty() {
        return Err(CoreError::Dimension {
            name: "den",
            expected: "at least one coefficient".into(),
            got: "(0,)".into(),
        });
    }
    check_finite("num", num, 1)?;
    check_finite("den", den, 1)?;
    check_finite("x", x, k)?;
    let d0 = den[0];
    if d0 == 0.0 {
        return Err(CoreError::InvalidArgument {
            name: "den[0]",
            value: d0.to_string(),
            reason: "the leading denominator coefficient must be non-zero".into(),
        });
    }
    let b: Vec<f64> = num.iter().map(|v| v / d0).collect();
    let a: Vec<f64> = den.iter().map(|v| v / d0).collect();
    let mut y = vec![0.0; t_len * k];
    if k == 0 {
        return Ok(y);
    }
    // Direct form, vectorised across columns: y(t) = sum_j b_j x(t-j) - sum_{j>=1} a_j y(t-j).
    for t in 0..t_len {
        let (past, rest) = y.split_at_mut(t * k);
        let yt = &mut rest[..k];
        for (j, &bj) in b.iter().enumerate().take(t + 1) {
            if bj != 0.0 {
                let xs = &x[(t - j) * k..(t - j + 1) * k];
                for (o, v) in yt.iter_mut().zip(xs) {
                    *o += bj * v;
                }
            }
        }
        for (j, &aj) in a.iter().enumerate().skip(1).take(t) {
            if aj != 0.0 {
                let ys = &past[(t - j) * k..(t - j + 1) * k];
                for (o, v) in yt.iter_mut().zip(ys) {
                    *o -= aj * v;
                }
            }
        }
    }
    Ok(y)
}

/// A FIR filter `out[s] = sum_j coef[j] x[s + off - j]`, prepared once for many channels and runs.
pub(crate) struct Fir {
    coefs: Vec<f64>,
    /// Window start of tap `j` relative to `off - back`: `back - j`.
    rel: Vec<usize>,
    back: usize,
}

impl Fir {
    /// `sum_j coef[j] q^-j`.
    pub(crate) fn new(coef: &[f64]) -> Fir {
        let back = coef.len().saturating_sub(1);
        Fir {
            coefs: coef.to_vec(),
            rel: (0..coef.len()).map(|j| back - j).collect(),
            back,
        }
    }
    /// The monic `1 + coef_1 q^-1 + ...`.
    pub(crate) fn monic(coef: &[f64]) -> Fir {
        let mut all = Vec::with_capacity(coef.len() + 1);
        all.push(1.0);
        all.extend_from_slice(coef);
        Fir::new(&all)
    }
    /// `out[s] = sum_j coef[j] x[s + off - j]` for `s < out.len()` (`off >= back`).
    #[inline]
    pub(crate) fn apply(&self, x: &[f64], off: usize, out: &mut [f64]) {
        crate::kernels::combine(out, &self.coefs, &self.rel, &x[off - self.back..], false);
    }
}

/// `out[s] = x[s + off] + sum_{k=1..} coef[k-1] x[s + off - k]` for `s < out.len()`: the monic polynomial
/// `1 + coef_1 q^-1 + ...` applied to a contiguous series (`off >= coef.len()`).
#[cfg(test)]
pub(crate) fn monic_fir(coef: &[f64], x: &[f64], off: usize, out: &mut [f64]) {
    Fir::monic(coef).apply(x, off, out)
}

/// `out[s] = sum_{j} coef[j] x[s + off - j]` for `s < out.len()` (`off + 1 >= coef.len()`).
#[cfg(test)]
pub(crate) fn fir(coef: &[f64], x: &[f64], off: usize, out: &mut [f64]) {
    if coef.is_empty() {
        out.iter_mut().for_each(|v| *v = 0.0);
        return;
    }
    Fir::new(coef).apply(x, off, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lfilter_first_order_and_fir() {
        // y(t) = x(t) + 0.5 y(t-1) on an impulse: 1, 0.5, 0.25 ...; two columns, the second scaled.
        let x = [1.0, 2.0, 0.0, 0.0, 0.0, 0.0];
        let y = lfilter(&[2.0], &[2.0, -1.0], &x, 3, 2).unwrap(); // ok: test
        assert_eq!(y, vec![1.0, 2.0, 0.5, 1.0, 0.25, 0.5]);
        let y = lfilter(&[1.0, -1.0, 0.5], &[1.0], &[1.0, 0.0, 0.0, 0.0], 4, 1).unwrap(); // ok: test
        assert_eq!(y, vec![1.0, -1.0, 0.5, 0.0]);
    }

    #[test]
    fn lfilter_errors() {
        assert!(matches!(
            lfilter(&[1.0], &[0.0, 1.0], &[1.0], 1, 1),
            Err(CoreError::InvalidArgument { .. })
        ));
        assert!(matches!(
            lfilter(&[1.0], &[], &[1.0], 1, 1),
            Err(CoreError::Dimension { name: "den", .. })
        ));
        assert!(matches!(
            lfilter(&[1.0], &[1.0], &[1.0, 2.0], 1, 1),
            Err(CoreError::Dimension { name: "x", .. })
        ));
        assert!(matches!(
            lfilter(&[1.0], &[1.0], &[f64::NAN], 1, 1),
            Err(CoreError::NotFinite { name: "x", .. })
        ));
    }

    #[test]
    fn polynomial_helpers() {
        let x: Vec<f64> = (0..10).map(|v| v as f64 * v as f64).collect();
        let mut out = vec![0.0; 4];
        monic_fir(&[0.5, -0.25], &x, 3, &mut out);
        for s in 0..4 {
            let t = s + 3;
            assert_eq!(out[s], x[t] + 0.5 * x[t - 1] - 0.25 * x[t - 2]);
        }
        fir(&[1.0, 2.0, 3.0], &x, 2, &mut out);
        for s in 0..4 {
            let t = s + 2;
            assert_eq!(out[s], x[t] + 2.0 * x[t - 1] + 3.0 * x[t - 2]);
        }
    }
}
