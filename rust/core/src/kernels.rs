//! The vector kernels every hot loop is made of, each compiled twice: for the baseline target and, chosen at run
//! time, for AVX2 + FMA (x86-64). Both versions sum in the same fixed order (only the rounding of the fused
//! multiply-add differs), and nothing depends on the thread count.
//!
//! - [`combine`]: `out[t] (+)= sum_q c_q src[start_q + t]` — sparse operators applied to channel-major signals
//!   (`G^T y`, `M u`) and FIR filters (the starts are shifts of one signal);
//! - [`dots`]: `out[q] (+)= sum_t x[t] z[start_q + t]` — lagged correlations (starts `s0 - l`) and banded
//!   products of channels (starts `channel * len`);
//! - [`recursion_pq1`], [`recursion_pq2`]: the first-order recursions of the temporal fit.

// Register-blocked loops index several arrays by the same lane/group counter on purpose.
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

/// `a * b + c`, fused when `F`.
#[inline(always)]
fn fma<const F: bool>(a: f64, b: f64, c: f64) -> f64 {
    if F {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

#[cfg(target_arch = "x86_64")]
#[inline]
fn fast() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

/// Defines `$name(args)`: `$fast(args)` (an AVX2 + FMA function of module `avx`) when the CPU has them, else the
/// portable `$imp::<false>(args)`.
macro_rules! dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident => $imp:ident / $fast:ident ( $($a:ident : $t:ty),* $(,)? ) $(-> $r:ty)?) => {
        $(#[$m])*
        $vis fn $name($($a: $t),*) $(-> $r)? {
            #[cfg(target_arch = "x86_64")]
            {
                if fast() {
                    // SAFETY: `fast()` checked that the CPU supports AVX2 and FMA; the bounds are checked inside.
                    return unsafe { avx::$fast($($a),*) };
                }
            }
            $imp::<false>($($a),*)
        }
    };
}

// ---------------------------------------------------------------------------------------------------------------
// combine

#[inline(always)]
fn combine_block<const F: bool, const W: usize>(
    out: &mut [f64],
    coefs: &[f64],
    starts: &[usize],
    src: &[f64],
    t: usize,
    add: bool,
) {
    // Two accumulator sets (even and odd terms) keep enough independent chains in flight.
    let mut a0 = [0.0f64; W];
    let mut a1 = [0.0f64; W];
    if add {
        a0.copy_from_slice(&out[..W]);
    }
    let nq = coefs.len();
    let mut q = 0;
    while q + 2 <= nq {
        axpy_w::<F, W>(&mut a0, coefs[q], &src[starts[q] + t..][..W]);
        axpy_w::<F, W>(&mut a1, coefs[q + 1], &src[starts[q + 1] + t..][..W]);
        q += 2;
    }
    if q < nq {
        axpy_w::<F, W>(&mut a0, coefs[q], &src[starts[q] + t..][..W]);
    }
    for l in 0..W {
        out[l] = a0[l] + a1[l];
    }
}

/// `acc[l] += c * x[l]`, one vector loop.
#[inline(always)]
fn axpy_w<const F: bool, const W: usize>(acc: &mut [f64; W], c: f64, x: &[f64]) {
    let x = &x[..W];
    for l in 0..W {
        acc[l] = fma::<F>(c, x[l], acc[l]);
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn combine_rows_impl<const F: bool>(
    out: &mut [f64],
    stride: usize,
    len: usize,
    ptr: &[usize],
    coefs: &[f64],
    starts: &[usize],
    src: &[f64],
    add: bool,
) {
    let rows = ptr.len().saturating_sub(1);
    let nnz = ptr.last().copied().unwrap_or(0);
    if coefs.len() < nnz
        || starts.len() < nnz
        || ptr.windows(2).any(|w| w[0] > w[1])
        || starts[..nnz].iter().any(|&s| s + len > src.len())
        || (rows > 0 && (rows - 1) * stride + len > out.len())
    {
        panic!("combine: a window is out of range");
    }
    const W: usize = 16;
    let mut t = 0;
    // Time blocks outermost: the source windows of one block stay in L1 across all rows.
    while t + W <= len {
        for r in 0..rows {
            let e = ptr[r]..ptr[r + 1];
            let o = &mut out[r * stride + t..][..W];
            combine_block::<F, W>(o, &coefs[e.clone()], &starts[e], src, t, add);
        }
        t += W;
    }
    if t + 8 <= len {
        for r in 0..rows {
            let e = ptr[r]..ptr[r + 1];
            let o = &mut out[r * stride + t..][..8];
            combine_block::<F, 8>(o, &coefs[e.clone()], &starts[e], src, t, add);
        }
        t += 8;
    }
    if t < len {
        for r in 0..rows {
            for tt in t..len {
                let mut acc = if add { out[r * stride + tt] } else { 0.0 };
                for e in ptr[r]..ptr[r + 1] {
                    acc = fma::<F>(coefs[e], src[starts[e] + tt], acc);
                }
                out[r * stride + tt] = acc;
            }
        }
    }
}

dispatch! {
    /// For every row `r < ptr.len() - 1` (terms `ptr[r] .. ptr[r + 1]`, compressed rows):
    /// `out[r * stride + t] = sum_e coefs[e] * src[starts[e] + t]` for `t < len` (`add`: `+=`). The terms of a
    /// row are summed in a fixed order (even and odd terms apart, then added). Panics if a window is out of
    /// range.
    pub fn combine_rows => combine_rows_impl / combine_rows(out: &mut [f64], stride: usize, len: usize, ptr: &[usize], coefs: &[f64], starts: &[usize], src: &[f64], add: bool)
}

/// One row of [`combine_rows`]: `out[t] = sum_q coefs[q] * src[starts[q] + t]` (`add`: `+=`).
pub fn combine(out: &mut [f64], coefs: &[f64], starts: &[usize], src: &[f64], add: bool) {
    let nq = coefs.len().min(starts.len());
    let len = out.len();
    combine_rows(out, len, len, &[0, nq], coefs, starts, src, add);
}

// ---------------------------------------------------------------------------------------------------------------
// dots

/// `acc[k] += x[k] * z[k]`, one vector loop.
#[inline(always)]
fn fma8<const F: bool>(acc: &mut [f64; 8], x: &[f64], z: &[f64]) {
    let (x, z) = (&x[..8], &z[..8]);
    for k in 0..8 {
        acc[k] = fma::<F>(x[k], z[k], acc[k]);
    }
}

#[inline(always)]
fn reduce8(a: &[f64; 8]) -> f64 {
    ((a[0] + a[4]) + (a[2] + a[6])) + ((a[1] + a[5]) + (a[3] + a[7]))
}

#[inline(always)]
fn dots_impl<const F: bool>(x: &[f64], z: &[f64], starts: &[usize], out: &mut [f64], add: bool) {
    let len = x.len();
    if starts.iter().any(|&s| s + len > z.len()) || out.len() < starts.len() {
        panic!("dots: a window is out of range");
    }
    let n8 = len / 8 * 8;
    let mut q = 0;
    while q + 4 <= starts.len() {
        let s: [usize; 4] = [starts[q], starts[q + 1], starts[q + 2], starts[q + 3]];
        let z0 = &z[s[0]..s[0] + len];
        let z1 = &z[s[1]..s[1] + len];
        let z2 = &z[s[2]..s[2] + len];
        let z3 = &z[s[3]..s[3] + len];
        let (mut c0, mut c1, mut c2, mut c3) = ([0.0f64; 8], [0.0f64; 8], [0.0f64; 8], [0.0f64; 8]);
        let mut t = 0;
        while t < n8 {
            let xv = &x[t..][..8];
            fma8::<F>(&mut c0, xv, &z0[t..][..8]);
            fma8::<F>(&mut c1, xv, &z1[t..][..8]);
            fma8::<F>(&mut c2, xv, &z2[t..][..8]);
            fma8::<F>(&mut c3, xv, &z3[t..][..8]);
            t += 8;
        }
        let acc = [c0, c1, c2, c3];
        let zs = [z0, z1, z2, z3];
        for r in 0..4 {
            let mut tail = 0.0;
            for tt in n8..len {
                tail = fma::<F>(x[tt], zs[r][tt], tail);
            }
            let v = reduce8(&acc[r]) + tail;
            if add {
                out[q + r] += v;
            } else {
                out[q + r] = v;
            }
        }
        q += 4;
    }
    while q < starts.len() {
        let zq = &z[starts[q]..starts[q] + len];
        let (mut c0, mut c1) = ([0.0f64; 8], [0.0f64; 8]);
        let n16 = len / 16 * 16;
        let mut t = 0;
        while t < n16 {
            fma8::<F>(&mut c0, &x[t..][..8], &zq[t..][..8]);
            fma8::<F>(&mut c1, &x[t + 8..][..8], &zq[t + 8..][..8]);
            t += 16;
        }
        let acc = [c0, c1];
        let mut tail = 0.0;
        for tt in n16..len {
            tail = fma::<F>(x[tt], zq[tt], tail);
        }
        let v = (reduce8(&acc[0]) + reduce8(&acc[1])) + tail;
        if add {
            out[q] += v;
        } else {
            out[q] = v;
        }
        q += 1;
    }
}

dispatch! {
    /// `out[q] = sum_t x[t] * z[starts[q] + t]` for `q < starts.len()` (`add`: `out[q] += ...`). Four windows
    /// at a time share each load of `x`. Panics if a window leaves `z`.
    pub fn dots => dots_impl / dots(x: &[f64], z: &[f64], starts: &[usize], out: &mut [f64], add: bool)
}

/// `x . y` over the common length.
pub fn dot(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len().min(y.len());
    let mut out = [0.0];
    dots(&x[..n], &y[..n], &[0], &mut out, false);
    out[0]
}

// ---------------------------------------------------------------------------------------------------------------
// recursion of the temporal fit

/// Width of one actuator block of the recursion.
const RW: usize = 8;

#[inline(always)]
fn recursion_block<const F: bool, const K: usize>(
    fs: &[f64; K],
    n: usize,
    a0: usize,
    s: &[f64],
    ms: &[f64],
    gy: &[f64],
    n_pre: usize,
    n_times: usize,
    p: &mut [[f64; RW]; K],
    q: &mut [[f64; RW]; K],
) {
    let mut x = [[0.0f64; RW]; K];
    let mut v = [[0.0f64; RW]; K];
    for t in 0..n_times {
        let row = t * n + a0;
        let st = &s[row..][..RW];
        let mst = &ms[row..][..RW];
        for k in 0..K {
            for l in 0..RW {
                x[k][l] = fma::<F>(fs[k], x[k][l], st[l]);
                v[k][l] = fma::<F>(fs[k], v[k][l], mst[l]);
            }
        }
        if t >= n_pre {
            let gr = (t - n_pre) * n + a0;
            let gt = &gy[gr..][..RW];
            for k in 0..K {
                for l in 0..RW {
                    p[k][l] = fma::<F>(gt[l], x[k][l], p[k][l]);
                    q[k][l] = fma::<F>(x[k][l], v[k][l], q[k][l]);
                }
            }
        }
    }
}

#[inline(always)]
fn check_recursion(n_pad: usize, s: &[f64], ms: &[f64], gy: &[f64], n_pre: usize) -> usize {
    if n_pad == 0 {
        return 0;
    }
    let n_times = s.len() / n_pad;
    if n_pad % RW != 0
        || s.len() != n_times * n_pad
        || ms.len() != s.len()
        || n_pre > n_times
        || gy.len() != (n_times - n_pre) * n_pad
    {
        panic!("recursion_pq: inconsistent sizes");
    }
    n_times
}

fn recursion_pq_impl<const F: bool, const K: usize>(
    fs: &[f64; K],
    n_pad: usize,
    s: &[f64],
    ms: &[f64],
    gy: &[f64],
    n_pre: usize,
    pq: &mut [[f64; 2]; K],
) {
    let n_times = check_recursion(n_pad, s, ms, gy, n_pre);
    let n_pre = n_pre.min(n_times);
    let mut p = [[0.0f64; RW]; K];
    let mut q = [[0.0f64; RW]; K];
    let mut a0 = 0;
    while a0 < n_pad {
        recursion_block::<F, K>(fs, n_pad, a0, s, ms, gy, n_pre, n_times, &mut p, &mut q);
        a0 += RW;
    }
    for k in 0..K {
        pq[k][0] += reduce8(&p[k]);
        pq[k][1] += reduce8(&q[k]);
    }
}

fn recursion_pq1_impl<const F: bool>(
    fs: &[f64; 1],
    n_pad: usize,
    s: &[f64],
    ms: &[f64],
    gy: &[f64],
    n_pre: usize,
    pq: &mut [[f64; 2]; 1],
) {
    recursion_pq_impl::<F, 1>(fs, n_pad, s, ms, gy, n_pre, pq)
}

fn recursion_pq2_impl<const F: bool>(
    fs: &[f64; 2],
    n_pad: usize,
    s: &[f64],
    ms: &[f64],
    gy: &[f64],
    n_pre: usize,
    pq: &mut [[f64; 2]; 2],
) {
    recursion_pq_impl::<F, 2>(fs, n_pad, s, ms, gy, n_pre, pq)
}

dispatch! {
    /// For one run: `x(t) = f x(t-1) + s(t)`, `v(t) = f v(t-1) + ms(t)` from zero state over the `n_times` rows
    /// of the time-major `(n_times, n_pad)` arrays `s`, `ms` (`n_pad` a multiple of 8, padding zero); adds
    /// `P = sum_{t >= n_pre} gy(t - n_pre) . x(t)` and `Q = sum_{t >= n_pre} x(t) . v(t)` to `pq[0]`, `pq[1]`.
    /// The per-lane sums over time are reduced in a fixed order at the end.
    pub fn recursion_pq1 => recursion_pq1_impl / recursion_pq1(fs: &[f64; 1], n_pad: usize, s: &[f64], ms: &[f64], gy: &[f64], n_pre: usize, pq: &mut [[f64; 2]; 1])
}

dispatch! {
    /// [`recursion_pq1`] for two values of `f` in one pass.
    pub fn recursion_pq2 => recursion_pq2_impl / recursion_pq2(fs: &[f64; 2], n_pad: usize, s: &[f64], ms: &[f64], gy: &[f64], n_pre: usize, pq: &mut [[f64; 2]; 2])
}

// ---------------------------------------------------------------------------------------------------------------
// banded Cholesky: a panel's update of the rows below it

/// For `t = 0 ..= last_t`: `data[row0 + t * stride - t ..][..=t] -= sum_q cols[q][t] * cols[q][..=t]`, the
/// rank-4 update that a panel of four columns of a banded Cholesky factor (`crate::banded`, lower band by rows:
/// row `i`'s slots `bw - t ..= bw` hold columns `r0 ..= i`) makes to the rows below it. Each entry's four terms
/// are taken from the last column to the first.
#[inline(always)]
fn band_panel_update_impl<const F: bool>(
    data: &mut [f64],
    row0: usize,
    stride: usize,
    last_t: usize,
    cols: [&[f64]; 4],
) {
    let [b0, b1, b2, b3] = cols;
    for t in 0..=last_t {
        let (c0, c1, c2, c3) = (-b0[t], -b1[t], -b2[t], -b3[t]);
        let start = row0 + t * stride - t;
        let row = &mut data[start..=start + t];
        let cols = b0[..=t]
            .iter()
            .zip(&b1[..=t])
            .zip(b2[..=t].iter().zip(&b3[..=t]));
        for (a, ((x0, x1), (x2, x3))) in row.iter_mut().zip(cols) {
            *a = fma::<F>(
                c0,
                *x0,
                fma::<F>(c1, *x1, fma::<F>(c2, *x2, fma::<F>(c3, *x3, *a))),
            );
        }
    }
}

dispatch! {
    /// See [`band_panel_update_impl`]; panics if a row or a column is out of range.
    pub fn band_panel_update => band_panel_update_impl / band_panel_update(data: &mut [f64], row0: usize, stride: usize, last_t: usize, cols: [&[f64]; 4])
}

/// The AVX2 + FMA versions (explicit intrinsics: the auto-vectoriser picks the wrong dimension for the
/// register-blocked loops). Same blocking and summation order per lane as the portable versions.
#[cfg(target_arch = "x86_64")]
mod avx {
    use super::{reduce8, RW};
    use std::arch::x86_64::*;

    #[inline(always)]
    unsafe fn ld(p: *const f64) -> __m256d {
        _mm256_loadu_pd(p)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m256d, b: __m256d, c: __m256d) -> __m256d {
        _mm256_fmadd_pd(a, b, c)
    }
    /// `reduce8` of the lanes `[lo, hi]`.
    #[inline(always)]
    unsafe fn red(lo: __m256d, hi: __m256d) -> f64 {
        let mut a = [0.0f64; 8];
        _mm256_storeu_pd(a.as_mut_ptr(), lo);
        _mm256_storeu_pd(a.as_mut_ptr().add(4), hi);
        reduce8(&a)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dots(x: &[f64], z: &[f64], starts: &[usize], out: &mut [f64], add: bool) {
        let len = x.len();
        if starts.iter().any(|&s| s + len > z.len()) || out.len() < starts.len() {
            panic!("dots: a window is out of range");
        }
        let xp = x.as_ptr();
        let n8 = len / 8 * 8;
        let mut q = 0;
        while q + 4 <= starts.len() {
            let zp = [
                z.as_ptr().add(starts[q]),
                z.as_ptr().add(starts[q + 1]),
                z.as_ptr().add(starts[q + 2]),
                z.as_ptr().add(starts[q + 3]),
            ];
            let mut acc = [_mm256_setzero_pd(); 8];
            let mut t = 0;
            while t < n8 {
                let x0 = ld(xp.add(t));
                let x1 = ld(xp.add(t + 4));
                for r in 0..4 {
                    acc[2 * r] = fmadd(x0, ld(zp[r].add(t)), acc[2 * r]);
                    acc[2 * r + 1] = fmadd(x1, ld(zp[r].add(t + 4)), acc[2 * r + 1]);
                }
                t += 8;
            }
            for r in 0..4 {
                let mut tail = 0.0f64;
                for tt in n8..len {
                    tail = (*xp.add(tt)).mul_add(*zp[r].add(tt), tail);
                }
                let v = red(acc[2 * r], acc[2 * r + 1]) + tail;
                if add {
                    out[q + r] += v;
                } else {
                    out[q + r] = v;
                }
            }
            q += 4;
        }
        let n16 = len / 16 * 16;
        while q < starts.len() {
            let zq = z.as_ptr().add(starts[q]);
            let mut acc = [_mm256_setzero_pd(); 4];
            let mut t = 0;
            while t < n16 {
                for h in 0..4 {
                    acc[h] = fmadd(ld(xp.add(t + 4 * h)), ld(zq.add(t + 4 * h)), acc[h]);
                }
                t += 16;
            }
            let mut tail = 0.0f64;
            for tt in n16..len {
                tail = (*xp.add(tt)).mul_add(*zq.add(tt), tail);
            }
            let v = (red(acc[0], acc[1]) + red(acc[2], acc[3])) + tail;
            if add {
                out[q] += v;
            } else {
                out[q] = v;
            }
            q += 1;
        }
    }

    /// One block of `4 * G` times of one row (terms `coefs`, `starts`), even and odd terms apart.
    #[inline(always)]
    unsafe fn combine_block<const G: usize>(
        o: *mut f64,
        coefs: &[f64],
        starts: &[usize],
        src: *const f64,
        t: usize,
        add: bool,
    ) {
        let mut a = [_mm256_setzero_pd(); G];
        let mut b = [_mm256_setzero_pd(); G];
        if add {
            for g in 0..G {
                a[g] = ld(o.add(4 * g));
            }
        }
        let nq = coefs.len();
        let mut q = 0;
        while q + 2 <= nq {
            let (c0, c1) = (_mm256_set1_pd(coefs[q]), _mm256_set1_pd(coefs[q + 1]));
            let (p0, p1) = (src.add(starts[q] + t), src.add(starts[q + 1] + t));
            for g in 0..G {
                a[g] = fmadd(c0, ld(p0.add(4 * g)), a[g]);
                b[g] = fmadd(c1, ld(p1.add(4 * g)), b[g]);
            }
            q += 2;
        }
        if q < nq {
            let c0 = _mm256_set1_pd(coefs[q]);
            let p0 = src.add(starts[q] + t);
            for g in 0..G {
                a[g] = fmadd(c0, ld(p0.add(4 * g)), a[g]);
            }
        }
        for g in 0..G {
            _mm256_storeu_pd(o.add(4 * g), _mm256_add_pd(a[g], b[g]));
        }
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn combine_rows(
        out: &mut [f64],
        stride: usize,
        len: usize,
        ptr: &[usize],
        coefs: &[f64],
        starts: &[usize],
        src: &[f64],
        add: bool,
    ) {
        let rows = ptr.len().saturating_sub(1);
        let nnz = ptr.last().copied().unwrap_or(0);
        if coefs.len() < nnz
            || starts.len() < nnz
            || ptr.windows(2).any(|w| w[0] > w[1])
            || starts[..nnz].iter().any(|&s| s + len > src.len())
            || (rows > 0 && (rows - 1) * stride + len > out.len())
        {
            panic!("combine: a window is out of range");
        }
        let (op, sp) = (out.as_mut_ptr(), src.as_ptr());
        let mut t = 0;
        while t + 16 <= len {
            for r in 0..rows {
                let e = ptr[r]..ptr[r + 1];
                combine_block::<4>(
                    op.add(r * stride + t),
                    &coefs[e.clone()],
                    &starts[e],
                    sp,
                    t,
                    add,
                );
            }
            t += 16;
        }
        if t + 8 <= len {
            for r in 0..rows {
                let e = ptr[r]..ptr[r + 1];
                combine_block::<2>(
                    op.add(r * stride + t),
                    &coefs[e.clone()],
                    &starts[e],
                    sp,
                    t,
                    add,
                );
            }
            t += 8;
        }
        if t < len {
            for r in 0..rows {
                for tt in t..len {
                    let o = op.add(r * stride + tt);
                    let mut acc = if add { *o } else { 0.0 };
                    for e in ptr[r]..ptr[r + 1] {
                        acc = coefs[e].mul_add(*sp.add(starts[e] + tt), acc);
                    }
                    *o = acc;
                }
            }
        }
    }

    /// The recursion for `K` values of `f` over `H` groups of four actuators starting at column `col`; the
    /// per-lane sums continue `pacc`/`qacc` (`[f][lanes 0-3, 4-7]`, group `h` is half `half0 + h`).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn rec_groups<const K: usize, const H: usize>(
        fv: &[__m256d; K],
        n: usize,
        col: usize,
        half0: usize,
        s: *const f64,
        ms: *const f64,
        gy: *const f64,
        n_pre: usize,
        n_times: usize,
        pacc: &mut [[__m256d; 2]; K],
        qacc: &mut [[__m256d; 2]; K],
    ) {
        let mut x = [[_mm256_setzero_pd(); H]; K];
        let mut v = [[_mm256_setzero_pd(); H]; K];
        let mut p = [[_mm256_setzero_pd(); H]; K];
        let mut q = [[_mm256_setzero_pd(); H]; K];
        for k in 0..K {
            for h in 0..H {
                p[k][h] = pacc[k][half0 + h];
                q[k][h] = qacc[k][half0 + h];
            }
        }
        for t in 0..n_pre {
            let row = t * n + col;
            for h in 0..H {
                let (st, mst) = (ld(s.add(row + 4 * h)), ld(ms.add(row + 4 * h)));
                for k in 0..K {
                    x[k][h] = fmadd(fv[k], x[k][h], st);
                    v[k][h] = fmadd(fv[k], v[k][h], mst);
                }
            }
        }
        for t in n_pre..n_times {
            let row = t * n + col;
            let grow = (t - n_pre) * n + col;
            for h in 0..H {
                let (st, mst) = (ld(s.add(row + 4 * h)), ld(ms.add(row + 4 * h)));
                let gt = ld(gy.add(grow + 4 * h));
                for k in 0..K {
                    x[k][h] = fmadd(fv[k], x[k][h], st);
                    v[k][h] = fmadd(fv[k], v[k][h], mst);
                    p[k][h] = fmadd(gt, x[k][h], p[k][h]);
                    q[k][h] = fmadd(x[k][h], v[k][h], q[k][h]);
                }
            }
        }
        for k in 0..K {
            for h in 0..H {
                pacc[k][half0 + h] = p[k][h];
                qacc[k][half0 + h] = q[k][h];
            }
        }
    }

    #[inline(always)]
    unsafe fn recursion<const K: usize, const H: usize>(
        fs: &[f64; K],
        n_pad: usize,
        s: &[f64],
        ms: &[f64],
        gy: &[f64],
        n_pre: usize,
        pq: &mut [[f64; 2]; K],
    ) {
        let n_times = super::check_recursion(n_pad, s, ms, gy, n_pre);
        let fv: [__m256d; K] = std::array::from_fn(|k| _mm256_set1_pd(fs[k]));
        let mut pacc = [[_mm256_setzero_pd(); 2]; K];
        let mut qacc = [[_mm256_setzero_pd(); 2]; K];
        let (sp, msp, gp) = (s.as_ptr(), ms.as_ptr(), gy.as_ptr());
        let mut col = 0;
        while col < n_pad {
            let mut half = 0;
            while half < RW / 4 {
                rec_groups::<K, H>(
                    &fv,
                    n_pad,
                    col + 4 * half,
                    half,
                    sp,
                    msp,
                    gp,
                    n_pre,
                    n_times,
                    &mut pacc,
                    &mut qacc,
                );
                half += H;
            }
            col += RW;
        }
        for k in 0..K {
            pq[k][0] += red(pacc[k][0], pacc[k][1]);
            pq[k][1] += red(qacc[k][0], qacc[k][1]);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn recursion_pq1(
        fs: &[f64; 1],
        n_pad: usize,
        s: &[f64],
        ms: &[f64],
        gy: &[f64],
        n_pre: usize,
        pq: &mut [[f64; 2]; 1],
    ) {
        recursion::<1, 2>(fs, n_pad, s, ms, gy, n_pre, pq)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn recursion_pq2(
        fs: &[f64; 2],
        n_pad: usize,
        s: &[f64],
        ms: &[f64],
        gy: &[f64],
        n_pre: usize,
        pq: &mut [[f64; 2]; 2],
    ) {
        recursion::<2, 1>(fs, n_pad, s, ms, gy, n_pre, pq)
    }

    /// The portable loop compiled for AVX2 + FMA (it vectorises along the row as it stands).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn band_panel_update(
        data: &mut [f64],
        row0: usize,
        stride: usize,
        last_t: usize,
        cols: [&[f64]; 4],
    ) {
        super::band_panel_update_impl::<true>(data, row0, stride, last_t, cols)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signal(n: usize, seed: f64) -> Vec<f64> {
        (0..n)
            .map(|i| ((i as f64 + seed) * 0.7311).sin() + 0.3 * ((i as f64) * seed).cos())
            .collect()
    }

    #[test]
    fn combine_and_dots_match_plain_loops() {
        let src = signal(300, 0.4);
        for len in [0usize, 1, 7, 8, 31, 32, 45, 77, 200] {
            let coefs = [0.5, -1.25, 2.0, 0.1, 3.0];
            let starts = [0usize, 3, 17, 50, 99];
            let mut out = vec![1.0; len];
            combine(&mut out, &coefs, &starts, &src, true);
            let mut out0 = vec![0.0; len];
            combine(&mut out0, &coefs, &starts, &src, false);
            for t in 0..len {
                let want: f64 = coefs.iter().zip(&starts).map(|(c, s)| c * src[s + t]).sum();
                assert!((out0[t] - want).abs() < 1e-12, "len {len} t {t}");
                assert!((out[t] - 1.0 - want).abs() < 1e-12);
            }
            let x = signal(len, 1.3);
            let st: Vec<usize> = (0..11).map(|k| 90 - 7 * k).collect();
            let mut d = vec![0.5; st.len()];
            dots(&x, &src, &st, &mut d, true);
            for (q, &s) in st.iter().enumerate() {
                let want: f64 = (0..len).map(|t| x[t] * src[s + t]).sum();
                assert!((d[q] - 0.5 - want).abs() < 1e-12, "len {len} q {q}");
            }
            let want: f64 = x.iter().zip(&src).map(|(a, b)| a * b).sum();
            assert!((dot(&x, &src) - want).abs() < 1e-12);
        }
    }

    #[test]
    fn fused_and_plain_versions_agree() {
        let src = signal(500, 0.9);
        let x = signal(123, 0.2);
        let st = [0usize, 5, 9, 100, 377];
        let (mut a, mut b) = (vec![0.0; 5], vec![0.0; 5]);
        dots_impl::<true>(&x, &src, &st, &mut a, false);
        dots_impl::<false>(&x, &src, &st, &mut b, false);
        for q in 0..5 {
            assert!((a[q] - b[q]).abs() < 1e-12 * (1.0 + b[q].abs()));
        }
    }

    #[test]
    fn recursion_matches_plain_loop() {
        let (n, nt, n_pre) = (16, 37, 5);
        let s = signal(n * nt, 0.3);
        let ms = signal(n * nt, 1.1);
        let gy = signal(n * (nt - n_pre), 2.2);
        let fs = [0.1, 0.5, 0.9, 0.9999];
        let mut pq4 = [[0.0; 2]; 4];
        for h in 0..2 {
            let mut two = [[0.0; 2]; 2];
            recursion_pq2(
                &[fs[2 * h], fs[2 * h + 1]],
                n,
                &s,
                &ms,
                &gy,
                n_pre,
                &mut two,
            );
            pq4[2 * h..2 * h + 2].copy_from_slice(&two);
        }
        for (k, &f) in fs.iter().enumerate() {
            let mut pq1 = [[0.0; 2]; 1];
            recursion_pq1(&[f], n, &s, &ms, &gy, n_pre, &mut pq1);
            let (mut p, mut q) = (0.0, 0.0);
            let mut x = vec![0.0; n];
            let mut v = vec![0.0; n];
            for t in 0..nt {
                for a in 0..n {
                    x[a] = f * x[a] + s[t * n + a];
                    v[a] = f * v[a] + ms[t * n + a];
                    if t >= n_pre {
                        p += gy[(t - n_pre) * n + a] * x[a];
                        q += x[a] * v[a];
                    }
                }
            }
            for got in [pq4[k], pq1[0]] {
                assert!((got[0] - p).abs() < 1e-10 * (1.0 + p.abs()));
                assert!((got[1] - q).abs() < 1e-10 * (1.0 + q.abs()));
            }
        }
    }
}

#[cfg(test)]
mod prof {
    use super::*;
    use std::time::Instant;
    #[test]
    #[ignore]
    fn prof_kernels() {
        eprintln!("fast = {}", fast());
        let x: Vec<f64> = (0..348).map(|v| (v as f64).sin()).collect();
        let z: Vec<f64> = (0..400).map(|v| (v as f64).cos()).collect();
        let starts: Vec<usize> = (0..51).map(|l| 51 - l).collect();
        let mut out = vec![0.0; 51];
        let reps = 20000;
        for (name, f) in [("fast", true), ("plain", false)] {
            let t = Instant::now();
            for _ in 0..reps {
                if f {
                    dots(&x, &z, &starts, &mut out, true)
                } else {
                    dots_impl::<false>(&x, &z, &starts, &mut out, true)
                }
                std::hint::black_box(&mut out);
            }
            let el = t.elapsed().as_secs_f64() / reps as f64;
            eprintln!(
                "dots {name}: {:.2} us, {:.2} GFMA/s",
                el * 1e6,
                51.0 * 348.0 / el / 1e9
            );
        }
        let src: Vec<f64> = (0..222 * 400).map(|v| (v as f64).sin()).collect();
        let coefs = vec![0.3; 60];
        let st: Vec<usize> = (0..60).map(|i| i * 400).collect();
        let mut o = vec![0.0; 400];
        let t = Instant::now();
        for _ in 0..reps {
            combine(&mut o, &coefs, &st, &src, false);
            std::hint::black_box(&mut o);
        }
        let el = t.elapsed().as_secs_f64() / reps as f64;
        eprintln!(
            "combine: {:.2} us, {:.2} GFMA/s",
            el * 1e6,
            60.0 * 400.0 / el / 1e9
        );
    }
}
