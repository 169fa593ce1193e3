//! Lagged Gram products of Toeplitz regressors, and the small vector kernels they are made of.
//!
//! For a run of usable times `[t0, t1)` and signals `x`, `z` with `C` channels,
//! `S(k, l) = sum_{t0 <= t < t1} sum_c x_c(t - kx - k) z_c(t - lz - l)`. Only the first row and column need full
//! dot products over the run; the rest follows from
//! `S(k+1, l+1) = S(k, l) + x(t0-1-kx-k).z(t0-1-lz-l) - x(t1-1-kx-k).z(t1-1-lz-l)`.

/// A channel-major signal: channel `c` is `data[c * n_time .. (c + 1) * n_time]`.
#[derive(Clone, Copy)]
pub struct Channels<'a> {
    pub data: &'a [f64],
    pub n_time: usize,
}

impl<'a> Channels<'a> {
    #[inline]
    pub fn channel(&self, c: usize) -> &'a [f64] {
        &self.data[c * self.n_time..(c + 1) * self.n_time]
    }
}

pub use crate::kernels::dot;

/// `y += alpha * x`.
#[inline]
pub fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    for (yv, xv) in y.iter_mut().zip(x) {
        *yv += alpha * xv;
    }
}

/// Cross-correlation row: `out[l] += sum_{c in chans} x_c[t0-kx .. t1-kx] . z_c[t0-lz-l .. t1-lz-l]` for
/// `l < out.len()`. Lags are blocked four at a time so each `x` value is loaded once per block.
fn correlate_row(
    x: Channels,
    z: Channels,
    chans: &[usize],
    run: (usize, usize),
    kx: usize,
    lz: usize,
    out: &mut [f64],
) {
    let (t0, t1) = run;
    let n_lags = out.len();
    if n_lags == 0 {
        return;
    }
    // Lag l reads z_c[t0 - lz - l ..]: windows at starts s0 - l of the channel.
    let s0 = t0 - lz;
    let starts: Vec<usize> = (0..n_lags).map(|l| s0 - l).collect();
    for &c in chans {
        let xc = &x.channel(c)[t0 - kx..t1 - kx];
        let zc = &z.channel(c)[..t1 - lz];
        crate::kernels::dots(xc, zc, &starts, out, true);
    }
}

/// Gather `x_c(tb - kx - k)` for `k < n`, channels `chans`, as an `n x chans.len()` row-major slab.
fn gather_slab(x: Channels, chans: &[usize], tb: usize, kx: usize, n: usize, slab: &mut Vec<f64>) {
    let nc = chans.len();
    slab.clear();
    slab.resize(n * nc, 0.0);
    for (ci, &c) in chans.iter().enumerate() {
        let xc = x.channel(c);
        for k in 0..n {
            slab[k * nc + ci] = xc[tb - kx - k];
        }
    }
}

/// Adds `S(k, l)`, `k < n_k`, `l < n_l`, summed over `runs`, into `out` (row-major `n_k x n_l`).
///
/// Every run `[t0, t1)` must satisfy `t0 >= kx + n_k` and `t0 >= lz + n_l` (so all lagged indices, including the
/// recursion's boundary terms at `t0 - 1`, exist) and `t1 <= n_time`. With `symmetric`, `x`/`z` and the lags are
/// such that `S(k, 0) == S(0, k)` (for example `x = u`, `z = M u` with `M` symmetric and `kx == lz`); the first
/// column is then copied from the first row.
#[allow(clippy::too_many_arguments)]
pub fn lagged_products(
    x: Channels,
    z: Channels,
    chans: &[usize],
    runs: &[(usize, usize)],
    kx: usize,
    n_k: usize,
    lz: usize,
    n_l: usize,
    symmetric: bool,
    out: &mut [f64],
) {
    debug_assert_eq!(out.len(), n_k * n_l);
    if n_k == 0 || n_l == 0 {
        return;
    }
    let nc = chans.len();
    let mut s = vec![0.0; n_k * n_l];
    let mut row = vec![0.0; n_l];
    let mut col = vec![0.0; n_k];
    let (mut xa, mut za, mut xb, mut zb) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for &(t0, t1) in runs {
        if t1 <= t0 {
            continue;
        }
        row.iter_mut().for_each(|v| *v = 0.0);
        correlate_row(x, z, chans, (t0, t1), kx, lz, &mut row);
        col.iter_mut().for_each(|v| *v = 0.0);
        if symmetric {
            col[0] = row[0];
            let m = n_k.min(n_l);
            col[1..m].copy_from_slice(&row[1..m]);
            if n_k > n_l {
                correlate_row(z, x, chans, (t0, t1), lz, kx + n_l, &mut col[n_l..]);
            }
        } else {
            col[0] = row[0];
            if n_k > 1 {
                // S(k, 0) for k >= 1: correlate z (lag lz) against x at lags kx+1...
                correlate_row(z, x, chans, (t0, t1), lz, kx + 1, &mut col[1..]);
            }
        }
        s[..n_l].copy_from_slice(&row);
        for k in 1..n_k {
            s[k * n_l] = col[k];
        }
        if n_k > 1 && n_l > 1 {
            // Boundary terms at t0-1 (added) and t1-1 (removed) for k < n_k-1, l < n_l-1.
            gather_slab(x, chans, t0 - 1, kx, n_k - 1, &mut xa);
            gather_slab(z, chans, t0 - 1, lz, n_l - 1, &mut za);
            gather_slab(x, chans, t1 - 1, kx, n_k - 1, &mut xb);
            gather_slab(z, chans, t1 - 1, lz, n_l - 1, &mut zb);
            let za_starts: Vec<usize> = (0..n_l - 1).map(|l| l * nc).collect();
            let mut da = vec![0.0; n_l - 1];
            let mut db = vec![0.0; n_l - 1];
            for k in 0..n_k - 1 {
                let (xak, xbk) = (&xa[k * nc..(k + 1) * nc], &xb[k * nc..(k + 1) * nc]);
                crate::kernels::dots(xak, &za, &za_starts, &mut da, false);
                crate::kernels::dots(xbk, &zb, &za_starts, &mut db, false);
                for l in 0..n_l - 1 {
                    s[(k + 1) * n_l + l + 1] = s[k * n_l + l] + (da[l] - db[l]);
                }
            }
        }
        for (o, v) in out.iter_mut().zip(&s) {
            *o += v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(
        x: Channels,
        z: Channels,
        chans: &[usize],
        runs: &[(usize, usize)],
        kx: usize,
        n_k: usize,
        lz: usize,
        n_l: usize,
    ) -> Vec<f64> {
        let mut out = vec![0.0; n_k * n_l];
        for &(t0, t1) in runs {
            for t in t0..t1 {
                for &c in chans {
                    for k in 0..n_k {
                        for l in 0..n_l {
                            out[k * n_l + l] += x.channel(c)[t - kx - k] * z.channel(c)[t - lz - l];
                        }
                    }
                }
            }
        }
        out
    }

    fn signal(n: usize, seed: f64) -> Vec<f64> {
        (0..n)
            .map(|i| ((i as f64 + seed) * 0.7311).sin() + 0.3 * ((i as f64) * seed).cos())
            .collect()
    }

    #[test]
    fn dot_kernels() {
        let a = signal(37, 1.0);
        let b = signal(45, 2.0);
        let want: f64 = a.iter().zip(&b[5..]).map(|(x, y)| x * y).sum();
        assert!((dot(&a, &b[5..42]) - want).abs() < 1e-12);
    }

    #[test]
    fn recursion_matches_brute_force() {
        let nt = 60;
        let xd = signal(3 * nt, 0.3);
        let zd = signal(3 * nt, 1.7);
        let x = Channels {
            data: &xd,
            n_time: nt,
        };
        let z = Channels {
            data: &zd,
            n_time: nt,
        };
        let chans = [0, 2];
        let runs = [(12, 30), (35, 36), (40, 60)];
        for &(kx, n_k, lz, n_l) in &[
            (0, 4, 2, 7),
            (1, 7, 0, 3),
            (3, 1, 1, 9),
            (2, 5, 2, 1),
            (0, 9, 3, 9),
        ] {
            let mut out = vec![0.0; n_k * n_l];
            lagged_products(x, z, &chans, &runs, kx, n_k, lz, n_l, false, &mut out);
            let want = brute(x, z, &chans, &runs, kx, n_k, lz, n_l);
            for (o, w) in out.iter().zip(&want) {
                assert!((o - w).abs() < 1e-11 * (1.0 + w.abs()), "{o} vs {w}");
            }
        }
    }

    #[test]
    fn symmetric_case() {
        let nt = 50;
        let xd = signal(2 * nt, 0.9);
        let x = Channels {
            data: &xd,
            n_time: nt,
        };
        let runs = [(15, 50)];
        let (n_k, n_l) = (9, 6);
        let mut out = vec![0.0; n_k * n_l];
        lagged_products(x, x, &[0, 1], &runs, 2, n_k, 2, n_l, true, &mut out);
        let want = brute(x, x, &[0, 1], &runs, 2, n_k, 2, n_l);
        for (o, w) in out.iter().zip(&want) {
            assert!((o - w).abs() < 1e-11 * (1.0 + w.abs()));
        }
    }
}
