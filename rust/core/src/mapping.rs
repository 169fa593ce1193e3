//! The mapping error's criterion of one window (`cdmpm.alignment`), in actuator space.
//!
//! With `(a, b)` held, the window's model is `A(q) y(t) = G(c; mapping) z(t) + e(t)`, `z(t) = B(q) u(t - d)`.
//! Everything the search over the mapping needs comes from `Z = sum_t z z'` (n x n), `C = sum_t (A y) z'` (m x n)
//! and `y'y = sum_t |A y|^2`, formed once per window ([`mapping_products`]):
//!
//! - [`mapping_loss`]: `L = y'y - 2 <G, C> + <G Z, G> + c' P c` with the even Catmull-Rom cubic through the knots
//!   (smooth in the centres, so the criterion has a curvature at zero shift), and on request its gradient in
//!   `(delta0, edge shift, c)` and the Gauss-Newton blocks `J_theta' J_theta`, `J_theta' J_c`;
//! - [`mapping_normal`]: step 3's regularised normal equations at a mapping with the identification's linear
//!   basis ([`Basis`]), `sum_i E_i' Z E_i + P` and `<E_k, C>`.
//!
//! `G` is never dense: each actuator reaches `2 p` bins, and `G Z` is needed only where `G` is not zero, so a
//! criterion costs `O(sum over bins of (pairs in the bin)^2)`. The NumPy
//! `cdmpm.alignment.AlignmentProblem` (its `backend="numpy"`) is the oracle: the same values to rounding.

use crate::basis::Basis;
use crate::error::{check_finite, check_len, CoreError, Result};
use faer::Mat;

/// `(Z, C, y'y)` of the window: `Z` row-major (n, n), `C` row-major (bins used, n).
pub struct Products {
    pub z: Vec<f64>,
    pub c: Vec<f64>,
    pub yty: f64,
}

/// `(Z, C, y'y)` ([module docs](self)) of `y` (row-major `(n_scans, n_bins)`, zeros where not used), `u`
/// (row-major `(n_scans, n)`), `A`'s coefficients `a` (lags 1..), `B`'s `b` (lags 0..), the delay, the usable
/// times (each at least `max(len(a), delay + len(b) - 1)`) and the bins used.
#[allow(clippy::too_many_arguments)]
pub fn mapping_products(
    y: &[f64],
    u: &[f64],
    n_scans: usize,
    a: &[f64],
    b: &[f64],
    delay: usize,
    times: &[usize],
    valid_bins: &[bool],
) -> Result<Products> {
    let m_all = valid_bins.len();
    check_len("y", y.len(), n_scans * m_all)?;
    if n_scans == 0 || u.len() % n_scans != 0 {
        return Err(CoreError::Dimension {
            name: "u",
            expected: format!("({n_scans}, n_actuators)"),
            got: format!("{} values", u.len()),
        });
    }
    let n = u.len() / n_scans;
    check_finite("a", a, 0)?;
    check_finite("b", b, 1)?;
    let maxlag = a.len().max(delay + b.len() - 1);
    if let Some(&t) = times.iter().find(|&&t| t < maxlag || t >= n_scans) {
        return Err(CoreError::InvalidArgument {
            name: "times",
            value: t.to_string(),
            reason: format!("every usable time must be in {maxlag}..{n_scans}"),
        });
    }
    let bins: Vec<usize> = (0..m_all).filter(|&i| valid_bins[i]).collect();
    let (mv, nt) = (bins.len(), times.len());
    // A y and z at the usable times.
    let ay = Mat::from_fn(nt, mv, |r, col| {
        let (t, i) = (times[r], bins[col]);
        let mut v = y[t * m_all + i];
        for (k, &ak) in a.iter().enumerate() {
            v += ak * y[(t - k - 1) * m_all + i];
        }
        v
    });
    let zt = Mat::from_fn(nt, n, |r, j| {
        let s = times[r] - delay;
        b.iter()
            .enumerate()
            .map(|(k, &bk)| bk * u[(s - k) * n + j])
            .sum::<f64>()
    });
    let zz = zt.transpose() * &zt;
    let cm = ay.transpose() * &zt;
    let mut yty = 0.0;
    for col in 0..mv {
        for r in 0..nt {
            yty += ay[(r, col)] * ay[(r, col)];
        }
    }
    Ok(Products {
        z: (0..n * n).map(|k| zz[(k / n, k % n)]).collect(),
        c: (0..mv * n).map(|k| cm[(k / n, k % n)]).collect(),
        yty,
    })
}

/// The criterion at one mapping and its derivatives ([`mapping_loss`]).
#[derive(Debug, Clone)]
pub struct MappingLoss {
    pub value: f64,
    /// Gradient in `(delta0, edge shift, c)`, `2 + p` entries (empty without derivatives).
    pub grad: Vec<f64>,
    /// `J_theta' J_theta`, row-major (2, 2), symmetrised.
    pub jj: [f64; 4],
    /// `J_theta' J_c`, row-major (2, p).
    pub jk: Vec<f64>,
}

/// One (bin, actuator) pair of the cubic basis.
struct Entry {
    bin: usize,
    actuator: usize,
    /// Knots `|k0 - 1|, k0, k0 + 1, k0 + 2` (`usize::MAX`: past the last knot, a zero).
    knots: [usize; 4],
    w: [f64; 4],
    g: f64,
    slope: f64,
}

/// The Catmull-Rom weights on knots `k0 - 1 .. k0 + 2` at fraction `t` past `k0`, and their slopes.
fn catmull_rom(t: f64) -> ([f64; 4], [f64; 4]) {
    let (t2, t3) = (t * t, t * t * t);
    (
        [
            0.5 * (-t + 2.0 * t2 - t3),
            0.5 * (2.0 - 5.0 * t2 + 3.0 * t3),
            0.5 * (t + 4.0 * t2 - 3.0 * t3),
            0.5 * (-t2 + t3),
        ],
        [
            0.5 * (-1.0 + 4.0 * t - 3.0 * t2),
            0.5 * (-10.0 * t + 9.0 * t2),
            0.5 * (1.0 + 8.0 * t - 9.0 * t2),
            0.5 * (-2.0 * t + 3.0 * t2),
        ],
    )
}

fn check_problem(
    bins: &[f64],
    centres: &[f64],
    c: &[f64],
    z: &[f64],
    cm: &[f64],
    penalty: &[f64],
) -> Result<()> {
    let (m, n, p) = (bins.len(), centres.len(), c.len());
    check_finite("bins", bins, 1)?;
    check_finite("centres", centres, 1)?;
    check_finite("c", c, 1)?;
    if c.len() < 2 {
        return Err(CoreError::InvalidArgument {
            name: "c",
            value: c.len().to_string(),
            reason: "needs at least 2 knots".into(),
        });
    }
    check_len("Z", z.len(), n * n)?;
    check_len("C", cm.len(), m * n)?;
    check_len("penalty", penalty.len(), p * p)
}

/// `L(theta, c)` of the [module docs](self) at the mapped `centres` (bins; `lever[j]`: `d centre_j / d edge
/// shift`), with the gradient and Gauss-Newton blocks when `derivatives`. `bins`: the positions of the bins used
/// (the rows of `C`); `z`, `cm`: [`mapping_products`]; `penalty`: step 3's `P`, row-major (p, p).
#[allow(clippy::too_many_arguments)]
pub fn mapping_loss(
    bins: &[f64],
    centres: &[f64],
    lever: &[f64],
    c: &[f64],
    z: &[f64],
    cm: &[f64],
    yty: f64,
    penalty: &[f64],
    derivatives: bool,
) -> Result<MappingLoss> {
    check_problem(bins, centres, c, z, cm, penalty)?;
    let (n, p) = (centres.len(), c.len());
    check_len("lever", lever.len(), n)?;
    let reach = p as f64;
    let knot = |k: usize| if k < p { c[k] } else { 0.0 };
    let mut entries = Vec::new();
    for (i, &x) in bins.iter().enumerate() {
        for (j, &centre) in centres.iter().enumerate() {
            let signed = x - centre;
            let d = signed.abs();
            if d >= reach {
                continue;
            }
            let k0 = d.floor();
            let (w, dw) = catmull_rom(d - k0);
            let k0 = k0 as usize;
            // The even extension: knot -1 is knot 1.
            let knots = [if k0 == 0 { 1 } else { k0 - 1 }, k0, k0 + 1, k0 + 2].map(|k| {
                if k < p {
                    k
                } else {
                    usize::MAX
                }
            });
            let kv = knots.map(|k| if k == usize::MAX { 0.0 } else { knot(k) });
            let g = (0..4).map(|q| w[q] * kv[q]).sum::<f64>();
            let side = if signed > 0.0 {
                1.0
            } else if signed < 0.0 {
                -1.0
            } else {
                0.0
            };
            let slope = -side * (0..4).map(|q| dw[q] * kv[q]).sum::<f64>();
            entries.push(Entry {
                bin: i,
                actuator: j,
                knots,
                w,
                g,
                slope,
            });
        }
    }
    // (G Z)_ij is needed only where G_ij is not zero: from the pairs of bin i alone, sum_e' g_e' Z[j_e', j].
    let mut starts = vec![0usize];
    for k in 1..entries.len() {
        if entries[k].bin != entries[k - 1].bin {
            starts.push(k);
        }
    }
    starts.push(entries.len());
    // Z is symmetric, so (G Z)_e = sum_f w_f Z[j_e, j_f] over the pairs f of e's bin: a dot product with a
    // contiguous piece of Z's row j_e when the bin's actuators are consecutive (ascending centres), as they are.
    let at_pairs = |weights: &[f64]| -> Vec<f64> {
        let mut out = vec![0.0; entries.len()];
        for w in starts.windows(2) {
            let (here, wts) = (&entries[w[0]..w[1]], &weights[w[0]..w[1]]);
            let j0 = here[0].actuator;
            let consecutive = here.iter().enumerate().all(|(k, e)| e.actuator == j0 + k);
            for (o, e) in out[w[0]..w[1]].iter_mut().zip(here) {
                let row = &z[e.actuator * n..(e.actuator + 1) * n];
                *o = if consecutive {
                    row[j0..j0 + here.len()]
                        .iter()
                        .zip(wts)
                        .map(|(a, b)| a * b)
                        .sum()
                } else {
                    here.iter().zip(wts).map(|(f, b)| row[f.actuator] * b).sum()
                };
            }
        }
        out
    };
    let g: Vec<f64> = entries.iter().map(|e| e.g).collect();
    let gz = at_pairs(&g);
    let mut cross = 0.0;
    let mut quad_g = 0.0;
    for (e, &v) in entries.iter().zip(&gz) {
        cross += e.g * cm[e.bin * n + e.actuator];
        quad_g += e.g * v;
    }
    let pc: Vec<f64> = (0..p)
        .map(|r| (0..p).map(|s| penalty[r * p + s] * c[s]).sum())
        .collect();
    let cpc: f64 = (0..p).map(|r| c[r] * pc[r]).sum();
    let value = yty - 2.0 * cross + quad_g + cpc;
    if !derivatives {
        return Ok(MappingLoss {
            value,
            grad: Vec::new(),
            jj: [0.0; 4],
            jk: Vec::new(),
        });
    }
    let slope0: Vec<f64> = entries.iter().map(|e| e.slope).collect();
    let slope1: Vec<f64> = entries
        .iter()
        .map(|e| e.slope * lever[e.actuator])
        .collect();
    let (dgz0, dgz1) = (at_pairs(&slope0), at_pairs(&slope1));
    let mut grad = vec![0.0; 2 + p];
    let mut jj = [0.0; 4];
    let mut jk = vec![0.0; 2 * p];
    for (k, e) in entries.iter().enumerate() {
        let resid = cm[e.bin * n + e.actuator] - gz[k];
        let dg = [e.slope, e.slope * lever[e.actuator]];
        let dgz = [dgz0[k], dgz1[k]];
        grad[0] -= 2.0 * dg[0] * resid;
        grad[1] -= 2.0 * dg[1] * resid;
        for q in 0..4 {
            if e.knots[q] != usize::MAX {
                grad[2 + e.knots[q]] -= 2.0 * e.w[q] * resid;
                for a in 0..2 {
                    jk[a * p + e.knots[q]] += e.w[q] * dgz[a];
                }
            }
        }
        for a in 0..2 {
            for b in 0..2 {
                jj[a * 2 + b] += dgz[a] * dg[b];
            }
        }
    }
    for r in 0..p {
        grad[2 + r] += 2.0 * pc[r];
    }
    let off = 0.5 * (jj[1] + jj[2]);
    jj[1] = off;
    jj[2] = off;
    Ok(MappingLoss {
        value,
        grad,
        jj,
        jk,
    })
}

/// Step 3's regularised normal equations at the mapped `centres` with the identification's linear basis:
/// `(sum_i E_i' Z E_i + P, <E_k, C>)`, row-major (p, p) and (p,). `n_bins`: the sheet's bins; `used`: the
/// positions (ascending) of the bins used, the rows of `cm`.
pub fn mapping_normal(
    n_bins: usize,
    used: &[usize],
    centres: &[f64],
    p: usize,
    z: &[f64],
    cm: &[f64],
    penalty: &[f64],
) -> Result<(Vec<f64>, Vec<f64>)> {
    let n = centres.len();
    check_len("Z", z.len(), n * n)?;
    check_len("C", cm.len(), used.len() * n)?;
    check_len("penalty", penalty.len(), p * p)?;
    if let Some(&i) = used.iter().find(|&&i| i >= n_bins) {
        return Err(CoreError::InvalidArgument {
            name: "used",
            value: i.to_string(),
            reason: format!("bins must be below n_bins = {n_bins}"),
        });
    }
    let basis = Basis::new(n_bins, centres, p)?;
    let pairs = basis.pairs();
    let mut gram = penalty.to_vec();
    let mut rhs = vec![0.0; p];
    for (row, &i) in used.iter().enumerate() {
        let range = basis.row_range(i);
        let here = &pairs[range];
        for e in here {
            let cij = cm[row * n + e.actuator];
            rhs[e.k_lo] += e.w_lo * cij;
            if e.w_hi != 0.0 {
                rhs[e.k_lo + 1] += e.w_hi * cij;
            }
            for f in here {
                let v = z[e.actuator * n + f.actuator];
                let (we, wf) = ([e.w_lo, e.w_hi], [f.w_lo, f.w_hi]);
                for (qe, &a) in we.iter().enumerate() {
                    if a == 0.0 {
                        continue;
                    }
                    for (qf, &b) in wf.iter().enumerate() {
                        if b != 0.0 {
                            gram[(e.k_lo + qe) * p + f.k_lo + qf] += a * b * v;
                        }
                    }
                }
            }
        }
    }
    Ok((gram, rhs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loss_gradient_matches_finite_differences() {
        let (m, n, p) = (30, 6, 5);
        let bins: Vec<f64> = (0..m).map(|i| i as f64).collect();
        let centres: Vec<f64> = (0..n).map(|j| 2.7 + 4.9 * j as f64).collect();
        let lever: Vec<f64> = centres.iter().map(|c| (c - 15.0) / 12.0).collect();
        let c: Vec<f64> = (0..p).map(|k| 1.0 / (1.0 + k as f64)).collect();
        let z: Vec<f64> = (0..n * n)
            .map(|k| {
                let (r, s) = (k / n, k % n);
                if r == s {
                    3.0
                } else {
                    0.4 / (1.0 + (r as f64 - s as f64).abs())
                }
            })
            .collect();
        let cm: Vec<f64> = (0..m * n)
            .map(|k| ((k * 37 % 23) as f64 - 11.0) / 7.0)
            .collect();
        let pen: Vec<f64> = (0..p * p)
            .map(|k| if k % (p + 1) == 0 { 0.5 } else { 0.0 })
            .collect();
        let at = |shift: f64, edge: f64, cc: &[f64], d: bool| {
            let moved: Vec<f64> = centres
                .iter()
                .zip(&lever)
                .map(|(x, l)| x + shift + edge * l)
                .collect();
            let out = mapping_loss(&bins, &moved, &lever, cc, &z, &cm, 10.0, &pen, d);
            out.unwrap() // ok: test
        };
        let base = at(0.3, -0.2, &c, true);
        let h = 1e-6;
        let fd0 =
            (at(0.3 + h, -0.2, &c, false).value - at(0.3 - h, -0.2, &c, false).value) / (2.0 * h);
        let fd1 =
            (at(0.3, -0.2 + h, &c, false).value - at(0.3, -0.2 - h, &c, false).value) / (2.0 * h);
        assert!(
            (fd0 - base.grad[0]).abs() < 1e-5 * (1.0 + fd0.abs()),
            "{fd0} {}",
            base.grad[0]
        );
        assert!(
            (fd1 - base.grad[1]).abs() < 1e-5 * (1.0 + fd1.abs()),
            "{fd1} {}",
            base.grad[1]
        );
        for k in 0..p {
            let (mut up, mut dn) = (c.clone(), c.clone());
            up[k] += h;
            dn[k] -= h;
            let fd =
                (at(0.3, -0.2, &up, false).value - at(0.3, -0.2, &dn, false).value) / (2.0 * h);
            assert!(
                (fd - base.grad[2 + k]).abs() < 1e-5 * (1.0 + fd.abs()),
                "knot {k}"
            );
        }
    }
}
