//! Sums over a window's residuals `e` and input mapped to the bins `v`, both row-major `(T, m)` (scans by bins):
//! the bins' lag products that the rows' correlation factor and the feedback test's null sigma use, and the
//! feedback test's sums of residuals against the later input, and the AR prefilter of the first-lag share
//! (`share_prefilter`, from the scans' lagged dot products). Each is one pass over the data, the bins in the
//! inner loop (so it vectorises), with per-lag partial sums reduced in a fixed order.

use crate::error::{check_finite, check_shape, CoreError, Result};
use crate::kernels::dots;

/// Bins per block of `cross_sums`' lanes: the shifts' partial sums of a block stay in L1 while the scans pass.
const BLOCK: usize = 256;

/// `out[s] = sum_i (sum_t e[t,i] e[t,i+s]) (sum_t v[t,i] v[t,i+s])` for the bin lags `s = 0 ..=
/// min(max_lag, m - 1)` (empty when there is no scan or no bin).
pub fn lag_products(
    e: &[f64],
    v: &[f64],
    t_len: usize,
    m: usize,
    max_lag: usize,
) -> Result<Vec<f64>> {
    check_shape("e", e.len(), t_len, m)?;
    check_shape("v", v.len(), t_len, m)?;
    if t_len == 0 || m == 0 {
        return Ok(Vec::new());
    }
    let lags = max_lag.min(m - 1) + 1;
    // se[s][i] = sum_t e[t,i] e[t,i+s] (and sv likewise), for i < m - s.
    let mut se = vec![0.0; lags * m];
    let mut sv = vec![0.0; lags * m];
    for (et, vt) in e.chunks_exact(m).zip(v.chunks_exact(m)) {
        for s in 0..lags {
            let n = m - s;
            let (ae, av) = (&mut se[s * m..s * m + n], &mut sv[s * m..s * m + n]);
            for (i, (acc_e, acc_v)) in ae.iter_mut().zip(av.iter_mut()).enumerate() {
                *acc_e += et[i] * et[i + s];
                *acc_v += vt[i] * vt[i + s];
            }
        }
    }
    Ok((0..lags)
        .map(|s| {
            let n = m - s;
            se[s * m..s * m + n]
                .iter()
                .zip(&sv[s * m..s * m + n])
                .map(|(a, b)| a * b)
                .sum()
        })
        .collect())
}

/// `out[k - 1] = sum_{t, i} e[t, i] v[t + k, i]` for the scan lags `k = 1 ..= max_shift` (0 where `k >= T`).
pub fn cross_sums(
    e: &[f64],
    v: &[f64],
    t_len: usize,
    m: usize,
    max_shift: usize,
) -> Result<Vec<f64>> {
    check_shape("e", e.len(), t_len, m)?;
    check_shape("v", v.len(), t_len, m)?;
    let mut out = vec![0.0; max_shift];
    if m == 0 {
        return Ok(out);
    }
    // lanes[k - 1][i] = sum_t e[t, i] v[t + k, i], t in turn; all shifts in one pass over blocks of bins.
    let mut lanes = vec![0.0; max_shift * m];
    for i0 in (0..m).step_by(BLOCK) {
        let i1 = (i0 + BLOCK).min(m);
        for t in 0..t_len {
            let et = &e[t * m + i0..t * m + i1];
            for k in 1..=max_shift.min(t_len - 1 - t) {
                let vt = &v[(t + k) * m + i0..(t + k) * m + i1];
                let lane = &mut lanes[(k - 1) * m + i0..(k - 1) * m + i1];
                for (l, (x, y)) in lane.iter_mut().zip(et.iter().zip(vt)) {
                    *l += x * y;
                }
            }
        }
    }
    for (o, lane) in out.iter_mut().zip(lanes.chunks_exact(m)) {
        *o = lane.iter().sum();
    }
    Ok(out)
}

/// The AR(`na`) coefficients `a` (`A = 1 + a_1 q^-1 + ...`) of `r = y - h / (1 - f q^-1) v(t - delay)` by
/// least squares pooled over the bins at the scans `times` (each with its `na` lags inside the window): the
/// share prefilter of `identify(share_prefilter="refit")`. `y` and `v` are row-major `(t_len, m)`; NaN in `y`
/// reads as 0 (a missing scan), `v` must be finite. The filter runs from zero state at `t = delay`.
///
/// The normal equations need only the scans' lagged dot products `P_l(s) = r(s) . r(s + l)`, `l = 0..=na`
/// (`O(na t_len m)`): `M[j, k] = sum_t P_|k-j|(t - max(j, k))`, `rhs[k] = sum_t P_k(t - k)`, `a = -M^-1 rhs`,
/// solved by Gaussian elimination with partial pivoting. `None` when `na` is 0, `times` is empty, or a pivot
/// is exactly zero (numpy's `LinAlgError`) or the solution is not finite.
#[allow(clippy::too_many_arguments)]
pub fn share_prefilter(
    y: &[f64],
    v: &[f64],
    t_len: usize,
    m: usize,
    h: f64,
    f: f64,
    delay: usize,
    na: usize,
    times: &[usize],
) -> Result<Option<Vec<f64>>> {
    check_shape("y", y.len(), t_len, m)?;
    check_shape("v", v.len(), t_len, m)?;
    check_finite("v", v, m)?;
    check_finite("h", &[h], 1)?;
    check_finite("f", &[f], 1)?;
    if delay < 1 || delay >= t_len.max(1) {
        return Err(CoreError::InvalidArgument {
            name: "delay",
            value: delay.to_string(),
            reason: format!("must be in [1, {}) (the window's scans)", t_len.max(1)),
        });
    }
    if let Some(&t) = times.iter().find(|&&t| t < na || t >= t_len) {
        return Err(CoreError::InvalidArgument {
            name: "times",
            value: t.to_string(),
            reason: format!("every time must be in [na, t_len) = [{na}, {t_len})"),
        });
    }
    if na == 0 || times.is_empty() {
        return Ok(None);
    }
    // r = y - z(t - delay), z(s) = h v(s) + f z(s - 1): row-major, the bins in the inner loop.
    let mut r: Vec<f64> = y
        .iter()
        .map(|&x| if x.is_nan() { 0.0 } else { x })
        .collect();
    let mut z = vec![0.0; m];
    for t in delay..t_len {
        let vs = &v[(t - delay) * m..(t - delay + 1) * m];
        let rt = &mut r[t * m..(t + 1) * m];
        for ((zi, &vi), ri) in z.iter_mut().zip(vs).zip(rt.iter_mut()) {
            *zi = h * vi + f * *zi;
            *ri -= *zi;
        }
    }
    // lagged[l][s] = r(s) . r(s + l): all lags of one scan per call (the kernel shares each load of r(s)).
    let mut lagged = vec![0.0; (na + 1) * t_len];
    let mut starts = Vec::with_capacity(na + 1);
    let mut out = vec![0.0; na + 1];
    for s in 0..t_len {
        let lags = na.min(t_len - 1 - s) + 1;
        starts.clear();
        starts.extend((0..lags).map(|l| (s + l) * m));
        dots(&r[s * m..(s + 1) * m], &r, &starts, &mut out[..lags], false);
        for (l, &o) in out[..lags].iter().enumerate() {
            lagged[l * t_len + s] = o;
        }
    }
    // big[l][k] = sum_t lagged[l][t - k].
    let np1 = na + 1;
    let mut big = vec![0.0; np1 * np1];
    for l in 0..np1 {
        let row = &lagged[l * t_len..(l + 1) * t_len];
        for k in 0..np1 {
            big[l * np1 + k] = times.iter().map(|&t| row[t - k]).sum();
        }
    }
    let mut mat = vec![0.0; na * na];
    let mut rhs = vec![0.0; na];
    for j in 1..=na {
        for k in 1..=na {
            mat[(j - 1) * na + k - 1] = big[j.abs_diff(k) * np1 + j.max(k)];
        }
        rhs[j - 1] = -big[j * np1 + j];
    }
    Ok(gauss_solve(&mut mat, &mut rhs, na).then_some(rhs))
}

/// Solve `mat x = rhs` in place (`rhs` becomes `x`) by Gaussian elimination with partial pivoting; false if a
/// pivot is exactly zero or the solution is not finite.
fn gauss_solve(mat: &mut [f64], rhs: &mut [f64], n: usize) -> bool {
    for col in 0..n {
        let piv = (col..n)
            .max_by(|&a, &b| mat[a * n + col].abs().total_cmp(&mat[b * n + col].abs()))
            .unwrap_or(col);
        if mat[piv * n + col] == 0.0 {
            return false;
        }
        if piv != col {
            for k in 0..n {
                mat.swap(col * n + k, piv * n + k);
            }
            rhs.swap(col, piv);
        }
        let d = mat[col * n + col];
        for row in col + 1..n {
            let factor = mat[row * n + col] / d;
            if factor != 0.0 {
                for k in col..n {
                    mat[row * n + k] -= factor * mat[col * n + k];
                }
                rhs[row] -= factor * rhs[col];
            }
        }
    }
    for col in (0..n).rev() {
        let mut acc = rhs[col];
        for k in col + 1..n {
            acc -= mat[col * n + k] * rhs[k];
        }
        rhs[col] = acc / mat[col * n + col];
    }
    rhs.iter().all(|x| x.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(t_len: usize, m: usize, seed: u64) -> Vec<f64> {
        (0..t_len * m)
            .map(|k| (((k as u64 + 1) * (seed * 2654435761 + 97)) % 1009) as f64 / 504.5 - 1.0)
            .collect()
    }

    #[test]
    fn lag_products_and_cross_sums_match_the_definitions() {
        let (t_len, m) = (7, 5);
        let (e, v) = (data(t_len, m, 1), data(t_len, m, 2));
        let got = lag_products(&e, &v, t_len, m, 9).unwrap(); // ok: test
        assert_eq!(got.len(), m);
        for (s, g) in got.iter().enumerate() {
            let mut want = 0.0;
            for i in 0..m - s {
                let ce: f64 = (0..t_len).map(|t| e[t * m + i] * e[t * m + i + s]).sum();
                let cv: f64 = (0..t_len).map(|t| v[t * m + i] * v[t * m + i + s]).sum();
                want += ce * cv;
            }
            assert!(
                (g - want).abs() <= 1e-12 * want.abs().max(1.0),
                "lag {s}: {g} vs {want}"
            );
        }
        let cross = cross_sums(&e, &v, t_len, m, 8).unwrap(); // ok: test
        for (k, c) in (1..=8).zip(&cross) {
            let want: f64 = (0..t_len.saturating_sub(k))
                .flat_map(|t| (0..m).map(move |i| (t, i)))
                .map(|(t, i)| e[t * m + i] * v[(t + k) * m + i])
                .sum();
            assert!((c - want).abs() <= 1e-12 * want.abs().max(1.0), "shift {k}");
        }
        assert!(lag_products(&e, &v[1..], t_len, m, 3).is_err());
        assert!(lag_products(&[], &[], 0, m, 3).unwrap().is_empty()); // ok: test
        assert_eq!(cross_sums(&[], &[], 0, m, 3).unwrap(), vec![0.0; 3]); // ok: test
    }

    #[test]
    fn cross_sums_in_one_pass_give_the_bits_of_one_pass_per_shift() {
        // Blocks of bins and all shifts per scan: each lane still adds its scans in turn.
        for (t_len, m) in [(9, 5), (40, 600), (3, 300)] {
            let (e, v) = (data(t_len, m, 3), data(t_len, m, 4));
            let got = cross_sums(&e, &v, t_len, m, 5).unwrap(); // ok: test
            for (k, g) in (1..=5).zip(&got) {
                let mut lane = vec![0.0; m];
                for t in 0..t_len.saturating_sub(k) {
                    for i in 0..m {
                        lane[i] += e[t * m + i] * v[(t + k) * m + i];
                    }
                }
                assert_eq!(
                    g.to_bits(),
                    lane.iter().sum::<f64>().to_bits(),
                    "T {t_len}, m {m}, shift {k}"
                );
            }
        }
    }

    /// The output less the first-order response, and its AR(2) generator, on a window with a NaN scan.
    /// The first-order response `h / (1 - f q^-1) v(t - delay)` of the tests' windows, row-major `(t_len, m)`.
    const RESPONSE: (f64, f64, usize) = (0.3, 0.7, 2);
    fn response(v: &[f64], t_len: usize, m: usize) -> Vec<f64> {
        let (h, f, delay) = RESPONSE;
        let mut out = vec![0.0; t_len * m];
        let mut z = vec![0.0; m];
        for t in delay..t_len {
            for i in 0..m {
                z[i] = h * v[(t - delay) * m + i] + f * z[i];
                out[t * m + i] = z[i];
            }
        }
        out
    }

    /// `(y, v)`: the response to white `v` plus AR(2) noise (`a = (-0.5, 0.2)`).
    fn ar_window(t_len: usize, m: usize) -> (Vec<f64>, Vec<f64>) {
        // White input and innovations (`data` above is periodic).
        let mut rng = crate::testutil::Rng::new(7);
        let v = rng.vec(t_len * m);
        let w = rng.vec(t_len * m);
        // r(t) = w(t) - a1 r(t-1) - a2 r(t-2), a = (-0.5, 0.2)
        let mut r = vec![0.0; t_len * m];
        for t in 0..t_len {
            for i in 0..m {
                let mut x = w[t * m + i];
                if t >= 1 {
                    x += 0.5 * r[(t - 1) * m + i];
                }
                if t >= 2 {
                    x -= 0.2 * r[(t - 2) * m + i];
                }
                r[t * m + i] = x;
            }
        }
        let y = r
            .iter()
            .zip(response(&v, t_len, m))
            .map(|(a, b)| a + b)
            .collect();
        (y, v)
    }

    #[test]
    fn share_prefilter_solves_the_stacked_least_squares() {
        let (t_len, m, na) = (60, 7, 3);
        let (mut y, v) = ar_window(t_len, m);
        // A missing scan: NaN in y reads as 0 (and the times skip it and its na successors).
        for i in 0..m {
            y[20 * m + i] = f64::NAN;
        }
        // r as the filter sees it: y (NaN as 0) less the response.
        let (h, f, delay) = RESPONSE;
        let rr: Vec<f64> = y
            .iter()
            .zip(response(&v, t_len, m))
            .map(|(&x, z)| (if x.is_nan() { 0.0 } else { x }) - z)
            .collect();
        let times: Vec<usize> = (na..t_len)
            .filter(|t| !(20..=20 + na).contains(t))
            .collect();
        let got = share_prefilter(&y, &v, t_len, m, h, f, delay, na, &times)
            .unwrap() // ok: test
            .unwrap(); // ok: test
                       // The stacked regression: rows (t, i), target rr_i(t), regressors -rr_i(t - k).
        let mut gram = vec![0.0; na * na];
        let mut rhs = vec![0.0; na];
        for &t in &times {
            for i in 0..m {
                for j in 1..=na {
                    rhs[j - 1] -= rr[(t - j) * m + i] * rr[t * m + i];
                    for k in 1..=na {
                        gram[(j - 1) * na + k - 1] += rr[(t - j) * m + i] * rr[(t - k) * m + i];
                    }
                }
            }
        }
        assert!(gauss_solve(&mut gram, &mut rhs, na));
        for (g, w) in got.iter().zip(&rhs) {
            assert!((g - w).abs() <= 1e-12, "{got:?} against {rhs:?}");
        }
    }

    #[test]
    fn share_prefilter_finds_the_generator_and_refuses_bad_input() {
        let (t_len, m) = (400, 50);
        let (y, v) = ar_window(t_len, m);
        let times: Vec<usize> = (4..t_len).collect();
        let (h, f, delay) = RESPONSE;
        let a = share_prefilter(&y, &v, t_len, m, h, f, delay, 2, &times)
            .unwrap() // ok: test
            .unwrap(); // ok: test
        assert!(
            (a[0] + 0.5).abs() < 0.03 && (a[1] - 0.2).abs() < 0.03,
            "{a:?}"
        );
        // Nothing left to fit (y is the response itself): singular, None.
        let resp = response(&v, t_len, m);
        let none = share_prefilter(&resp, &v, t_len, m, h, f, delay, 2, &times).unwrap(); // ok: test
        assert!(none.is_none());
        assert!(share_prefilter(&y, &v, t_len, m, h, f, delay, 0, &times)
            .unwrap() // ok: test
            .is_none());
        let err = |r: Result<Option<Vec<f64>>>| format!("{}", r.unwrap_err()); // ok: test
        assert!(err(share_prefilter(&y, &v, t_len, m, h, f, delay, 5, &[3])).contains("times"));
        assert!(err(share_prefilter(&y, &v, t_len, m, h, f, 0, 2, &times)).contains("delay"));
        assert!(err(share_prefilter(
            &y,
            &v[1..],
            t_len,
            m,
            h,
            f,
            delay,
            2,
            &times
        ))
        .contains('v'));
        let mut bad = v.clone();
        bad[7] = f64::NAN;
        assert!(err(share_prefilter(&y, &bad, t_len, m, h, f, delay, 2, &times)).contains('v'));
        assert!(err(share_prefilter(
            &y,
            &v,
            t_len,
            m,
            f64::NAN,
            f,
            delay,
            2,
            &times
        ))
        .contains('h'));
    }
}
