//! One identification window: the data prepared once (bin-major copies with unusable values zeroed, the runs of
//! usable times, the `y`-lag Gram block that does not depend on the model) and queried many times by the
//! alternating least squares (step 1 for `(a, b)`, step 3 for `c`), the loss and the temporal fit.
//!
//! Rows of the pooled regression are `(t, i)` for usable times `t` (scans `t-maxlag ..= t` valid,
//! `maxlag = max(na, delay + nb)`) and valid bins `i`.

use crate::basis::Basis;
use crate::error::{check_finite, check_len, check_shape, CoreError, Result};
use crate::filter::Fir;
use crate::kernels::{combine, combine_rows, dots};
use crate::lagged::{dot, lagged_products, Channels};

/// Model orders and delay of the identified model `A(q) y(t) = B(q) G(c) u(t - delay) + e(t)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Orders {
    pub delay: usize,
    pub na: usize,
    pub nb: usize,
}

/// Normal equations of one least-squares step: `gram` row-major `(L, L)`, `rhs` `(L,)`, `yty` the target's
/// sum of squares.
#[derive(Debug, Clone, PartialEq)]
pub struct Normal {
    pub gram: Vec<f64>,
    pub rhs: Vec<f64>,
    pub yty: f64,
}

/// Result of the first-order output-error fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TemporalFit {
    pub h: f64,
    pub f: f64,
    pub sse: f64,
}

#[derive(Debug, Clone)]
pub struct Window {
    basis: Basis,
    orders: Orders,
    maxlag: usize,
    n_scans: usize,
    valid_bins: Vec<usize>,
    /// Pairs of the basis in valid bins, per valid bin (ranges into `basis.pairs()`).
    /// y, bin-major (m, N), zero in invalid bins and scans.
    y_bm: Vec<f64>,
    /// u, actuator-major (n, N), zero in invalid scans.
    u_am: Vec<f64>,
    /// Runs `[t0, t1)` of usable times.
    runs: Vec<(usize, usize)>,
    usable: Vec<usize>,
    /// For actuator `a`, the actuators `band[a].0 ..= band[a].1` can share a valid bin with it.
    band: Vec<(usize, usize)>,
    /// `S_yy(k, l) = sum_rows y_i(t-k) y_i(t-l)`, `k, l <= na`, row-major.
    syy: Vec<f64>,
    all_actuators: Vec<usize>,
    /// The basis on the valid bins by actuator (compressed columns): for actuator `j`, entries
    /// `act_ptr[j] .. act_ptr[j + 1]` of `act_pair` (index into `basis.pairs()`) and `act_bin` (the bin).
    act_ptr: Vec<usize>,
    act_pair: Vec<usize>,
    act_bin: Vec<usize>,
}

fn invalid(name: &'static str, value: impl ToString, reason: &str) -> CoreError {
    CoreError::InvalidArgument {
        name,
        value: value.to_string(),
        reason: reason.into(),
    }
}

impl Window {
    /// Prepare a window. `y` is row-major `(n_scans, n_bins)`, `u` row-major `(n_scans, n_actuators)`.
    /// Values in invalid bins or scans are never read (they may be NaN).
    pub fn new(
        y: &[f64],
        u: &[f64],
        n_scans: usize,
        basis: &Basis,
        orders: Orders,
        valid_bins: &[bool],
        valid_scans: &[bool],
    ) -> Result<Self> {
        let (m, n) = (basis.n_bins(), basis.n_actuators());
        check_shape("y", y.len(), n_scans, m)?;
        check_shape("u", u.len(), n_scans, n)?;
        check_len("valid_bins", valid_bins.len(), m)?;
        check_len("valid_scans", valid_scans.len(), n_scans)?;
        if orders.delay < 1 {
            return Err(invalid("delay", orders.delay, "must be >= 1"));
        }
        let Orders { delay, na, nb } = orders;
        if na > n_scans || delay.saturating_add(nb) > n_scans {
            return Err(invalid(
                "na / delay + nb",
                format!("{na} / {}", delay.saturating_add(nb)),
                &format!("the lags must not exceed the number of scans ({n_scans})"),
            ));
        }
        let maxlag = na.max(delay + nb);

        let scans_idx: Vec<usize> = (0..n_scans).filter(|&t| valid_scans[t]).collect();
        let valid_bins_idx: Vec<usize> = (0..m).filter(|&i| valid_bins[i]).collect();
        // Check first, in row-major order (the error names the first bad reading), then copy.
        for &t in &scans_idx {
            if let Some(&i) = valid_bins_idx.iter().find(|&&i| !y[t * m + i].is_finite()) {
                return Err(CoreError::NotFinite {
                    name: "y",
                    index: format!("[{t}, {i}] (a valid scan and bin)"),
                    value: y[t * m + i],
                });
            }
            if let Some(j) = (0..n).find(|&j| !u[t * n + j].is_finite()) {
                return Err(CoreError::NotFinite {
                    name: "u",
                    index: format!("[{t}, {j}] (a valid scan)"),
                    value: u[t * n + j],
                });
            }
        }
        let y_bm = transpose_rows(y, m, n_scans, &scans_idx, &valid_bins_idx);
        let u_am = transpose_rows(u, n, n_scans, &scans_idx, &(0..n).collect::<Vec<_>>());

        // Runs of usable times: a valid-scan run [r0, r1) gives usable times [r0 + maxlag, r1).
        let mut runs = Vec::new();
        let mut t = 0;
        while t < n_scans {
            if !valid_scans[t] {
                t += 1;
                continue;
            }
            let r0 = t;
            while t < n_scans && valid_scans[t] {
                t += 1;
            }
            if t - r0 > maxlag {
                runs.push((r0 + maxlag, t));
            }
        }
        let usable: Vec<usize> = runs.iter().flat_map(|&(a, b)| a..b).collect();

        let mut band: Vec<(usize, usize)> = (0..n).map(|a| (a, a)).collect();
        for &i in &valid_bins_idx {
            let pr = &basis.pairs()[basis.row_range(i)];
            if let (Some(lo), Some(hi)) = (
                pr.iter().map(|p| p.actuator).min(),
                pr.iter().map(|p| p.actuator).max(),
            ) {
                for p in pr {
                    let b = &mut band[p.actuator];
                    b.0 = b.0.min(lo);
                    b.1 = b.1.max(hi);
                }
            }
        }

        let mut act_count = vec![0usize; n + 1];
        for &i in &valid_bins_idx {
            for p in &basis.pairs()[basis.row_range(i)] {
                act_count[p.actuator + 1] += 1;
            }
        }
        let mut act_ptr = act_count;
        for j in 0..n {
            act_ptr[j + 1] += act_ptr[j];
        }
        let mut fill = act_ptr.clone();
        let mut act_pair = vec![0usize; act_ptr[n]];
        let mut act_bin = vec![0usize; act_ptr[n]];
        for &i in &valid_bins_idx {
            for q in basis.row_range(i) {
                let j = basis.pairs()[q].actuator;
                act_pair[fill[j]] = q;
                act_bin[fill[j]] = i;
                fill[j] += 1;
            }
        }

        let mut syy = vec![0.0; (na + 1) * (na + 1)];
        let yc = Channels {
            data: &y_bm,
            n_time: n_scans,
        };
        lagged_products(
            yc,
            yc,
            &valid_bins_idx,
            &runs,
            0,
            na + 1,
            0,
            na + 1,
            true,
            &mut syy,
        );
        symmetrise(&mut syy, na + 1);

        Ok(Window {
            basis: basis.clone(),
            orders,
            maxlag,
            n_scans,
            valid_bins: valid_bins_idx,
            y_bm,
            u_am,
            runs,
            usable,
            band,
            syy,
            all_actuators: (0..n).collect(),
            act_ptr,
            act_pair,
            act_bin,
        })
    }

    pub fn orders(&self) -> Orders {
        self.orders
    }
    pub fn maxlag(&self) -> usize {
        self.maxlag
    }
    /// The usable times, ascending.
    pub fn usable_times(&self) -> &[usize] {
        &self.usable
    }
    /// Indices of the valid bins, ascending.
    pub fn valid_bins(&self) -> &[usize] {
        &self.valid_bins
    }
    /// Pooled regression rows: valid bins times usable times.
    pub fn n_rows(&self) -> usize {
        self.valid_bins.len() * self.usable.len()
    }
    pub fn basis(&self) -> &Basis {
        &self.basis
    }

    fn check_a(&self, a: &[f64]) -> Result<()> {
        check_len("a", a.len(), self.orders.na)?;
        check_finite("a", a, 1)
    }
    fn check_b(&self, b: &[f64]) -> Result<()> {
        check_len("b", b.len(), self.orders.nb + 1)?;
        check_finite("b", b, 1)
    }

    /// `M = G_v^T G_v` (G restricted to valid bins), dense row-major `(n, n)`, filled within the band.
    fn gtg(&self, g: &[f64]) -> Vec<f64> {
        let n = self.basis.n_actuators();
        let pairs = self.basis.pairs();
        let mut mm = vec![0.0; n * n];
        for &i in &self.valid_bins {
            let rr = self.basis.row_range(i);
            for q in rr.clone() {
                let (ja, ga) = (pairs[q].actuator, g[q]);
                let row = &mut mm[ja * n..(ja + 1) * n];
                for q2 in rr.clone() {
                    row[pairs[q2].actuator] += ga * g[q2];
                }
            }
        }
        mm
    }

    /// `r(s) = G_v^T y(s)` for all scans, actuator-major `(n, N)`.
    fn gt_y(&self, g: &[f64]) -> Vec<f64> {
        let nt = self.n_scans;
        let n = self.basis.n_actuators();
        let mut r = vec![0.0; n * nt];
        let coefs: Vec<f64> = self.act_pair.iter().map(|&q| g[q]).collect();
        let starts: Vec<usize> = self.act_bin.iter().map(|&i| i * nt).collect();
        combine_rows(
            &mut r,
            nt,
            nt,
            &self.act_ptr,
            &coefs,
            &starts,
            &self.y_bm,
            false,
        );
        r
    }

    /// `v = M x` for an actuator-major signal of `len` times per channel, using the band of `M`.
    fn band_apply(&self, mm: &[f64], x: &[f64], len: usize) -> Vec<f64> {
        let n = self.basis.n_actuators();
        let mut v = vec![0.0; n * len];
        let mut ptr = Vec::with_capacity(n + 1);
        let mut coefs = Vec::new();
        let mut starts = Vec::new();
        ptr.push(0);
        for a in 0..n {
            let (lo, hi) = self.band[a];
            for b in lo..=hi {
                let mab = mm[a * n + b];
                if mab != 0.0 {
                    coefs.push(mab);
                    starts.push(b * len);
                }
            }
            ptr.push(coefs.len());
        }
        combine_rows(&mut v, len, len, &ptr, &coefs, &starts, x, false);
        v
    }

    /// Step 1 of the alternating least squares: the normal equations for `theta = (a, b)` given the knots `c`.
    /// Regressor of row `(t, i)`: `[-y_i(t-1..=t-na), w_i(t-d-0..=t-d-nb)]`, `w = G(c) u`; target `y_i(t)`.
    pub fn step1(&self, c: &[f64]) -> Result<Normal> {
        let g = self.basis.pair_values(c)?;
        let Orders { delay: d, na, nb } = self.orders;
        let (nl, nw) = (na + nb + 1, nb + 1);
        let nt = self.n_scans;
        let r = self.gt_y(&g);
        let mm = self.gtg(&g);
        let v = self.band_apply(&mm, &self.u_am, nt);
        let uc = Channels {
            data: &self.u_am,
            n_time: nt,
        };
        let rc = Channels {
            data: &r,
            n_time: nt,
        };
        let vc = Channels {
            data: &v,
            n_time: nt,
        };
        let acts = &self.all_actuators;
        let mut syw = vec![0.0; (na + 1) * nw];
        lagged_products(rc, uc, acts, &self.runs, 0, na + 1, d, nw, false, &mut syw);
        let mut sww = vec![0.0; nw * nw];
        lagged_products(uc, vc, acts, &self.runs, d, nw, d, nw, true, &mut sww);
        symmetrise(&mut sww, nw);

        let np1 = na + 1;
        let mut gram = vec![0.0; nl * nl];
        let mut rhs = vec![0.0; nl];
        for k in 0..na {
            for l in 0..na {
                gram[k * nl + l] = self.syy[(k + 1) * np1 + l + 1];
            }
            for j in 0..nw {
                let val = -syw[(k + 1) * nw + j];
                gram[k * nl + na + j] = val;
                gram[(na + j) * nl + k] = val;
            }
            rhs[k] = -self.syy[k + 1];
        }
        for j in 0..nw {
            for l in 0..nw {
                gram[(na + j) * nl + na + l] = sww[j * nw + l];
            }
            rhs[na + j] = syw[j];
        }
        Ok(Normal {
            gram,
            rhs,
            yty: self.syy[0],
        })
    }

    /// `A(q) y_i(t)` at the usable times for the valid bins: valid-bin-major `(m_valid, T)`.
    fn filtered_target(&self, a: &[f64]) -> Vec<f64> {
        let nt = self.n_scans;
        let tu = self.usable.len();
        let fa = Fir::monic(a);
        let mut ya = vec![0.0; self.valid_bins.len() * tu];
        for (vi, &i) in self.valid_bins.iter().enumerate() {
            let yi = &self.y_bm[i * nt..(i + 1) * nt];
            let out = &mut ya[vi * tu..(vi + 1) * tu];
            let mut off = 0;
            for &(t0, t1) in &self.runs {
                fa.apply(yi, t0, &mut out[off..off + t1 - t0]);
                off += t1 - t0;
            }
        }
        ya
    }

    /// `z(t - d) = B(q) u(t - d)` at the usable times: actuator-major `(n, T)`.
    fn filtered_input(&self, b: &[f64]) -> Vec<f64> {
        let nt = self.n_scans;
        let tu = self.usable.len();
        let d = self.orders.delay;
        let n = self.basis.n_actuators();
        let fb = Fir::new(b);
        let mut z = vec![0.0; n * tu];
        for j in 0..n {
            let uj = &self.u_am[j * nt..(j + 1) * nt];
            let out = &mut z[j * tu..(j + 1) * tu];
            let mut off = 0;
            for &(t0, t1) in &self.runs {
                fb.apply(uj, t0 - d, &mut out[off..off + t1 - t0]);
                off += t1 - t0;
            }
        }
        z
    }

    /// Step 3: the normal equations for the knots `c` given `(a, b)`. Regressor `k` of row `(t, i)` is
    /// `(E_k z(t-d))_i` with `z = B(q) u`; target `A(q) y_i(t)`.
    pub fn step3(&self, a: &[f64], b: &[f64]) -> Result<Normal> {
        self.check_a(a)?;
        self.check_b(b)?;
        let p = self.basis.p();
        let n = self.basis.n_actuators();
        let tu = self.usable.len();
        let z = self.filtered_input(b);
        let yty = self.filtered_energy(a);
        // rhs needs C_ij = sum_t (A(q) y_i)(t) z_j(t) = sum_s y_i(s) zz_j(s) with the adjoint filter
        // zz_j(s) = sum_k a_k z_j(s + k) (z zero outside the run): filtering n actuators instead of m bins.
        let nt = self.n_scans;
        let na = self.orders.na;
        let ext = tu + na * self.runs.len();
        let mut zz = vec![0.0; n * ext];
        let mut acoef = Vec::with_capacity(na + 1);
        acoef.push(1.0);
        acoef.extend_from_slice(a);
        let ashift: Vec<usize> = (0..=na).collect();
        let max_run = self.runs.iter().map(|&(t0, t1)| t1 - t0).max().unwrap_or(0);
        let mut pz = vec![0.0; max_run + 2 * na];
        for j in 0..n {
            let zj = &z[j * tu..(j + 1) * tu];
            let out = &mut zz[j * ext..(j + 1) * ext];
            let (mut off, mut eoff) = (0, 0);
            for &(t0, t1) in &self.runs {
                let len = t1 - t0;
                // Zero-padded copy: pz[na + s] = z(s), so zz(s') = sum_k a_k pz[s' + k], s' < len + na.
                let pzr = &mut pz[..len + 2 * na];
                pzr[..na].iter_mut().for_each(|v| *v = 0.0);
                pzr[na..na + len].copy_from_slice(&zj[off..off + len]);
                pzr[na + len..].iter_mut().for_each(|v| *v = 0.0);
                combine(&mut out[eoff..eoff + len + na], &acoef, &ashift, pzr, false);
                off += len;
                eoff += len + na;
            }
        }
        // R = sum_t z z^T within the band (both halves filled).
        let mut rr = vec![0.0; n * n];
        let mut starts = Vec::new();
        let mut vals = Vec::new();
        for a_ in 0..n {
            let za = &z[a_ * tu..(a_ + 1) * tu];
            let (_, hi) = self.band[a_];
            starts.clear();
            starts.extend((a_..=hi).map(|b_| b_ * tu));
            vals.clear();
            vals.resize(starts.len(), 0.0);
            dots(za, &z, &starts, &mut vals, false);
            for (k, &v) in vals.iter().enumerate() {
                let b_ = a_ + k;
                rr[a_ * n + b_] = v;
                rr[b_ * n + a_] = v;
            }
        }
        let pairs = self.basis.pairs();
        // Padded (p + 1) x (p + 1) so that the weight on the implicit knot p (always 0) needs no branch.
        let pp = p + 1;
        let mut gpad = vec![0.0; pp * pp];
        let mut rhs_pad = vec![0.0; pp];
        let mut cij = Vec::new();
        for &i in &self.valid_bins {
            let yi = &self.y_bm[i * nt..(i + 1) * nt];
            let rg = self.basis.row_range(i);
            let prs = &pairs[rg];
            cij.clear();
            cij.resize(prs.len(), 0.0);
            let mut eoff = 0;
            for (ri, &(t0, t1)) in self.runs.iter().enumerate() {
                let len = t1 - t0 + na;
                starts.clear();
                starts.extend(prs.iter().map(|pq| pq.actuator * ext + eoff));
                dots(&yi[t0 - na..t1], &zz, &starts, &mut cij, ri > 0);
                eoff += len;
            }
            for (pq, &cv) in prs.iter().zip(&cij) {
                rhs_pad[pq.k_lo] += pq.w_lo * cv;
                rhs_pad[pq.k_lo + 1] += pq.w_hi * cv;
                let rrow = &rr[pq.actuator * n..(pq.actuator + 1) * n];
                let (r_lo, r_hi) = (pq.k_lo * pp, (pq.k_lo + 1) * pp);
                for p2 in prs {
                    let rv = rrow[p2.actuator];
                    let (lo_lo, lo_hi) = (pq.w_lo * rv, pq.w_hi * rv);
                    let k2 = p2.k_lo;
                    gpad[r_lo + k2] += lo_lo * p2.w_lo;
                    gpad[r_lo + k2 + 1] += lo_lo * p2.w_hi;
                    gpad[r_hi + k2] += lo_hi * p2.w_lo;
                    gpad[r_hi + k2 + 1] += lo_hi * p2.w_hi;
                }
            }
        }
        let mut gram = vec![0.0; p * p];
        for r in 0..p {
            gram[r * p..(r + 1) * p].copy_from_slice(&gpad[r * pp..r * pp + p]);
        }
        rhs_pad.truncate(p);
        symmetrise(&mut gram, p);
        Ok(Normal {
            gram,
            rhs: rhs_pad,
            yty,
        })
    }

    /// Residuals `e_i(t) = A(q) y_i(t) - (G(c) B(q) u(t-d))_i` of [`Window::loss`], valid-bin-major
    /// `(m_valid, T)`: row `vi` holds valid bin `valid_bins()[vi]` at the usable times in order.
    pub fn residuals(&self, a: &[f64], b: &[f64], c: &[f64]) -> Result<Vec<f64>> {
        self.check_a(a)?;
        self.check_b(b)?;
        let g = self.basis.pair_values(c)?;
        let tu = self.usable.len();
        let mut e = self.filtered_target(a);
        let z = self.filtered_input(b);
        let pairs = self.basis.pairs();
        let mut coefs = Vec::new();
        let mut starts = Vec::new();
        for (vi, &i) in self.valid_bins.iter().enumerate() {
            let rg = self.basis.row_range(i);
            coefs.clear();
            coefs.extend(g[rg.clone()].iter().map(|v| -v));
            starts.clear();
            starts.extend(pairs[rg].iter().map(|pq| pq.actuator * tu));
            combine(&mut e[vi * tu..(vi + 1) * tu], &coefs, &starts, &z, true);
        }
        Ok(e)
    }

    /// Sum of squared residuals over the pooled rows (computed from the residuals, not the normal equations).
    pub fn loss(&self, a: &[f64], b: &[f64], c: &[f64]) -> Result<f64> {
        let e = self.residuals(a, b, c)?;
        Ok(dot(&e, &e))
    }

    /// `(1/T) sum_t e(t) e(t)^T` over the usable times, valid bins only: row-major `(m_valid, m_valid)`.
    pub fn residual_covariance(&self, a: &[f64], b: &[f64], c: &[f64]) -> Result<Vec<f64>> {
        let e = self.residuals(a, b, c)?;
        let mv = self.valid_bins.len();
        let tu = self.usable.len();
        let mut out = vec![0.0; mv * mv];
        if mv == 0 || tu == 0 {
            return Ok(out);
        }
        // e is column-major (T, m_valid): cov = e^T e / T.
        let em = faer::MatRef::from_column_major_slice(&e, tu, mv);
        let cov = em.transpose() * em;
        let scale = 1.0 / tu as f64;
        for r in 0..mv {
            for s in 0..mv {
                out[r * mv + s] = cov[(r, s)] * scale;
            }
        }
        symmetrise(&mut out, mv);
        Ok(out)
    }

    /// Fit `(h, f)` of `A(q) y = h / (1 - f q^-1) A(q) G(c) u(t - d)` pooled over the rows, `f` in
    /// `[f_min, f_max]`. See [`crate::temporal`].
    pub fn temporal_fit(
        &self,
        a: &[f64],
        c: &[f64],
        f_min: f64,
        f_max: f64,
    ) -> Result<TemporalFit> {
        crate::temporal::fit(self, a, c, f_min, f_max)
    }

    /// `(P(f), Q(f))` for each pole in `fs`, and `sum yt^2`, of the fit above (see [`crate::temporal`]).
    pub fn temporal_profile(
        &self,
        a: &[f64],
        c: &[f64],
        fs: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>, f64)> {
        crate::temporal::profile(self, a, c, fs)
    }

    /// `[P, Q, Ps, Qxs, Qss, syt]` of the first-lag fit at the pole `f` (see [`crate::temporal::lag_sums`]).
    pub fn temporal_lag_sums(&self, a: &[f64], c: &[f64], f: f64) -> Result<[f64; 6]> {
        crate::temporal::lag_sums(self, a, c, f)
    }

    /// The fit, its profile at `f - delta, f, f + delta` and the first-lag sums at `f`, from one preparation of
    /// the data (see [`crate::temporal::step`]).
    pub fn temporal_step(
        &self,
        a: &[f64],
        c: &[f64],
        f_min: f64,
        f_max: f64,
        delta: f64,
    ) -> Result<crate::temporal::TemporalStep> {
        crate::temporal::step(self, a, c, f_min, f_max, delta)
    }

    // Accessors used by the temporal fit.
    pub(crate) fn parts(&self) -> WindowParts<'_> {
        WindowParts {
            n_scans: self.n_scans,
            u_am: &self.u_am,
            runs: &self.runs,
        }
    }
    pub(crate) fn gt_y_pub(&self, g: &[f64]) -> Vec<f64> {
        self.gt_y(g)
    }

    /// `sum_rows (A(q) y_i(t))^2 = [1, a]^T S_yy [1, a]`.
    pub(crate) fn filtered_energy(&self, a: &[f64]) -> f64 {
        let np1 = self.orders.na + 1;
        let coef = |k: usize| if k == 0 { 1.0 } else { a[k - 1] };
        let mut e = 0.0;
        for k in 0..np1 {
            let mut row = 0.0;
            for l in 0..np1 {
                row += self.syy[k * np1 + l] * coef(l);
            }
            e += coef(k) * row;
        }
        e
    }
    pub(crate) fn gtg_pub(&self, g: &[f64]) -> Vec<f64> {
        self.gtg(g)
    }
    pub(crate) fn band_apply_pub(&self, mm: &[f64], x: &[f64], len: usize) -> Vec<f64> {
        self.band_apply(mm, x, len)
    }
    pub(crate) fn check_a_pub(&self, a: &[f64]) -> Result<()> {
        self.check_a(a)
    }
}

pub(crate) struct WindowParts<'a> {
    pub n_scans: usize,
    pub u_am: &'a [f64],
    pub runs: &'a [(usize, usize)],
}

/// The columns `cols` of the row-major `(n_rows, width)` matrix `x` at the rows `rows`, column-major: `out[c *
/// n_rows + r] = x[r * width + c]`, zero elsewhere. In blocks of 8 rows, so that each column's 8 values fill one
/// cache line of the output: a row-by-row copy wrote every value to another line (docs/speed.md, "The floor").
fn transpose_rows(
    x: &[f64],
    width: usize,
    n_rows: usize,
    rows: &[usize],
    cols: &[usize],
) -> Vec<f64> {
    let mut out = vec![0.0; width * n_rows];
    for block in rows.chunks(8) {
        for &c in cols {
            let dst = &mut out[c * n_rows..(c + 1) * n_rows];
            for &r in block {
                dst[r] = x[r * width + c];
            }
        }
    }
    out
}

/// Copy the upper triangle onto the lower one (the recursions leave rounding-level asymmetry).
fn symmetrise(a: &mut [f64], n: usize) {
    for r in 0..n {
        for s in 0..r {
            a[r * n + s] = a[s * n + r];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{close, problem, zeroed, Problem};

    /// Dense E_k (p, m, n) straight from the interpolation rule.
    fn dense_e(m: usize, centres: &[f64], p: usize) -> Vec<Vec<f64>> {
        let n = centres.len();
        let mut e = vec![vec![0.0; m * n]; p];
        for (j, &cj) in centres.iter().enumerate() {
            for i in 0..m {
                let d = (i as f64 - cj).abs();
                if d < p as f64 {
                    let k = d.floor() as usize;
                    let fr = d - d.floor();
                    e[k][i * n + j] += 1.0 - fr;
                    if fr > 0.0 && k + 1 < p {
                        e[k + 1][i * n + j] += fr;
                    }
                }
            }
        }
        e
    }

    struct Brute {
        rows: Vec<(usize, usize)>,
        y: Vec<f64>,
        u: Vec<f64>,
    }

    fn brute(pb: &Problem, o: Orders) -> Brute {
        let maxlag = o.na.max(o.delay + o.nb);
        let mut rows = Vec::new();
        for t in maxlag..pb.nt {
            if (t - maxlag..=t).all(|s| pb.valid_scans[s]) {
                for i in 0..pb.m {
                    if pb.valid_bins[i] {
                        rows.push((t, i));
                    }
                }
            }
        }
        Brute {
            rows,
            y: zeroed(&pb.y),
            u: zeroed(&pb.u),
        }
    }

    /// Explicit regressor rows of step 1 and step 3 and their normal equations.
    fn normal(phi: &[Vec<f64>], target: &[f64]) -> Normal {
        let l = phi.first().map_or(0, |r| r.len());
        let mut gram = vec![0.0; l * l];
        let mut rhs = vec![0.0; l];
        for (r, &y) in phi.iter().zip(target) {
            for a in 0..l {
                rhs[a] += r[a] * y;
                for b in 0..l {
                    gram[a * l + b] += r[a] * r[b];
                }
            }
        }
        Normal {
            gram,
            rhs,
            yty: target.iter().map(|v| v * v).sum(),
        }
    }

    fn brute_step1(pb: &Problem, o: Orders, c: &[f64]) -> Normal {
        let bf = brute(pb, o);
        let e = dense_e(pb.m, &pb.centres, pb.p);
        let (m, n) = (pb.m, pb.n);
        let w = |t: usize, i: usize| -> f64 {
            (0..n)
                .map(|j| (0..pb.p).map(|k| c[k] * e[k][i * n + j]).sum::<f64>() * bf.u[t * n + j])
                .sum()
        };
        let mut phi = Vec::new();
        let mut tg = Vec::new();
        for &(t, i) in &bf.rows {
            let mut r: Vec<f64> = (1..=o.na).map(|k| -bf.y[(t - k) * m + i]).collect();
            r.extend((0..=o.nb).map(|j| w(t - o.delay - j, i)));
            phi.push(r);
            tg.push(bf.y[t * m + i]);
        }
        normal(&phi, &tg)
    }

    fn brute_step3(pb: &Problem, o: Orders, a: &[f64], b: &[f64]) -> Normal {
        let bf = brute(pb, o);
        let e = dense_e(pb.m, &pb.centres, pb.p);
        let (m, n) = (pb.m, pb.n);
        let mut phi = Vec::new();
        let mut tg = Vec::new();
        for &(t, i) in &bf.rows {
            let z: Vec<f64> = (0..n)
                .map(|j| {
                    (0..=o.nb)
                        .map(|l| b[l] * bf.u[(t - o.delay - l) * n + j])
                        .sum()
                })
                .collect();
            phi.push(
                (0..pb.p)
                    .map(|k| (0..n).map(|j| e[k][i * n + j] * z[j]).sum())
                    .collect(),
            );
            tg.push(
                bf.y[t * m + i]
                    + (1..=o.na)
                        .map(|k| a[k - 1] * bf.y[(t - k) * m + i])
                        .sum::<f64>(),
            );
        }
        normal(&phi, &tg)
    }

    fn assert_normal_close(got: &Normal, want: &Normal, what: &str) {
        let scale = want.gram.iter().fold(want.yty.abs(), |s, v| s.max(v.abs()));
        assert_eq!(got.gram.len(), want.gram.len(), "{what}: gram size");
        for (k, (g, w)) in got.gram.iter().zip(&want.gram).enumerate() {
            assert!(close(*g, *w, scale, 1e-12), "{what}: gram[{k}] {g} vs {w}");
        }
        for (k, (g, w)) in got.rhs.iter().zip(&want.rhs).enumerate() {
            assert!(close(*g, *w, scale, 1e-12), "{what}: rhs[{k}] {g} vs {w}");
        }
        assert!(
            close(got.yty, want.yty, scale, 1e-12),
            "{what}: yty {} vs {}",
            got.yty,
            want.yty
        );
    }

    fn window(pb: &Problem, o: Orders) -> Window {
        let basis = Basis::new(pb.m, &pb.centres, pb.p).unwrap(); // ok: test
        Window::new(
            &pb.y,
            &pb.u,
            pb.nt,
            &basis,
            o,
            &pb.valid_bins,
            &pb.valid_scans,
        )
        .unwrap() // ok: test
    }

    fn cases() -> Vec<(Problem, Orders)> {
        vec![
            (
                problem(1, 14, 5, 40, 4, &[], &[]),
                Orders {
                    delay: 1,
                    na: 3,
                    nb: 2,
                },
            ),
            (
                problem(2, 17, 6, 60, 5, &[13, 14, 30], &[0, 7]),
                Orders {
                    delay: 2,
                    na: 4,
                    nb: 3,
                },
            ),
            (
                problem(3, 12, 4, 45, 3, &[20], &[11]),
                Orders {
                    delay: 1,
                    na: 0,
                    nb: 4,
                },
            ),
            (
                problem(4, 12, 4, 45, 6, &[5, 25], &[2]),
                Orders {
                    delay: 3,
                    na: 5,
                    nb: 0,
                },
            ),
            (
                problem(5, 9, 3, 30, 2, &[8], &[]),
                Orders {
                    delay: 1,
                    na: 0,
                    nb: 0,
                },
            ),
            (
                problem(6, 20, 7, 70, 7, &[40, 41, 42, 55], &[19, 3, 4]),
                Orders {
                    delay: 2,
                    na: 9,
                    nb: 1,
                },
            ),
        ]
    }

    #[test]
    fn step1_matches_explicit_regressor() {
        for (ci, (pb, o)) in cases().iter().enumerate() {
            let w = window(pb, *o);
            let c: Vec<f64> = (0..pb.p).map(|k| 1.0 / (1.0 + k as f64) - 0.1).collect();
            let got = w.step1(&c).unwrap(); // ok: test
            assert_normal_close(&got, &brute_step1(pb, *o, &c), &format!("case {ci} step1"));
            assert_eq!(w.n_rows(), brute(pb, *o).rows.len());
        }
    }

    #[test]
    fn step3_matches_explicit_regressor() {
        for (ci, (pb, o)) in cases().iter().enumerate() {
            let w = window(pb, *o);
            let a: Vec<f64> = (0..o.na).map(|k| 0.3 / (1.0 + k as f64)).collect();
            let b: Vec<f64> = (0..=o.nb).map(|k| 1.0 - 0.2 * k as f64).collect();
            let got = w.step3(&a, &b).unwrap(); // ok: test
            assert_normal_close(
                &got,
                &brute_step3(pb, *o, &a, &b),
                &format!("case {ci} step3"),
            );
        }
    }

    #[test]
    fn loss_agrees_with_both_quadratic_forms() {
        for (ci, (pb, o)) in cases().iter().enumerate() {
            let w = window(pb, *o);
            let a: Vec<f64> = (0..o.na).map(|k| -0.2 / (1.0 + k as f64)).collect();
            let b: Vec<f64> = (0..=o.nb).map(|k| 0.8 - 0.1 * k as f64).collect();
            let c: Vec<f64> = (0..pb.p).map(|k| 0.9 - 0.15 * k as f64).collect();
            let loss = w.loss(&a, &b, &c).unwrap(); // ok: test
            let quad = |nm: &Normal, x: &[f64]| {
                let l = x.len();
                let mut q = nm.yty;
                for r in 0..l {
                    q -= 2.0 * x[r] * nm.rhs[r];
                    for s in 0..l {
                        q += x[r] * nm.gram[r * l + s] * x[s];
                    }
                }
                q
            };
            let th: Vec<f64> = a.iter().chain(&b).copied().collect();
            let l1 = quad(&w.step1(&c).unwrap(), &th); // ok: test
            let l3 = quad(&w.step3(&a, &b).unwrap(), &c); // ok: test
            let scale = w.step1(&c).unwrap().yty; // ok: test
            assert!(
                close(loss, l1, scale, 1e-11),
                "case {ci}: {loss} vs step1 {l1}"
            );
            assert!(
                close(loss, l3, scale, 1e-11),
                "case {ci}: {loss} vs step3 {l3}"
            );
            let cov = w.residual_covariance(&a, &b, &c).unwrap(); // ok: test
            let mv = w.valid_bins().len();
            let tr: f64 = (0..mv).map(|i| cov[i * mv + i]).sum();
            let tu = w.usable_times().len() as f64;
            assert!(close(tr * tu, loss, loss, 1e-12), "case {ci}: trace");
        }
    }

    #[test]
    fn errors_name_the_argument() {
        let (pb, o) = &cases()[1];
        let basis = Basis::new(pb.m, &pb.centres, pb.p).unwrap(); // ok: test
        let bad = |r: Result<Window>| r.err().unwrap(); // ok: test
        let e = bad(Window::new(
            &pb.y[1..],
            &pb.u,
            pb.nt,
            &basis,
            *o,
            &pb.valid_bins,
            &pb.valid_scans,
        ));
        assert!(matches!(e, CoreError::Dimension { name: "y", .. }));
        let e = bad(Window::new(
            &pb.y,
            &pb.u,
            pb.nt,
            &basis,
            Orders { delay: 0, ..*o },
            &pb.valid_bins,
            &pb.valid_scans,
        ));
        assert!(matches!(
            e,
            CoreError::InvalidArgument { name: "delay", .. }
        ));
        let mut vb = pb.valid_bins.clone();
        vb[0] = true; // bin 0 holds NaN
        let e = bad(Window::new(
            &pb.y,
            &pb.u,
            pb.nt,
            &basis,
            *o,
            &vb,
            &pb.valid_scans,
        ));
        assert!(matches!(e, CoreError::NotFinite { name: "y", .. }));
        let w = window(pb, *o);
        assert!(matches!(
            w.step1(&[1.0]),
            Err(CoreError::Dimension { name: "c", .. })
        ));
        assert!(matches!(
            w.step3(&[0.0; 4], &[1.0]),
            Err(CoreError::Dimension { name: "b", .. })
        ));
        assert!(matches!(
            w.step3(&[f64::NAN; 4], &[1.0; 4]),
            Err(CoreError::NotFinite { name: "a", .. })
        ));
    }

    #[test]
    fn too_short_window_has_no_rows() {
        let pb = problem(9, 8, 3, 10, 3, &[], &[]);
        let w = window(
            &pb,
            Orders {
                delay: 1,
                na: 5,
                nb: 9,
            },
        );
        assert_eq!(w.n_rows(), 0);
        let nm = w.step1(&[1.0, 0.5, 0.2]).unwrap(); // ok: test
        assert!(nm.gram.iter().all(|v| *v == 0.0) && nm.yty == 0.0);
        assert_eq!(
            w.loss(&[0.0; 5], &[0.0; 10], &[1.0, 0.5, 0.2]).unwrap(), // ok: test
            0.0
        );
    }
}

#[cfg(test)]
mod prof {
    use super::*;
    use std::time::Instant;

    fn time<R>(name: &str, reps: usize, mut f: impl FnMut() -> R) {
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(f());
        }
        eprintln!(
            "{name:20} {:8.1} us",
            t.elapsed().as_secs_f64() * 1e6 / reps as f64
        );
    }

    #[test]
    #[ignore]
    fn prof_paper() {
        let (m, n, nt, p) = (222usize, 74usize, 400usize, 30usize);
        let mut rng = crate::testutil::Rng::new(1);
        let k = m as f64 / n as f64;
        let centres: Vec<f64> = (0..n).map(|j| k * j as f64 + (k - 1.0) / 2.0).collect();
        let basis = Basis::new(m, &centres, p).unwrap(); // ok: test
        let y = rng.vec(nt * m);
        let u = rng.vec(nt * n);
        let o = Orders {
            delay: 2,
            na: 20,
            nb: 50,
        };
        let w = Window::new(&y, &u, nt, &basis, o, &vec![true; m], &vec![true; nt]).unwrap(); // ok: test
        let c: Vec<f64> = (0..p).map(|q| (-(q as f64) / 5.0).exp()).collect();
        let g = basis.pair_values(&c).unwrap(); // ok: test
        let reps = 200;
        time("gt_y", reps, || w.gt_y(&g));
        time("gtg", reps, || w.gtg(&g));
        let mm = w.gtg(&g);
        time("band_apply", reps, || w.band_apply(&mm, &w.u_am, nt));
        let r = w.gt_y(&g);
        let v = w.band_apply(&mm, &w.u_am, nt);
        let uc = Channels {
            data: &w.u_am,
            n_time: nt,
        };
        let rc = Channels {
            data: &r,
            n_time: nt,
        };
        let vc = Channels {
            data: &v,
            n_time: nt,
        };
        time("syw", reps, || {
            let mut syw = vec![0.0; 21 * 51];
            lagged_products(
                rc,
                uc,
                &w.all_actuators,
                &w.runs,
                0,
                21,
                2,
                51,
                false,
                &mut syw,
            );
            syw
        });
        time("sww", reps, || {
            let mut sww = vec![0.0; 51 * 51];
            lagged_products(
                uc,
                vc,
                &w.all_actuators,
                &w.runs,
                2,
                51,
                2,
                51,
                true,
                &mut sww,
            );
            sww
        });
        time("step1", reps, || w.step1(&c).unwrap()); // ok: test
        let a: Vec<f64> = (0..20).map(|k| 0.01 * k as f64).collect();
        let b: Vec<f64> = (0..51).map(|k| 1.0 / (1.0 + k as f64)).collect();
        time("filtered_input", reps, || w.filtered_input(&b));
        time("filtered_target", reps, || w.filtered_target(&a));
        time("step3", reps, || w.step3(&a, &b).unwrap()); // ok: test
        time("residuals", reps, || w.residuals(&a, &b, &c).unwrap()); // ok: test
        time("temporal", 50, || {
            w.temporal_fit(&a, &c, 1e-4, 0.9999).unwrap() // ok: test
        });
        time("new", 50, || {
            let (vb, vs) = (vec![true; m], vec![true; nt]);
            Window::new(&y, &u, nt, &basis, o, &vb, &vs).unwrap() // ok: test
        });
    }
}
