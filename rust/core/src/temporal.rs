//! The first-order output-error fit of the temporal model `g(q) = h / (1 - f q^-1)` (identification step 5).
//!
//! With `yt = A(q) y` and `ut = A(q) G(c) u`, `x_f(t) = f x_f(t-1) + ut(t-d)` is run from zero state at
//! `t = r0 + na + d` in each contiguous run `[r0, r1)` of valid scans (the first time `ut(t-d)` is defined), and
//! `sse(h, f) = sum_rows (yt_i(t) - h x_f,i(t))^2`. Everything is linear in space, so the recursion runs in
//! actuator space: `x_f = G(c) xa_f` with `xa_f(t) = f xa_f(t-1) + (A(q) u)(t-d)`. Then
//! `P(f) = sum_t (G_v^T yt(t)) . xa_f(t)` and `Q(f) = sum_t xa_f(t)^T M xa_f(t)`, `M = G_v^T G_v`, the latter from a
//! second recursion on `M (A(q) u)(t-d)`. The optimal `h` for fixed `f` is `P/Q`; the concentrated loss
//! `sum yt^2 - P^2/Q` is minimised over a 50-point grid on `[f_min, f_max]`, then by Brent's bounded method on
//! the best grid bracket (`xatol = 1e-10`). `sum yt^2` is the quadratic form of the window's `y`-lag Gram block.

use crate::error::{check_finite, CoreError, Result};
use crate::filter::Fir;
use crate::kernels::{recursion_pq1, recursion_pq2};
use crate::window::{TemporalFit, Window};

/// One run of the recursion: rows `s_row .. s_row + n_rec` of `s`/`ms` (times `rec_start ..`), the first `n_pre`
/// of which precede the accumulated times; rows `g_row .. g_row + n_rec - n_pre` of `gy`.
struct RunData {
    s_row: usize,
    n_rec: usize,
    n_pre: usize,
    g_row: usize,
}

struct Prepared {
    /// Actuators padded to a multiple of 8 (padding zero).
    n_pad: usize,
    runs: Vec<RunData>,
    /// `s(t) = (A u)(t-d)` and `M s(t)`, time-major `(rows, n_pad)`, run by run.
    s: Vec<f64>,
    ms: Vec<f64>,
    /// `G_v^T yt(t)` at the accumulated times, time-major `(rows, n_pad)`.
    gy: Vec<f64>,
    syt: f64,
}

impl Prepared {
    /// `(P(f), Q(f))` for two values of `f` in one pass over the data.
    fn pq2(&self, fs: [f64; 2]) -> [(f64, f64); 2] {
        let mut acc = [[0.0; 2]; 2];
        let np = self.n_pad;
        for r in &self.runs {
            let sr = r.s_row * np..(r.s_row + r.n_rec) * np;
            let gr = r.g_row * np..(r.g_row + r.n_rec - r.n_pre) * np;
            recursion_pq2(
                &fs,
                np,
                &self.s[sr.clone()],
                &self.ms[sr],
                &self.gy[gr],
                r.n_pre,
                &mut acc,
            );
        }
        acc.map(|v| (v[0], v[1]))
    }

    fn pq(&self, f: f64) -> (f64, f64) {
        let mut acc = [[0.0; 2]; 1];
        let np = self.n_pad;
        for r in &self.runs {
            let sr = r.s_row * np..(r.s_row + r.n_rec) * np;
            let gr = r.g_row * np..(r.g_row + r.n_rec - r.n_pre) * np;
            recursion_pq1(
                &[f],
                np,
                &self.s[sr.clone()],
                &self.ms[sr],
                &self.gy[gr],
                r.n_pre,
                &mut acc,
            );
        }
        (acc[0][0], acc[0][1])
    }

    fn concentrate(&self, (p, q): (f64, f64)) -> f64 {
        if q > 0.0 {
            self.syt - p * p / q
        } else {
            self.syt
        }
    }

    /// Concentrated loss on many `f` at once, two per pass.
    fn concentrated_many(&self, fs: &[f64]) -> Vec<f64> {
        let mut out = Vec::with_capacity(fs.len());
        for chunk in fs.chunks(2) {
            let mut lanes = [chunk[chunk.len() - 1]; 2];
            lanes[..chunk.len()].copy_from_slice(chunk);
            let r = self.pq2(lanes);
            out.extend(r[..chunk.len()].iter().map(|&pq| self.concentrate(pq)));
        }
        out
    }

    fn concentrated(&self, f: f64) -> f64 {
        self.concentrate(self.pq(f))
    }
}

pub(crate) fn fit(w: &Window, a: &[f64], c: &[f64], f_min: f64, f_max: f64) -> Result<TemporalFit> {
    w.check_a_pub(a)?;
    let g = w.basis().pair_values(c)?;
    check_bounds(f_min, f_max)?;
    Ok(fit_prepared(&prepare(w, a, &g), f_min, f_max))
}

/// Everything of step 5 that one window needs, from one preparation of the data: the fit, the profile at
/// `f - delta, f, f + delta` (its curvature gives the standard errors) and the first-lag sums at `f`. The same
/// bits as [`fit`], [`profile`] and [`lag_sums`] called one after another.
pub(crate) fn step(
    w: &Window,
    a: &[f64],
    c: &[f64],
    f_min: f64,
    f_max: f64,
    delta: f64,
) -> Result<TemporalStep> {
    w.check_a_pub(a)?;
    let g = w.basis().pair_values(c)?;
    check_bounds(f_min, f_max)?;
    check_finite("delta", &[delta], 1)?;
    let prep = prepare(w, a, &g);
    let fit = fit_prepared(&prep, f_min, f_max);
    let (p, q) = profile_prepared(&prep, &[fit.f - delta, fit.f, fit.f + delta]);
    Ok(TemporalStep {
        fit,
        profile_p: [p[0], p[1], p[2]],
        profile_q: [q[0], q[1], q[2]],
        lag_sums: lag_sums_prepared(&prep, fit.f),
    })
}

/// What [`step`] returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TemporalStep {
    pub fit: TemporalFit,
    /// `P` and `Q` of [`profile`] at `f - delta, f, f + delta`.
    pub profile_p: [f64; 3],
    pub profile_q: [f64; 3],
    /// [`lag_sums`] at `f`.
    pub lag_sums: [f64; 6],
}

fn check_bounds(f_min: f64, f_max: f64) -> Result<()> {
    check_finite("f_min", &[f_min], 1)?;
    check_finite("f_max", &[f_max], 1)?;
    if f_min > f_max {
        return Err(CoreError::InvalidArgument {
            name: "f_min",
            value: format!("{f_min} (f_max = {f_max})"),
            reason: "must be <= f_max".into(),
        });
    }
    Ok(())
}

fn fit_prepared(prep: &Prepared, f_min: f64, f_max: f64) -> TemporalFit {
    let n_grid = 50;
    let grid: Vec<f64> = (0..n_grid)
        .map(|k| {
            if k + 1 == n_grid {
                f_max
            } else {
                f_min + (f_max - f_min) * (k as f64) / ((n_grid - 1) as f64)
            }
        })
        .collect();
    let vals = prep.concentrated_many(&grid);
    let mut best = 0;
    for (k, v) in vals.iter().enumerate() {
        // NaN-safe: a NaN never becomes the best.
        if *v < vals[best] || vals[best].is_nan() {
            best = k;
        }
    }
    let lo = grid[best.saturating_sub(1)];
    let hi = grid[(best + 1).min(n_grid - 1)];
    let mut f = grid[best];
    if hi > lo {
        let (xb, fb) = brent_bounded(|x| prep.concentrated(x), lo, hi, 1e-10, 500);
        if fb <= vals[best] {
            f = xb;
        }
    }
    let (p, q) = prep.pq(f);
    let h = if q > 0.0 { p / q } else { 0.0 };

    // sse(h, f) = syt - 2 h P + h^2 Q (= syt - P^2/Q at the optimal h), as the NumPy reference computes it.
    let sse = (prep.syt - 2.0 * h * p + h * h * q).max(0.0);
    TemporalFit { h, f, sse }
}

/// `(P(f), Q(f))` at each pole of `fs` and `sum yt^2`: the whole sum of squares `syt - 2 h P(f) + h^2 Q(f)` of
/// the first-order fit at any `(h, f)`, for its curvature (standard errors) without refitting.
pub(crate) fn profile(
    w: &Window,
    a: &[f64],
    c: &[f64],
    fs: &[f64],
) -> Result<(Vec<f64>, Vec<f64>, f64)> {
    w.check_a_pub(a)?;
    let g = w.basis().pair_values(c)?;
    check_finite("fs", fs, fs.len().max(1))?;
    let prep = prepare(w, a, &g);
    let (p, q) = profile_prepared(&prep, fs);
    Ok((p, q, prep.syt))
}

fn profile_prepared(prep: &Prepared, fs: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let (mut p, mut q) = (Vec::with_capacity(fs.len()), Vec::with_capacity(fs.len()));
    for chunk in fs.chunks(2) {
        let mut lanes = [chunk[chunk.len() - 1]; 2];
        lanes[..chunk.len()].copy_from_slice(chunk);
        for &(pk, qk) in &prep.pq2(lanes)[..chunk.len()] {
            p.push(pk);
            q.push(qk);
        }
    }
    (p, q)
}

/// The sums of the first-lag fit at the pole `f`: `yt = alpha x_f + gamma s + e`, with `s(t) = ut(t - d)` the
/// filtered input at the delay itself (the regressors span the model `(alpha + gamma + alpha f q^-1 + ...)` of a
/// first-order response whose first lag is free). Returns `[P, Q, Ps, Qxs, Qss, syt]`: `P = sum x_f . yt`,
/// `Q = sum x_f^2`, `Ps = sum s . yt`, `Qxs = sum x_f . s`, `Qss = sum s^2` over the rows of the fit, and
/// `sum yt^2`. One plain pass over the prepared data (it runs once per window, after the fit).
pub(crate) fn lag_sums(w: &Window, a: &[f64], c: &[f64], f: f64) -> Result<[f64; 6]> {
    w.check_a_pub(a)?;
    let g = w.basis().pair_values(c)?;
    check_finite("f", &[f], 1)?;
    Ok(lag_sums_prepared(&prepare(w, a, &g), f))
}

fn lag_sums_prepared(prep: &Prepared, f: f64) -> [f64; 6] {
    let np = prep.n_pad;
    // Per-lane sums (independent, so the loops vectorise), reduced in a fixed order at the end.
    let mut acc = vec![[0.0f64; 5]; np];
    let (mut x, mut mx) = (vec![0.0; np], vec![0.0; np]);
    for r in &prep.runs {
        x.iter_mut().for_each(|v| *v = 0.0);
        mx.iter_mut().for_each(|v| *v = 0.0);
        for k in 0..r.n_rec {
            let row = (r.s_row + k) * np;
            let (s, ms) = (&prep.s[row..row + np], &prep.ms[row..row + np]);
            for j in 0..np {
                x[j] = f * x[j] + s[j];
                mx[j] = f * mx[j] + ms[j];
            }
            if k < r.n_pre {
                continue;
            }
            let grow = (r.g_row + k - r.n_pre) * np;
            let gy = &prep.gy[grow..grow + np];
            for j in 0..np {
                let l = &mut acc[j];
                l[0] += x[j] * gy[j];
                l[1] += x[j] * mx[j];
                l[2] += s[j] * gy[j];
                l[3] += x[j] * ms[j];
                l[4] += s[j] * ms[j];
            }
        }
    }
    let mut out = [0.0f64; 6];
    for l in &acc {
        for k in 0..5 {
            out[k] += l[k];
        }
    }
    out[5] = prep.syt;
    out
}

fn prepare(w: &Window, a: &[f64], g: &[f64]) -> Prepared {
    let o = w.orders();
    let parts = w.parts();
    let nt = parts.n_scans;
    let n = w.basis().n_actuators();
    let n_pad = n.div_ceil(8) * 8;
    let maxlag = w.maxlag();
    let fa = Fir::monic(a);

    // Recursion from rec_start = r0 + na + d; accumulation over the usable times [t0, t1) from max(t0, rec_start).
    let mut runs = Vec::new();
    let (mut s_rows, mut g_rows) = (0, 0);
    for &(t0, t1) in parts.runs {
        let rec_start = t0 - maxlag + o.na + o.delay;
        if rec_start >= t1 {
            continue;
        }
        let n_rec = t1 - rec_start;
        let n_pre = t0.saturating_sub(rec_start);
        runs.push(RunData {
            s_row: s_rows,
            n_rec,
            n_pre,
            g_row: g_rows,
        });
        s_rows += n_rec;
        g_rows += n_rec - n_pre;
    }
    // s(t) = (A u)(t - d), actuator-major, then M s; both transposed to time-major.
    let mut s_am = vec![0.0; n * s_rows];
    for j in 0..n {
        let uj = &parts.u_am[j * nt..(j + 1) * nt];
        for (r, &(t0, _)) in runs.iter().zip(
            parts
                .runs
                .iter()
                .filter(|&&(t0, t1)| t0 - maxlag + o.na + o.delay < t1),
        ) {
            let rec_start = t0 - maxlag + o.na + o.delay;
            let dst = &mut s_am[j * s_rows + r.s_row..j * s_rows + r.s_row + r.n_rec];
            fa.apply(uj, rec_start - o.delay, dst);
        }
    }
    let mm = w.gtg_pub(g);
    let ms_am = w.band_apply_pub(&mm, &s_am, s_rows);
    let s = transpose_pad(&s_am, n, s_rows, n_pad);
    let ms = transpose_pad(&ms_am, n, s_rows, n_pad);
    let r = w.gt_y_pub(g);

    // G_v^T (A(q) y) = A(q) (G_v^T y): filter in actuator space at the accumulated times, then time-major.
    let mut gy_am = vec![0.0; n * g_rows];
    for j in 0..n {
        let rj = &r[j * nt..(j + 1) * nt];
        for (rd, &(t0, t1)) in runs.iter().zip(
            parts
                .runs
                .iter()
                .filter(|&&(t0, t1)| t0 - maxlag + o.na + o.delay < t1),
        ) {
            let first = t1 - (rd.n_rec - rd.n_pre);
            let _ = t0;
            let dst = &mut gy_am[j * g_rows + rd.g_row..j * g_rows + rd.g_row + t1 - first];
            fa.apply(rj, first, dst);
        }
    }
    let gy = transpose_pad(&gy_am, n, g_rows, n_pad);
    let syt = w.filtered_energy(a);
    Prepared {
        n_pad,
        runs,
        s,
        ms,
        gy,
        syt,
    }
}

/// `(rows, cols)` row-major to `(cols, width)` row-major (`width >= rows`, extra columns zero).
fn transpose_pad(x: &[f64], rows: usize, cols: usize, width: usize) -> Vec<f64> {
    let mut out = vec![0.0; cols * width];
    const B: usize = 8;
    for r0 in (0..rows).step_by(B) {
        for c in 0..cols {
            for r in r0..(r0 + B).min(rows) {
                out[c * width + r] = x[r * cols + c];
            }
        }
    }
    out
}

/// Brent's bounded scalar minimisation on `[a, b]` (golden section with parabolic steps), absolute tolerance
/// `xatol` plus `sqrt(eps) |x|`. Returns the best point and its value; NaN values count as worse than any number.
pub fn brent_bounded(
    mut f: impl FnMut(f64) -> f64,
    a: f64,
    b: f64,
    xatol: f64,
    maxiter: usize,
) -> (f64, f64) {
    let val = |v: f64| if v.is_nan() { f64::INFINITY } else { v };
    let golden = 0.5 * (3.0 - 5f64.sqrt());
    let sqrt_eps = f64::EPSILON.sqrt();
    let (mut a, mut b) = (a, b);
    let mut x = a + golden * (b - a);
    let (mut w, mut v) = (x, x);
    let mut fx = val(f(x));
    let (mut fw, mut fv) = (fx, fx);
    let (mut d, mut e) = (0.0f64, 0.0f64);
    for _ in 0..maxiter {
        let xm = 0.5 * (a + b);
        let tol1 = sqrt_eps * x.abs() + xatol / 3.0;
        let tol2 = 2.0 * tol1;
        if (x - xm).abs() <= tol2 - 0.5 * (b - a) {
            break;
        }
        let mut golden_step = true;
        if e.abs() > tol1 {
            let r = (x - w) * (fx - fv);
            let mut q = (x - v) * (fx - fw);
            let mut p = (x - v) * q - (x - w) * r;
            q = 2.0 * (q - r);
            if q > 0.0 {
                p = -p;
            }
            q = q.abs();
            let etemp = e;
            if p.abs() < (0.5 * q * etemp).abs() && p > q * (a - x) && p < q * (b - x) {
                e = d;
                d = p / q;
                let u = x + d;
                if u - a < tol2 || b - u < tol2 {
                    d = if xm >= x { tol1 } else { -tol1 };
                }
                golden_step = false;
            }
        }
        if golden_step {
            e = if x >= xm { a - x } else { b - x };
            d = golden * e;
        }
        let u = if d.abs() >= tol1 {
            x + d
        } else if d >= 0.0 {
            x + tol1
        } else {
            x - tol1
        };
        let fu = val(f(u));
        if fu <= fx {
            if u >= x {
                a = x;
            } else {
                b = x;
            }
            v = w;
            fv = fw;
            w = x;
            fw = fx;
            x = u;
            fx = fu;
        } else {
            if u < x {
                a = u;
            } else {
                b = u;
            }
            if fu <= fw || w == x {
                v = w;
                fv = fw;
                w = u;
                fw = fu;
            } else if fu <= fv || v == x || v == w {
                v = u;
                fv = fu;
            }
        }
    }
    (x, fx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn brent_finds_quadratic_minimum() {
        let (x, fx) = brent_bounded(|x| (x - 0.3).powi(2) + 1.0, 0.0, 1.0, 1e-12, 200);
        assert!((x - 0.3).abs() < 1e-7, "{x}");
        assert!((fx - 1.0).abs() < 1e-13);
        let (x, _) = brent_bounded(|x| x, 0.2, 0.9, 1e-10, 200);
        assert!((x - 0.2).abs() < 1e-8);
    }

    use crate::basis::Basis;
    use crate::testutil::{close, problem, zeroed, Rng};
    use crate::window::Orders;

    /// sse(h, f) by the definition, in bin space, from the raw (zeroed) data.
    fn brute_sse(
        pb: &crate::testutil::Problem,
        o: Orders,
        a: &[f64],
        c: &[f64],
        h: f64,
        f: f64,
    ) -> f64 {
        let basis = Basis::new(pb.m, &pb.centres, pb.p).unwrap(); // ok: test
        let (m, n, nt) = (pb.m, pb.n, pb.nt);
        let y = zeroed(&pb.y);
        let w = basis.apply(c, &zeroed(&pb.u), nt).unwrap(); // ok: test
        let maxlag = o.na.max(o.delay + o.nb);
        let filt = |x: &[f64], t: usize, i: usize| {
            x[t * m + i]
                + (1..=o.na)
                    .map(|k| a[k - 1] * x[(t - k) * m + i])
                    .sum::<f64>()
        };
        let mut sse = 0.0;
        let mut t = 0;
        while t < nt {
            if !pb.valid_scans[t] {
                t += 1;
                continue;
            }
            let r0 = t;
            while t < nt && pb.valid_scans[t] {
                t += 1;
            }
            let lo = r0 + o.na + o.delay;
            let mut x = vec![0.0; m];
            for s in lo.min(t)..t {
                for i in 0..m {
                    x[i] = f * x[i] + filt(&w, s - o.delay, i);
                }
                if s >= r0 + maxlag {
                    for i in (0..m).filter(|&i| pb.valid_bins[i]) {
                        let e = filt(&y, s, i) - h * x[i];
                        sse += e * e;
                    }
                }
            }
            let _ = n;
        }
        sse
    }

    #[test]
    fn concentrated_loss_matches_definition_with_gaps() {
        let pb = problem(11, 16, 5, 80, 4, &[20, 21, 50], &[3, 15]);
        let o = Orders {
            delay: 2,
            na: 3,
            nb: 6,
        };
        let basis = Basis::new(pb.m, &pb.centres, pb.p).unwrap(); // ok: test
        let w = Window::new(
            &pb.y,
            &pb.u,
            pb.nt,
            &basis,
            o,
            &pb.valid_bins,
            &pb.valid_scans,
        )
        .unwrap(); // ok: test
        let a = [0.4, -0.2, 0.1];
        let c = [1.0, 0.6, 0.2, -0.05];
        let g = basis.pair_values(&c).unwrap(); // ok: test
        let prep = prepare(&w, &a, &g);
        for &(h, f) in &[(0.3, 0.5), (1.2, 0.9), (-0.4, 0.1)] {
            let (p, q) = prep.pq(f);
            let sse = prep.syt - 2.0 * h * p + h * h * q;
            let want = brute_sse(&pb, o, &a, &c, h, f);
            assert!(
                close(sse, want, want, 1e-11),
                "h={h} f={f}: {sse} vs {want}"
            );
        }
        let fit = w.temporal_fit(&a, &c, 0.01, 0.99).unwrap(); // ok: test
        let want = brute_sse(&pb, o, &a, &c, fit.h, fit.f);
        assert!(close(fit.sse, want, want, 1e-11));
        // The fitted point is no worse than the grid.
        for k in 1..99 {
            let f = k as f64 / 100.0;
            assert!(fit.sse <= prep.concentrated(f) * (1.0 + 1e-12));
        }
    }

    #[test]
    fn recovers_pole_from_noise_free_data() {
        // y = h / (1 - f q^-1) G u(t - d) from zero state, u = 0 before na: then A y = h x_f exactly.
        let (m, n, nt, p) = (18, 6, 120, 5);
        let (h0, f0, d, na) = (0.35, 0.72, 2, 2);
        let mut rng = Rng::new(5);
        let centres: Vec<f64> = (0..n).map(|j| 3.0 * j as f64 + 1.3).collect();
        let basis = Basis::new(m, &centres, p).unwrap(); // ok: test
        let c = [1.0, 0.7, 0.3, 0.1, 0.02];
        let mut u = rng.vec(nt * n);
        u[..na * n].iter_mut().for_each(|v| *v = 0.0);
        let gu = basis.apply(&c, &u, nt).unwrap(); // ok: test
        let mut y = vec![0.0; nt * m];
        for t in d..nt {
            for i in 0..m {
                let prev = if t > 0 { y[(t - 1) * m + i] } else { 0.0 };
                y[t * m + i] = f0 * prev + h0 * gu[(t - d) * m + i];
            }
        }
        let o = Orders {
            delay: d,
            na,
            nb: 4,
        };
        let w = Window::new(&y, &u, nt, &basis, o, &vec![true; m], &vec![true; nt]).unwrap(); // ok: test
        let fit = w.temporal_fit(&[0.5, -0.1], &c, 0.0, 0.99).unwrap(); // ok: test
        assert!((fit.f - f0).abs() < 1e-6, "f {}", fit.f);
        assert!((fit.h - h0).abs() < 1e-6, "h {}", fit.h);
        assert!(fit.sse < 1e-10, "sse {}", fit.sse);
        // The profile gives the same sum of squares at the fitted pole, and more away from it.
        let a = [0.5, -0.1];
        let (pp, qq, syt) = w
            .temporal_profile(&a, &c, &[fit.f, fit.f + 0.05, 0.3])
            .unwrap(); // ok: test
        let sse = |k: usize| syt - 2.0 * fit.h * pp[k] + fit.h * fit.h * qq[k];
        assert!(
            (sse(0) - fit.sse).abs() < 1e-9 * syt.max(1.0),
            "{} vs {}",
            sse(0),
            fit.sse
        );
        assert!(sse(1) > sse(0) && sse(2) > sse(1));
        assert_eq!(pp.len(), 3);
        // The first-lag fit of an exact first-order response: gamma = 0, so the share is 1, and its first two
        // sums are the profile's P and Q.
        let s = w.temporal_lag_sums(&a, &c, fit.f).unwrap(); // ok: test
        let (pq, qq0) = (pp[0], qq[0]);
        assert!(
            (s[0] - pq).abs() < 1e-12 * pq.abs().max(1.0)
                && (s[1] - qq0).abs() < 1e-12 * qq0.max(1.0)
        );
        let det = s[1] * s[4] - s[3] * s[3];
        let gamma = (s[1] * s[2] - s[3] * s[0]) / det;
        let alpha = (s[4] * s[0] - s[3] * s[2]) / det;
        assert!(
            (alpha - h0).abs() < 1e-6 && gamma.abs() < 1e-6,
            "alpha {alpha} gamma {gamma}"
        );
    }

    #[test]
    fn temporal_errors() {
        let pb = problem(3, 8, 3, 30, 3, &[], &[]);
        let basis = Basis::new(pb.m, &pb.centres, pb.p).unwrap(); // ok: test
        let o = Orders {
            delay: 1,
            na: 1,
            nb: 1,
        };
        let w = Window::new(
            &pb.y,
            &pb.u,
            pb.nt,
            &basis,
            o,
            &pb.valid_bins,
            &pb.valid_scans,
        )
        .unwrap(); // ok: test
        assert!(matches!(
            w.temporal_fit(&[0.1], &[1.0; 3], 0.9, 0.1),
            Err(CoreError::InvalidArgument { .. })
        ));
        assert!(matches!(
            w.temporal_fit(&[0.1], &[1.0; 3], f64::NAN, 0.1),
            Err(CoreError::NotFinite { .. })
        ));
        assert!(matches!(
            w.temporal_fit(&[], &[1.0; 3], 0.1, 0.9),
            Err(CoreError::Dimension { name: "a", .. })
        ));
        let fit = w.temporal_fit(&[0.1], &[1.0; 3], 0.5, 0.5).unwrap(); // ok: test
        assert_eq!(fit.f, 0.5);
        assert!(matches!(
            w.temporal_lag_sums(&[0.1], &[1.0; 3], f64::INFINITY),
            Err(CoreError::NotFinite { .. })
        ));
        assert!(matches!(
            w.temporal_lag_sums(&[], &[1.0; 3], 0.5),
            Err(CoreError::Dimension { name: "a", .. })
        ));
    }
}
