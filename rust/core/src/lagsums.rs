//! Sums over a window's residuals `e` and input mapped to the bins `v`, both row-major `(T, m)` (scans by bins):
//! the bins' lag products that the rows' correlation factor and the feedback test's null sigma use, and the
//! feedback test's sums of residuals against the later input. Each is one pass over the data, the bins in the
//! inner loop (so it vectorises), with per-lag partial sums reduced in a fixed order.

use crate::error::{check_shape, Result};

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
}
