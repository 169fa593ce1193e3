//! A compressed-sparse-row matrix for the constrained MPC's interior point (`cdmpm.qp`), whose iterations
//! multiply by the constraint matrix and its transpose some 70 times a QP: the products cost a few microseconds
//! here, against some 20 through SciPy's general operator dispatch.

use crate::error::{check_len, CoreError, Result};

/// `n_rows x n_cols` in CSR form; built once, checked once.
#[derive(Debug, Clone, PartialEq)]
pub struct CsrMatrix {
    n_rows: usize,
    n_cols: usize,
    indptr: Vec<usize>,
    indices: Vec<usize>,
    data: Vec<f64>,
}

fn invalid(name: &'static str, value: String, reason: &str) -> CoreError {
    CoreError::InvalidArgument {
        name,
        value,
        reason: reason.into(),
    }
}

impl CsrMatrix {
    /// From SciPy's arrays (`indptr` of `n_rows + 1` non-decreasing offsets from 0 to `nnz`, column `indices`
    /// below `n_cols`, finite `data`).
    pub fn new(
        n_rows: usize,
        n_cols: usize,
        indptr: &[i64],
        indices: &[i64],
        data: &[f64],
    ) -> Result<Self> {
        check_len("indptr", indptr.len(), n_rows + 1)?;
        check_len("indices", indices.len(), data.len())?;
        if indptr[0] != 0 || indptr[n_rows] != data.len() as i64 {
            return Err(invalid(
                "indptr",
                format!("[{}, ..., {}]", indptr[0], indptr[n_rows]),
                &format!("must run from 0 to the number of entries, {}", data.len()),
            ));
        }
        if let Some(w) = indptr.windows(2).position(|w| w[1] < w[0]) {
            return Err(invalid(
                "indptr",
                format!("{} then {}", indptr[w], indptr[w + 1]),
                "must not decrease",
            ));
        }
        if let Some(k) = indices
            .iter()
            .position(|&j| j < 0 || j as u64 >= n_cols as u64)
        {
            return Err(invalid(
                "indices",
                indices[k].to_string(),
                &format!("must lie in [0, {n_cols})"),
            ));
        }
        if let Some(k) = data.iter().position(|v| !v.is_finite()) {
            return Err(CoreError::NotFinite {
                name: "data",
                index: k.to_string(),
                value: data[k],
            });
        }
        Ok(CsrMatrix {
            n_rows,
            n_cols,
            indptr: indptr.iter().map(|&v| v as usize).collect(),
            indices: indices.iter().map(|&v| v as usize).collect(),
            data: data.to_vec(),
        })
    }

    pub fn n_rows(&self) -> usize {
        self.n_rows
    }

    pub fn n_cols(&self) -> usize {
        self.n_cols
    }

    /// The row offsets, column indices and values (as given).
    pub fn parts(&self) -> (&[usize], &[usize], &[f64]) {
        (&self.indptr, &self.indices, &self.data)
    }

    /// `A x`, each row summed in the order of its stored entries (as SciPy's `csr_matvec`, so the same bits).
    pub fn matvec(&self, x: &[f64]) -> Result<Vec<f64>> {
        check_len("x", x.len(), self.n_cols)?;
        let mut y = vec![0.0; self.n_rows];
        self.matvec_into(x, &mut y);
        Ok(y)
    }

    /// [`CsrMatrix::matvec`] into `y` (`n_rows` values) for callers that checked `x` (`n_cols` values).
    pub(crate) fn matvec_into(&self, x: &[f64], y: &mut [f64]) {
        for (i, yi) in y[..self.n_rows].iter_mut().enumerate() {
            let (a, b) = (self.indptr[i], self.indptr[i + 1]);
            let mut sum = 0.0;
            for (&j, &v) in self.indices[a..b].iter().zip(&self.data[a..b]) {
                sum += v * x[j];
            }
            *yi = sum;
        }
    }

    /// The entries of row `i`: column indices and values.
    pub(crate) fn row(&self, i: usize) -> (&[usize], &[f64]) {
        let (a, b) = (self.indptr[i], self.indptr[i + 1]);
        (&self.indices[a..b], &self.data[a..b])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // [[1, 0, 2], [0, 0, 0], [0, 3, 4]]
    fn example() -> CsrMatrix {
        let m = CsrMatrix::new(3, 3, &[0, 2, 2, 4], &[0, 2, 1, 2], &[1.0, 2.0, 3.0, 4.0]);
        m.unwrap() // ok: test
    }

    #[test]
    fn matvec_matches_the_dense_product() {
        let y = example().matvec(&[1.0, -1.0, 0.5]).unwrap(); // ok: test
        assert_eq!(y, vec![2.0, 0.0, -1.0]);
    }

    #[test]
    fn bad_arrays_are_errors_that_name_them() {
        let name = |r: Result<CsrMatrix>| match r {
            Err(CoreError::Dimension { name, .. })
            | Err(CoreError::InvalidArgument { name, .. })
            | Err(CoreError::NotFinite { name, .. }) => name,
            other => panic!("unexpected {other:?}"),
        };
        assert_eq!(
            name(CsrMatrix::new(3, 3, &[0, 2, 4], &[0, 2, 1, 2], &[1.0; 4])),
            "indptr"
        );
        assert_eq!(
            name(CsrMatrix::new(
                3,
                3,
                &[0, 2, 1, 4],
                &[0, 2, 1, 2],
                &[1.0; 4]
            )),
            "indptr"
        );
        assert_eq!(
            name(CsrMatrix::new(
                3,
                3,
                &[0, 2, 2, 3],
                &[0, 2, 1, 2],
                &[1.0; 4]
            )),
            "indptr"
        );
        assert_eq!(
            name(CsrMatrix::new(
                3,
                3,
                &[0, 2, 2, 4],
                &[0, 3, 1, 2],
                &[1.0; 4]
            )),
            "indices"
        );
        assert_eq!(
            name(CsrMatrix::new(3, 3, &[0, 2, 2, 4], &[0, 2, 1], &[1.0; 4])),
            "indices"
        );
        let nan = [1.0, f64::NAN, 1.0, 1.0];
        assert_eq!(
            name(CsrMatrix::new(3, 3, &[0, 2, 2, 4], &[0, 2, 1, 2], &nan)),
            "data"
        );
        assert!(matches!(
            example().matvec(&[1.0, 2.0]),
            Err(CoreError::Dimension { name: "x", .. })
        ));
    }
}
