//! A window's data before it is identified: the bins and scans it may use, its operating point removed, and the
//! RMS normalisation of `y` and `u`. The rules are `cdmpm.identify`'s (module docs there), and every sum is taken
//! in NumPy's order (rows in turn for a column mean, NumPy's pairwise summation for a mean over all values), so
//! the results are the same bits as the NumPy expressions they replace.

use crate::error::{check_shape, CoreError, Result};

/// What is removed from a window before it is identified.
#[derive(Debug, Clone, Copy)]
pub enum OperatingPoint<'a> {
    /// Nothing (deviation variables).
    None,
    /// The window's own means over its valid scans (0 in unused bins).
    WindowMeans,
    /// These offsets: `y` per bin (read in the used bins only), `u` per actuator.
    Given { y: &'a [f64], u: &'a [f64] },
}

/// The prepared window, row-major like its input; unused values stay as they were (NaN where they were NaN).
#[derive(Debug, Clone)]
pub struct Prepared {
    pub y: Vec<f64>,
    pub u: Vec<f64>,
    /// Bins with at least one reading, within the caller's mask.
    pub bins: Vec<bool>,
    /// Scans complete in the used bins and in `u`.
    pub scans: Vec<bool>,
    /// RMS of the valid part of `y` and `u` (None: no valid scan, or no column that varies over them). When both
    /// exist, `y` and `u` have been divided by them.
    pub y_scale: Option<f64>,
    pub u_scale: Option<f64>,
}

/// NumPy's pairwise summation (`pairwise_sum_DOUBLE`) of `f(a[i])`: blocks of at most 128 values summed in 8
/// lanes, halves (rounded to 8) above that.
fn pairwise_sum(a: &[f64], f: &impl Fn(f64) -> f64) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = -0.0;
        for &v in a {
            res += f(v);
        }
        res
    } else if n <= 128 {
        let mut r = [0.0; 8];
        for (rk, &v) in r.iter_mut().zip(&a[..8]) {
            *rk = f(v);
        }
        let body = n - n % 8;
        for chunk in a[8..body].chunks_exact(8) {
            for (rk, &v) in r.iter_mut().zip(chunk) {
                *rk += f(v);
            }
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &v in &a[body..] {
            res += f(v);
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2], f) + pairwise_sum(&a[n2..], f)
    }
}

/// `np.add.reduce` of `f` over a contiguous array: its identity 0 plus the pairwise sum of all values.
fn numpy_sum(a: &[f64], f: &impl Fn(f64) -> f64) -> f64 {
    0.0 + pairwise_sum(a, f)
}

/// Root mean square of the valid part of the row-major `(rows, cols)` array `x` (the `scans` rows, the `columns`
/// columns), or None when no valid column takes more than one value: the rule of `identify`, the peak from the
/// columns' extremes divided out before squaring, the squares summed in the memory order of NumPy's copy of the
/// valid part (row-major, or column-major after a boolean column selection).
fn rms_if_varies(x: &[f64], cols: usize, scans: &[bool], columns: Option<&[bool]>) -> Option<f64> {
    let selected = columns.is_some_and(|mask| mask.iter().any(|&ok| !ok));
    let all_scans = scans.iter().all(|&s| s);
    let keep: Vec<usize> = match columns {
        Some(mask) if selected => (0..cols).filter(|&c| mask[c]).collect(),
        _ => (0..cols).collect(),
    };
    let rows = || {
        x.chunks_exact(cols)
            .zip(scans)
            .filter(|(_, &ok)| ok)
            .map(|(r, _)| r)
    };
    let (mut top, mut bottom) = (
        vec![f64::NEG_INFINITY; keep.len()],
        vec![f64::INFINITY; keep.len()],
    );
    let mut count = 0usize;
    for row in rows() {
        count += 1;
        if selected {
            for (k, &c) in keep.iter().enumerate() {
                top[k] = top[k].max(row[c]);
                bottom[k] = bottom[k].min(row[c]);
            }
        } else {
            for ((t, b), &v) in top.iter_mut().zip(bottom.iter_mut()).zip(row) {
                *t = t.max(v);
                *b = b.min(v);
            }
        }
    }
    if count == 0 || keep.is_empty() || !top.iter().zip(&bottom).any(|(t, b)| t > b) {
        return None;
    }
    let peak = top
        .iter()
        .chain(&bottom)
        .fold(0.0f64, |acc, v| acc.max(v.abs()));
    let square = |v: f64| {
        let s = v / peak;
        s * s
    };
    let total = if !selected && all_scans {
        numpy_sum(x, &square) // the array itself is NumPy's operand
    } else {
        // NumPy's copy of the valid part: row-major, or column after column after a boolean column selection.
        let mut part = Vec::with_capacity(count * keep.len());
        if selected {
            for &c in &keep {
                part.extend(rows().map(|row| row[c]));
            }
        } else {
            rows().for_each(|row| part.extend_from_slice(row));
        }
        numpy_sum(&part, &square)
    };
    Some(peak * (total / (count * keep.len()) as f64).sqrt())
}

/// Column means of the `scans` rows of the row-major `(rows, cols)` array `x`, summed row after row (NumPy's
/// `x[scans].mean(axis=0)`).
fn column_means(x: &[f64], cols: usize, scans: &[bool]) -> Vec<f64> {
    let mut acc: Option<Vec<f64>> = None;
    let mut count = 0usize;
    for (row, _) in x.chunks_exact(cols).zip(scans).filter(|(_, &ok)| ok) {
        count += 1;
        match acc.as_mut() {
            None => acc = Some(row.to_vec()),
            Some(a) => a.iter_mut().zip(row).for_each(|(s, v)| *s += v),
        }
    }
    let mut acc = acc.unwrap_or_else(|| vec![0.0; cols]);
    acc.iter_mut().for_each(|s| *s /= count as f64);
    acc
}

/// Prepare a window (module docs): `y` row-major `(n_scans, m)`, `u` row-major `(n_scans, n)`, NaN where a
/// reading is missing. `scale` asks for the RMS normalisation.
///
/// # Errors
/// `Dimension` for shapes that do not agree; `NotIdentifiable` when no bin is usable; `InvalidArgument` for an
/// infinite value or a NaN offset in a used bin.
#[allow(clippy::too_many_arguments)]
pub fn prepare(
    y: &[f64],
    u: &[f64],
    n_scans: usize,
    m: usize,
    n: usize,
    valid_bins: Option<&[bool]>,
    point: OperatingPoint<'_>,
    scale: bool,
) -> Result<Prepared> {
    check_shape("y", y.len(), n_scans, m)?;
    check_shape("u", u.len(), n_scans, n)?;
    if m == 0 || n == 0 || n_scans == 0 {
        return Err(CoreError::Dimension {
            name: "y, u",
            expected: "at least one scan, bin and actuator".into(),
            got: format!("({n_scans}, {m}) and ({n_scans}, {n})"),
        });
    }
    for (name, x) in [("y", y), ("u", u)] {
        if x.iter().any(|v| v.is_infinite()) {
            return Err(CoreError::InvalidArgument {
                name,
                value: "an infinite value".into(),
                reason: "readings must be finite or NaN (missing)".into(),
            });
        }
    }
    let mut bins = vec![false; m];
    for row in y.chunks_exact(m) {
        for (b, v) in bins.iter_mut().zip(row) {
            *b |= !v.is_nan();
        }
    }
    if let Some(mask) = valid_bins {
        if mask.len() != m {
            return Err(CoreError::Dimension {
                name: "valid_bins",
                expected: format!("({m},)"),
                got: format!("({},)", mask.len()),
            });
        }
        bins.iter_mut().zip(mask).for_each(|(b, &ok)| *b &= ok);
    }
    if !bins.iter().any(|&b| b) {
        return Err(CoreError::NotIdentifiable {
            reason: "no valid bins: every bin is NaN or masked out by valid_bins".into(),
        });
    }
    let scans: Vec<bool> = y
        .chunks_exact(m)
        .zip(u.chunks_exact(n))
        .map(|(yr, ur)| {
            yr.iter().zip(&bins).all(|(v, &b)| !b || !v.is_nan()) && ur.iter().all(|v| !v.is_nan())
        })
        .collect();
    let offsets = match point {
        OperatingPoint::None => None,
        OperatingPoint::Given { y: y_off, u: u_off } => {
            if y_off.len() != m || u_off.len() != n {
                return Err(CoreError::Dimension {
                    name: "detrend offsets",
                    expected: format!("({m},) and ({n},)"),
                    got: format!("({},) and ({},)", y_off.len(), u_off.len()),
                });
            }
            if y_off.iter().zip(&bins).any(|(v, &b)| b && v.is_nan()) {
                return Err(CoreError::InvalidArgument {
                    name: "detrend[0] (y_offset)",
                    value: "NaN".into(),
                    reason: "is NaN in a bin that is used".into(),
                });
            }
            let yb: Vec<f64> = y_off
                .iter()
                .zip(&bins)
                .map(|(&v, &b)| if b { v } else { 0.0 })
                .collect();
            Some((yb, u_off.to_vec()))
        }
        OperatingPoint::WindowMeans if scans.iter().any(|&s| s) => {
            let mut ym = column_means(y, m, &scans);
            ym.iter_mut().zip(&bins).for_each(|(v, &b)| {
                if !b {
                    *v = 0.0;
                }
            });
            Some((ym, column_means(u, n, &scans)))
        }
        OperatingPoint::WindowMeans => None,
    };
    // One pass that copies and removes the offsets.
    let less = |x: &[f64], width: usize, off: Option<&Vec<f64>>| -> Vec<f64> {
        match off {
            None => x.to_vec(),
            Some(o) => {
                let mut out = Vec::with_capacity(x.len());
                for row in x.chunks_exact(width) {
                    out.extend(row.iter().zip(o).map(|(v, ov)| v - ov));
                }
                out
            }
        }
    };
    let mut yo = less(y, m, offsets.as_ref().map(|(yb, _)| yb));
    let mut uo = less(u, n, offsets.as_ref().map(|(_, ub)| ub));
    let (mut y_scale, mut u_scale) = (None, None);
    if scale && scans.iter().any(|&s| s) {
        u_scale = rms_if_varies(&uo, n, &scans, None);
        y_scale = rms_if_varies(&yo, m, &scans, Some(&bins));
        if let (Some(ys), Some(us)) = (y_scale, u_scale) {
            yo.iter_mut().for_each(|v| *v /= ys);
            uo.iter_mut().for_each(|v| *v /= us);
        }
    }
    Ok(Prepared {
        y: yo,
        u: uo,
        bins,
        scans,
        y_scale,
        u_scale,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairwise_sum_is_exact_on_integers_and_splits_as_numpy() {
        for n in [0, 1, 7, 8, 9, 127, 128, 129, 1000, 88_800] {
            let a: Vec<f64> = (0..n).map(|i| (i % 13) as f64).collect();
            let want: f64 = a.iter().sum();
            assert_eq!(numpy_sum(&a, &|v| v), want, "{n}");
        }
    }

    #[test]
    fn column_stats_skip_missing_readings() {
        let nan = f64::NAN;
        // 3 rows x 3 columns; column 1 has one reading, column 2 none.
        let x = vec![1.0, nan, nan, 2.0, 5.0, nan, 4.0, nan, nan];
        let st = column_stats(&x, 3, None).expect("stats"); // ok: test
        assert_eq!(st.count, vec![3, 1, 0]);
        assert!((st.mean[0] - 7.0 / 3.0).abs() < 1e-15 && st.mean[1] == 5.0 && st.mean[2] == 0.0);
        assert!((st.variance[0] - 7.0 / 3.0).abs() < 1e-14 && st.variance[1].is_nan());
        assert_eq!(st.complete_rows, 0);
        let st = column_stats(&x, 3, Some(&[true, false, false])).expect("stats"); // ok: test
        assert_eq!((st.count.len(), st.complete_rows), (1, 3));
        assert!(column_stats(&x, 2, None).is_err() && column_stats(&x, 3, Some(&[true])).is_err());
    }

    #[test]
    fn refuses_windows_without_bins_and_nan_offsets() {
        let y = vec![f64::NAN; 6];
        let u = vec![1.0, 2.0, 3.0];
        assert!(matches!(
            prepare(&y, &u, 3, 2, 1, None, OperatingPoint::None, true),
            Err(CoreError::NotIdentifiable { .. })
        ));
        let y = vec![1.0, 2.0, 3.0, 4.0, 5.0, 7.0];
        let point = OperatingPoint::Given {
            y: &[f64::NAN, 0.0],
            u: &[0.0],
        };
        assert!(matches!(
            prepare(&y, &u, 3, 2, 1, None, point, true),
            Err(CoreError::InvalidArgument { .. })
        ));
        let p =
            prepare(&y, &u, 3, 2, 1, None, OperatingPoint::WindowMeans, true).expect("prepared"); // ok: test
        assert!(p.y_scale.is_some() && p.u_scale.is_some());
        // Means removed, then the RMS is 1.
        let rms = (p.y.iter().map(|v| v * v).sum::<f64>() / 6.0).sqrt();
        assert!((rms - 1.0).abs() < 1e-12);
    }
}

/// Per-column statistics of the selected columns of a row-major `(rows, cols)` array with NaN where a reading is
/// missing: what the monitor reads of a raw window besides its identification (its output variance, and the
/// recentring test's offsets).
#[derive(Debug, Clone)]
pub struct ColumnStats {
    /// Mean over the finite entries (0 for a column without any).
    pub mean: Vec<f64>,
    /// Number of finite entries.
    pub count: Vec<usize>,
    /// Variance over the finite entries, `ddof = 1` (NaN with fewer than 2).
    pub variance: Vec<f64>,
    /// Rows finite in every selected column.
    pub complete_rows: usize,
}

/// [`ColumnStats`] of the `columns` (all when None) of `x`.
///
/// # Errors
/// `Dimension` when the shapes do not agree.
pub fn column_stats(x: &[f64], cols: usize, columns: Option<&[bool]>) -> Result<ColumnStats> {
    if cols == 0 || x.len() % cols != 0 {
        return Err(CoreError::Dimension {
            name: "x",
            expected: "a (rows, cols) array with cols > 0".into(),
            got: format!("{} values for {cols} columns", x.len()),
        });
    }
    let keep: Vec<usize> = match columns {
        Some(mask) if mask.len() != cols => {
            return Err(CoreError::Dimension {
                name: "columns",
                expected: format!("({cols},)"),
                got: format!("({},)", mask.len()),
            })
        }
        Some(mask) => (0..cols).filter(|&c| mask[c]).collect(),
        None => (0..cols).collect(),
    };
    let k = keep.len();
    // The selected columns, row-major (a copy only when some columns are left out).
    let sel: std::borrow::Cow<'_, [f64]> = if k == cols {
        std::borrow::Cow::Borrowed(x)
    } else {
        x.chunks_exact(cols)
            .flat_map(|row| keep.iter().map(move |&c| row[c]))
            .collect()
    };
    if k == 0 {
        return Ok(ColumnStats {
            mean: Vec::new(),
            count: Vec::new(),
            variance: Vec::new(),
            complete_rows: x.len() / cols,
        });
    }
    let (mut sum, mut count) = (vec![0.0; k], vec![0usize; k]);
    let mut complete_rows = 0;
    for row in sel.chunks_exact(k) {
        let mut finite = 0;
        for ((s, n), &v) in sum.iter_mut().zip(count.iter_mut()).zip(row) {
            let ok = v.is_finite();
            *s += if ok { v } else { 0.0 };
            *n += usize::from(ok);
            finite += usize::from(ok);
        }
        complete_rows += usize::from(finite == k);
    }
    let mean: Vec<f64> = sum
        .iter()
        .zip(&count)
        .map(|(&s, &n)| if n > 0 { s / n as f64 } else { 0.0 })
        .collect();
    let mut squares = vec![0.0; k];
    for row in sel.chunks_exact(k) {
        for ((q, &m), &v) in squares.iter_mut().zip(&mean).zip(row) {
            let d = if v.is_finite() { v - m } else { 0.0 };
            *q += d * d;
        }
    }
    let variance = squares
        .iter()
        .zip(&count)
        .map(|(&s, &n)| if n >= 2 { s / (n - 1) as f64 } else { f64::NAN })
        .collect();
    Ok(ColumnStats {
        mean,
        count,
        variance,
        complete_rows,
    })
}
