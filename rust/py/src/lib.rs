//! `cdmpm._core`: thin pyo3 bindings of `cdmpm-core`. Arrays are borrowed (copied only when not C-contiguous),
//! the GIL is released while the core works, results are returned as new NumPy arrays, and every `CoreError`
//! becomes a `cdmpm.errors` exception. Nothing here computes.

use std::borrow::Cow;

use cdmpm_core as core;
use cdmpm_core::CoreError;
use numpy::ndarray::Array2;
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyType};

/// A `CoreError` on its way to Python (the orphan rule forbids `From<CoreError> for PyErr` directly).
struct CoreErr(CoreError);

impl From<CoreError> for CoreErr {
    fn from(e: CoreError) -> Self {
        CoreErr(e)
    }
}

impl From<CoreErr> for PyErr {
    fn from(e: CoreErr) -> PyErr {
        let class = match e.0 {
            CoreError::Dimension { .. } => "DimensionError",
            CoreError::InvalidArgument { .. } => "ParameterError",
            CoreError::NotFinite { .. } | CoreError::Singular { .. } => "DataError",
            CoreError::NotIdentifiable { .. } => "NotIdentifiableError",
        };
        let msg = e.0.to_string();
        Python::attach(|py| {
            let ty = py
                .import("cdmpm.errors")
                .and_then(|m| m.getattr(class))
                .and_then(|c| c.cast_into::<PyType>().map_err(PyErr::from));
            match ty {
                Ok(ty) => PyErr::from_type(ty, msg),
                Err(_) => PyValueError::new_err(msg),
            }
        })
    }
}

type CoreResult<T> = Result<T, CoreErr>;

fn slice1<'a>(a: &'a PyReadonlyArray1<'_, f64>) -> Cow<'a, [f64]> {
    match a.as_slice() {
        Ok(s) => Cow::Borrowed(s),
        Err(_) => Cow::Owned(a.as_array().iter().copied().collect()),
    }
}

/// Row-major values and `(rows, cols)` of a 2-D array.
fn slice2<'a>(a: &'a PyReadonlyArray2<'_, f64>) -> (Cow<'a, [f64]>, usize, usize) {
    let shape = a.shape();
    let (r, c) = (shape[0], shape[1]);
    // `as_slice` also accepts Fortran order (memory order != logical row-major order): require C order.
    let data = match a.as_slice() {
        Ok(s) if a.is_c_contiguous() => Cow::Borrowed(s),
        _ => Cow::Owned(a.as_array().iter().copied().collect()),
    };
    (data, r, c)
}

fn bools<'a>(a: &'a PyReadonlyArray1<'_, bool>) -> Cow<'a, [bool]> {
    match a.as_slice() {
        Ok(s) => Cow::Borrowed(s),
        Err(_) => Cow::Owned(a.as_array().iter().copied().collect()),
    }
}

fn dim_err(name: &'static str, expected: String, got: String) -> CoreErr {
    CoreErr(CoreError::Dimension {
        name,
        expected,
        got,
    })
}

/// `x` row-major `(rows, cols)` transposed to row-major `(cols, rows)`, in cache-sized blocks.
fn transpose(x: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    const B: usize = 32;
    let mut out = vec![0.0; rows * cols];
    for r0 in (0..rows).step_by(B) {
        for c0 in (0..cols).step_by(B) {
            for r in r0..(r0 + B).min(rows) {
                for c in c0..(c0 + B).min(cols) {
                    out[c * rows + r] = x[r * cols + c];
                }
            }
        }
    }
    out
}

fn matrix<'py>(
    py: Python<'py>,
    v: Vec<f64>,
    rows: usize,
    cols: usize,
) -> CoreResult<Bound<'py, PyArray2<f64>>> {
    let a = Array2::from_shape_vec((rows, cols), v)
        .map_err(|e| dim_err("result", format!("({rows}, {cols})"), e.to_string()))?;
    Ok(a.into_pyarray(py))
}

/// A CSR matrix whose products with a vector skip SciPy's operator dispatch (the MPC's interior point).
#[pyclass(name = "CsrMatrix", module = "cdmpm._core", frozen)]
struct PyCsrMatrix {
    inner: core::CsrMatrix,
}

#[pymethods]
impl PyCsrMatrix {
    #[new]
    fn new(
        shape: (i64, i64),
        indptr: PyReadonlyArray1<'_, i64>,
        indices: PyReadonlyArray1<'_, i64>,
        data: PyReadonlyArray1<'_, f64>,
    ) -> CoreResult<Self> {
        let (rows, cols) = shape;
        if rows < 0 || cols < 0 {
            return Err(CoreErr(CoreError::InvalidArgument {
                name: "shape",
                value: format!("({rows}, {cols})"),
                reason: "must not be negative".into(),
            }));
        }
        let (ip, ix, d) = (indptr.as_slice(), indices.as_slice(), slice1(&data));
        let inner = match (ip, ix) {
            (Ok(ip), Ok(ix)) => core::CsrMatrix::new(rows as usize, cols as usize, ip, ix, &d)?,
            _ => core::CsrMatrix::new(
                rows as usize,
                cols as usize,
                &indptr.as_array().to_vec(),
                &indices.as_array().to_vec(),
                &d,
            )?,
        };
        Ok(PyCsrMatrix { inner })
    }

    #[getter]
    fn shape(&self) -> (usize, usize) {
        (self.inner.n_rows(), self.inner.n_cols())
    }

    fn matvec<'py>(
        &self,
        py: Python<'py>,
        x: PyReadonlyArray1<'py, f64>,
    ) -> CoreResult<Bound<'py, PyArray1<f64>>> {
        let x = slice1(&x);
        Ok(self.inner.matvec(&x)?.into_pyarray(py))
    }

    /// Pickled as its arrays (a controller holding one can be copied or sent to a worker).
    #[allow(clippy::type_complexity)]
    fn __reduce__<'py>(
        slf: &Bound<'py, Self>,
        py: Python<'py>,
    ) -> PyResult<(
        Bound<'py, PyAny>,
        (
            (usize, usize),
            Bound<'py, PyArray1<i64>>,
            Bound<'py, PyArray1<i64>>,
            Bound<'py, PyArray1<f64>>,
        ),
    )> {
        let me = slf.get();
        let (ip, ix, d) = me.inner.parts();
        let as_i64 = |v: &[usize]| {
            v.iter()
                .map(|&k| k as i64)
                .collect::<Vec<i64>>()
                .into_pyarray(py)
        };
        Ok((
            slf.get_type().into_any(),
            (
                (me.inner.n_rows(), me.inner.n_cols()),
                as_i64(ip),
                as_i64(ix),
                d.to_vec().into_pyarray(py),
            ),
        ))
    }

    fn __repr__(&self) -> String {
        format!(
            "CsrMatrix(shape=({}, {}))",
            self.inner.n_rows(),
            self.inner.n_cols()
        )
    }
}

/// The constrained MPC's banded QP path (`cdmpm.qp.BandedQP` is its front): `min x^T P x / 2 + q^T x` subject
/// to `lo <= A x <= hi`, `P` and `A` fixed in the banded variable order.
#[pyclass(name = "BandedQP", module = "cdmpm._core", frozen)]
struct PyBandedQp {
    inner: core::BandedQp,
    p: core::CsrMatrix,
    a: core::CsrMatrix,
    ipm_band_tol: f64,
}

fn qp_settings(
    feas_tol: f64,
    ipm_tol: f64,
    max_ipm: usize,
    max_polish: usize,
    max_newton: usize,
    ipm_drop: f64,
) -> CoreResult<core::QpSettings> {
    for (name, v) in [
        ("feas_tol", feas_tol),
        ("ipm_tol", ipm_tol),
        ("ipm_drop", ipm_drop),
    ] {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(CoreErr(CoreError::InvalidArgument {
                name,
                value: v.to_string(),
                reason: "must be finite and >= 0".into(),
            }));
        }
    }
    Ok(core::QpSettings {
        feas_tol,
        ipm_tol,
        max_ipm,
        max_polish,
        max_newton,
        ipm_drop,
    })
}

#[pymethods]
impl PyBandedQp {
    #[new]
    #[pyo3(signature = (p, a, ipm_band_tol = 3e-4))]
    fn new(
        py: Python<'_>,
        p: PyRef<'_, PyCsrMatrix>,
        a: PyRef<'_, PyCsrMatrix>,
        ipm_band_tol: f64,
    ) -> CoreResult<Self> {
        let (pm, am) = (p.inner.clone(), a.inner.clone());
        let inner = py.detach(|| core::BandedQp::new(&pm, &am, ipm_band_tol))?;
        Ok(PyBandedQp {
            inner,
            p: pm,
            a: am,
            ipm_band_tol,
        })
    }

    #[getter]
    fn bandwidth(&self) -> usize {
        self.inner.bandwidth()
    }

    #[getter]
    fn ipm_bandwidth(&self) -> usize {
        self.inner.ipm_bandwidth()
    }

    #[getter]
    fn dense_rows<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        let v: Vec<i64> = self.inner.dense_rows().iter().map(|&k| k as i64).collect();
        v.into_pyarray(py)
    }

    #[getter]
    fn rho(&self) -> f64 {
        self.inner.rho()
    }

    /// One solve; a dict of `x`, `y`, `certified`, the stages' counts and the KKT residuals.
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (q, lo, hi, warm_x = None, warm_y = None, *, feas_tol = 1e-9, ipm_tol = 1e-8,
                        max_ipm = 50, max_polish = 5, max_newton = 60, ipm_drop = 1e-3))]
    fn solve<'py>(
        &self,
        py: Python<'py>,
        q: PyReadonlyArray1<'py, f64>,
        lo: PyReadonlyArray1<'py, f64>,
        hi: PyReadonlyArray1<'py, f64>,
        warm_x: Option<PyReadonlyArray1<'py, f64>>,
        warm_y: Option<PyReadonlyArray1<'py, f64>>,
        feas_tol: f64,
        ipm_tol: f64,
        max_ipm: usize,
        max_polish: usize,
        max_newton: usize,
        ipm_drop: f64,
    ) -> PyResult<Bound<'py, PyDict>> {
        let set = qp_settings(feas_tol, ipm_tol, max_ipm, max_polish, max_newton, ipm_drop)?;
        let (q, lo, hi) = (slice1(&q), slice1(&lo), slice1(&hi));
        let (wx, wy) = (warm_x.as_ref().map(slice1), warm_y.as_ref().map(slice1));
        let warm = match (&wx, &wy) {
            (Some(x), Some(y)) => Some((&x[..], &y[..])),
            (None, None) => None,
            _ => {
                return Err(CoreErr(CoreError::InvalidArgument {
                    name: "warm_x",
                    value: "one of warm_x, warm_y".into(),
                    reason: "give both or neither".into(),
                })
                .into())
            }
        };
        let out = py
            .detach(|| self.inner.solve(&q, &lo, &hi, warm, &set))
            .map_err(CoreErr)?;
        let d = PyDict::new(py);
        d.set_item("x", out.x.into_pyarray(py))?;
        d.set_item("y", out.y.into_pyarray(py))?;
        d.set_item("certified", out.certified)?;
        d.set_item("ipm_iterations", out.ipm_iterations)?;
        d.set_item("polish_factorisations", out.polish_factorisations)?;
        d.set_item("newton_steps", out.newton_steps)?;
        d.set_item("max_violation", out.max_violation)?;
        d.set_item("stationarity", out.stationarity)?;
        d.set_item("complementarity", out.complementarity)?;
        Ok(d)
    }

    /// Stage 3 alone from `(x, y)`: `(x, y, certified, newton_steps)`.
    #[allow(clippy::too_many_arguments, clippy::type_complexity)]
    #[pyo3(signature = (q, lo, hi, x, y, *, feas_tol = 1e-9, max_newton = 60))]
    fn augmented_lagrangian<'py>(
        &self,
        py: Python<'py>,
        q: PyReadonlyArray1<'py, f64>,
        lo: PyReadonlyArray1<'py, f64>,
        hi: PyReadonlyArray1<'py, f64>,
        x: PyReadonlyArray1<'py, f64>,
        y: PyReadonlyArray1<'py, f64>,
        feas_tol: f64,
        max_newton: usize,
    ) -> CoreResult<(
        Bound<'py, PyArray1<f64>>,
        Bound<'py, PyArray1<f64>>,
        bool,
        usize,
    )> {
        let set = qp_settings(feas_tol, 0.0, 0, 0, max_newton, 0.0)?;
        let (q, lo, hi, x, y) = (slice1(&q), slice1(&lo), slice1(&hi), slice1(&x), slice1(&y));
        let out = py.detach(|| self.inner.augmented_lagrangian(&q, &lo, &hi, &x, &y, &set))?;
        Ok((
            out.x.into_pyarray(py),
            out.y.into_pyarray(py),
            out.certified,
            out.newton_steps,
        ))
    }

    /// Pickled as its matrices (a controller holding one can be copied or sent to a worker).
    #[allow(clippy::type_complexity)]
    fn __reduce__<'py>(
        slf: &Bound<'py, Self>,
        py: Python<'py>,
    ) -> PyResult<(Bound<'py, PyAny>, (Py<PyCsrMatrix>, Py<PyCsrMatrix>, f64))> {
        let me = slf.get();
        let p = Py::new(
            py,
            PyCsrMatrix {
                inner: me.p.clone(),
            },
        )?;
        let a = Py::new(
            py,
            PyCsrMatrix {
                inner: me.a.clone(),
            },
        )?;
        Ok((slf.get_type().into_any(), (p, a, me.ipm_band_tol)))
    }

    fn __repr__(&self) -> String {
        format!(
            "BandedQP(n={}, rows={}, bandwidth={})",
            self.inner.n(),
            self.inner.n_rows(),
            self.inner.bandwidth()
        )
    }
}

/// Sparse spatial basis `G(c) = sum_k c_k E_k` of one mapping.
#[pyclass(name = "Basis", module = "cdmpm._core", frozen)]
struct PyBasis {
    inner: core::Basis,
}

#[pymethods]
impl PyBasis {
    #[new]
    fn new(n_bins: i64, centres: PyReadonlyArray1<'_, f64>, p: i64) -> CoreResult<Self> {
        let nb = usize::try_from(n_bins).unwrap_or(0);
        let pp = usize::try_from(p).unwrap_or(0);
        if n_bins < 1 {
            return Err(CoreErr(CoreError::InvalidArgument {
                name: "n_bins",
                value: n_bins.to_string(),
                reason: "must be >= 1".into(),
            }));
        }
        if p < 1 {
            return Err(CoreErr(CoreError::InvalidArgument {
                name: "p",
                value: p.to_string(),
                reason: "must be >= 1".into(),
            }));
        }
        let c = slice1(&centres);
        Ok(PyBasis {
            inner: core::Basis::new(nb, &c, pp)?,
        })
    }

    #[getter]
    fn n_bins(&self) -> usize {
        self.inner.n_bins()
    }
    #[getter]
    fn n_actuators(&self) -> usize {
        self.inner.n_actuators()
    }
    #[getter]
    fn p(&self) -> usize {
        self.inner.p()
    }

    fn dense<'py>(
        &self,
        py: Python<'py>,
        c: PyReadonlyArray1<'py, f64>,
    ) -> CoreResult<Bound<'py, PyArray2<f64>>> {
        let c = slice1(&c);
        let g = py.detach(|| self.inner.dense(&c))?;
        matrix(py, g, self.inner.n_bins(), self.inner.n_actuators())
    }

    fn apply<'py>(
        &self,
        py: Python<'py>,
        c: PyReadonlyArray1<'py, f64>,
        x: PyReadonlyArray2<'py, f64>,
    ) -> CoreResult<Bound<'py, PyArray2<f64>>> {
        let c = slice1(&c);
        let (xd, t, cols) = slice2(&x);
        if cols != self.inner.n_actuators() {
            return Err(dim_err(
                "x",
                format!("(T, {})", self.inner.n_actuators()),
                format!("({t}, {cols})"),
            ));
        }
        let out = py.detach(|| self.inner.apply(&c, &xd, t))?;
        matrix(py, out, t, self.inner.n_bins())
    }

    fn apply_transpose<'py>(
        &self,
        py: Python<'py>,
        c: PyReadonlyArray1<'py, f64>,
        y: PyReadonlyArray2<'py, f64>,
    ) -> CoreResult<Bound<'py, PyArray2<f64>>> {
        let c = slice1(&c);
        let (yd, t, cols) = slice2(&y);
        if cols != self.inner.n_bins() {
            return Err(dim_err(
                "y",
                format!("(T, {})", self.inner.n_bins()),
                format!("({t}, {cols})"),
            ));
        }
        let out = py.detach(|| self.inner.apply_transpose(&c, &yd, t))?;
        matrix(py, out, t, self.inner.n_actuators())
    }

    fn __repr__(&self) -> String {
        format!(
            "Basis(n_bins={}, n_actuators={}, p={})",
            self.inner.n_bins(),
            self.inner.n_actuators(),
            self.inner.p()
        )
    }
}

type NormalTuple<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>, f64);

fn normal_tuple(py: Python<'_>, nm: core::Normal) -> CoreResult<NormalTuple<'_>> {
    let l = nm.rhs.len();
    Ok((matrix(py, nm.gram, l, l)?, nm.rhs.into_pyarray(py), nm.yty))
}

/// One identification window: data prepared once, queried by the alternating least squares.
#[pyclass(name = "Window", module = "cdmpm._core", frozen)]
struct PyWindow {
    inner: core::Window,
}

fn order(name: &'static str, v: i64, min: i64) -> CoreResult<usize> {
    if v < min {
        return Err(CoreErr(CoreError::InvalidArgument {
            name,
            value: v.to_string(),
            reason: format!("must be >= {min}"),
        }));
    }
    usize::try_from(v).map_err(|_| {
        CoreErr(CoreError::InvalidArgument {
            name,
            value: v.to_string(),
            reason: "out of range".into(),
        })
    })
}

#[pymethods]
impl PyWindow {
    #[new]
    #[allow(clippy::too_many_arguments)]
    #[pyo3(signature = (y, u, basis, delay, na, nb, valid_bins, valid_scans))]
    fn new(
        py: Python<'_>,
        y: PyReadonlyArray2<'_, f64>,
        u: PyReadonlyArray2<'_, f64>,
        basis: PyRef<'_, PyBasis>,
        delay: i64,
        na: i64,
        nb: i64,
        valid_bins: PyReadonlyArray1<'_, bool>,
        valid_scans: PyReadonlyArray1<'_, bool>,
    ) -> CoreResult<Self> {
        let orders = core::Orders {
            delay: order("delay", delay, 1)?,
            na: order("na", na, 0)?,
            nb: order("nb", nb, 0)?,
        };
        let (yd, ny, my) = slice2(&y);
        let (ud, nu, mu) = slice2(&u);
        let b = &basis.inner;
        if my != b.n_bins() {
            return Err(dim_err(
                "y",
                format!("(N, {}) (n_bins)", b.n_bins()),
                format!("({ny}, {my})"),
            ));
        }
        if mu != b.n_actuators() || nu != ny {
            return Err(dim_err(
                "u",
                format!("({ny}, {}) (n_scans of y, n_actuators)", b.n_actuators()),
                format!("({nu}, {mu})"),
            ));
        }
        let vb = bools(&valid_bins);
        let vs = bools(&valid_scans);
        let inner = py.detach(|| core::Window::new(&yd, &ud, ny, b, orders, &vb, &vs))?;
        Ok(PyWindow { inner })
    }

    #[getter]
    fn n_rows(&self) -> usize {
        self.inner.n_rows()
    }

    #[getter]
    fn usable_times<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        let v: Vec<i64> = self
            .inner
            .usable_times()
            .iter()
            .map(|&t| t as i64)
            .collect();
        v.into_pyarray(py)
    }

    fn step1<'py>(
        &self,
        py: Python<'py>,
        c: PyReadonlyArray1<'py, f64>,
    ) -> CoreResult<NormalTuple<'py>> {
        let c = slice1(&c);
        let nm = py.detach(|| self.inner.step1(&c))?;
        normal_tuple(py, nm)
    }

    fn step3<'py>(
        &self,
        py: Python<'py>,
        a: PyReadonlyArray1<'py, f64>,
        b: PyReadonlyArray1<'py, f64>,
    ) -> CoreResult<NormalTuple<'py>> {
        let (a, b) = (slice1(&a), slice1(&b));
        let nm = py.detach(|| self.inner.step3(&a, &b))?;
        normal_tuple(py, nm)
    }

    fn loss(
        &self,
        py: Python<'_>,
        a: PyReadonlyArray1<'_, f64>,
        b: PyReadonlyArray1<'_, f64>,
        c: PyReadonlyArray1<'_, f64>,
    ) -> CoreResult<f64> {
        let (a, b, c) = (slice1(&a), slice1(&b), slice1(&c));
        Ok(py.detach(|| self.inner.loss(&a, &b, &c))?)
    }

    /// Residuals of `loss`, shape (n_usable_times, n_valid_bins) (Fortran order: no copy).
    fn residuals<'py>(
        &self,
        py: Python<'py>,
        a: PyReadonlyArray1<'py, f64>,
        b: PyReadonlyArray1<'py, f64>,
        c: PyReadonlyArray1<'py, f64>,
    ) -> CoreResult<Bound<'py, PyArray2<f64>>> {
        let (a, b, c) = (slice1(&a), slice1(&b), slice1(&c));
        let (mv, tu) = (
            self.inner.valid_bins().len(),
            self.inner.usable_times().len(),
        );
        // The core's layout is valid-bin-major (m_valid, T); the result is its transpose, row-major (T, m_valid),
        // so that the caller's rows per scan are contiguous (a transposed view made every later copy a gather).
        let e = py.detach(|| {
            self.inner
                .residuals(&a, &b, &c)
                .map(|e| transpose(&e, mv, tu))
        })?;
        matrix(py, e, tu, mv)
    }

    fn residual_covariance<'py>(
        &self,
        py: Python<'py>,
        a: PyReadonlyArray1<'py, f64>,
        b: PyReadonlyArray1<'py, f64>,
        c: PyReadonlyArray1<'py, f64>,
    ) -> CoreResult<Bound<'py, PyArray2<f64>>> {
        let (a, b, c) = (slice1(&a), slice1(&b), slice1(&c));
        let cov = py.detach(|| self.inner.residual_covariance(&a, &b, &c))?;
        let mv = self.inner.valid_bins().len();
        matrix(py, cov, mv, mv)
    }

    fn temporal_fit(
        &self,
        py: Python<'_>,
        a: PyReadonlyArray1<'_, f64>,
        c: PyReadonlyArray1<'_, f64>,
        f_min: f64,
        f_max: f64,
    ) -> CoreResult<(f64, f64, f64)> {
        let (a, c) = (slice1(&a), slice1(&c));
        let fit = py.detach(|| self.inner.temporal_fit(&a, &c, f_min, f_max))?;
        Ok((fit.h, fit.f, fit.sse))
    }

    fn temporal_profile<'py>(
        &self,
        py: Python<'py>,
        a: PyReadonlyArray1<'py, f64>,
        c: PyReadonlyArray1<'py, f64>,
        fs: PyReadonlyArray1<'py, f64>,
    ) -> CoreResult<Profile<'py>> {
        let (a, c, fs) = (slice1(&a), slice1(&c), slice1(&fs));
        let (p, q, syt) = py.detach(|| self.inner.temporal_profile(&a, &c, &fs))?;
        Ok((p.into_pyarray(py), q.into_pyarray(py), syt))
    }

    fn temporal_lag_sums(
        &self,
        py: Python<'_>,
        a: PyReadonlyArray1<'_, f64>,
        c: PyReadonlyArray1<'_, f64>,
        f: f64,
    ) -> CoreResult<[f64; 6]> {
        let (a, c) = (slice1(&a), slice1(&c));
        Ok(py.detach(|| self.inner.temporal_lag_sums(&a, &c, f))?)
    }

    /// `((h, f, sse), (P, Q) at f - delta, f, f + delta, lag sums at f)`: `temporal_fit`, `temporal_profile` and
    /// `temporal_lag_sums` of one window from one preparation of its data.
    fn temporal_step(
        &self,
        py: Python<'_>,
        a: PyReadonlyArray1<'_, f64>,
        c: PyReadonlyArray1<'_, f64>,
        f_min: f64,
        f_max: f64,
        delta: f64,
    ) -> CoreResult<TemporalStepTuple> {
        let (a, c) = (slice1(&a), slice1(&c));
        let st = py.detach(|| self.inner.temporal_step(&a, &c, f_min, f_max, delta))?;
        Ok((
            (st.fit.h, st.fit.f, st.fit.sse),
            st.profile_p,
            st.profile_q,
            st.lag_sums,
        ))
    }

    /// Steps 1-3 of Table 1 in one call, the priors' tuning included: `priors` is `"kernel"` (tuned in the
    /// window), `"none"`, or `(a or None, b, c)` as `(kind, size, scale, decay, corr)` tuples (held). Returns a
    /// dict of the estimates, the loop's history and the last iteration's normal equations and penalties.
    /// `shape`: knots along which step 3's penalty is flat (None: the paper's penalty).
    #[pyo3(signature = (c0, n_iter, tol, priors, max_iter = 200, ftol = 1e-9, gtol = 1e-4, shape = None))]
    #[allow(clippy::too_many_arguments)]
    fn alternate<'py>(
        &self,
        py: Python<'py>,
        c0: PyReadonlyArray1<'py, f64>,
        n_iter: usize,
        tol: f64,
        priors: &Bound<'py, PyAny>,
        max_iter: usize,
        ftol: f64,
        gtol: f64,
        shape: Option<PyReadonlyArray1<'py, f64>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mode = priors_arg(
            priors,
            core::TuneOptions {
                max_iter,
                ftol,
                gtol,
            },
        )?;
        let c0 = slice1(&c0);
        let shape = shape.as_ref().map(slice1);
        let out = py
            .detach(|| core::alternate(&self.inner, &c0, &mode, shape.as_deref(), n_iter, tol))
            .map_err(CoreErr)?;
        let (l, p) = (out.step1.rhs.len(), out.step3.rhs.len());
        let d = PyDict::new(py);
        d.set_item("a", out.a.into_pyarray(py))?;
        d.set_item("b", out.b.into_pyarray(py))?;
        d.set_item("b_raw", out.b_raw.into_pyarray(py))?;
        d.set_item("c", out.c.into_pyarray(py))?;
        d.set_item("loss", out.losses)?;
        d.set_item("fit", out.fits)?;
        d.set_item("converged", out.converged)?;
        d.set_item("s2", out.s2)?;
        d.set_item("G1", matrix(py, out.step1.gram, l, l)?)?;
        d.set_item("P1", matrix(py, out.penalty1, l, l)?)?;
        d.set_item("G3", matrix(py, out.step3.gram, p, p)?)?;
        d.set_item("P3", matrix(py, out.penalty3, p, p)?)?;
        d.set_item("cond1", out.condition1)?;
        d.set_item("cond3", out.condition3)?;
        d.set_item("excitation", out.excitation)?;
        d.set_item("cov1", matrix(py, out.covariance1, l, l)?)?;
        d.set_item("cov3", matrix(py, out.covariance3, p, p)?)?;
        d.set_item("solver_fallbacks", out.fallbacks)?;
        let tuple = |k: &core::KernelPrior| {
            let kind = match k.kind {
                core::KernelKind::Tc => "tc",
                core::KernelKind::Dc => "dc",
            };
            (kind, k.size, k.scale, k.decay, k.corr)
        };
        d.set_item(
            "priors",
            out.priors
                .map(|(a, b, c)| (a.as_ref().map(tuple), tuple(&b), tuple(&c))),
        )?;
        let tunings: Vec<(&str, bool, String)> = out
            .tunings
            .into_iter()
            .map(|t| (t.blocks, t.success, t.message))
            .collect();
        d.set_item("tunings", tunings)?;
        Ok(d)
    }

    fn __repr__(&self) -> String {
        let o = self.inner.orders();
        format!(
            "Window(n_rows={}, usable_times={}, delay={}, na={}, nb={})",
            self.inner.n_rows(),
            self.inner.usable_times().len(),
            o.delay,
            o.na,
            o.nb
        )
    }
}

/// A prior `(kind, size, scale, decay, corr)` as Python passes it.
type PriorTuple = (String, usize, f64, f64, f64);

fn prior_of(name: &'static str, t: PriorTuple) -> CoreResult<core::KernelPrior> {
    let (kind, size, scale, decay, corr) = t;
    Ok(core::KernelPrior {
        kind: kernel_kind(name, &kind)?,
        size,
        scale,
        decay,
        corr,
    })
}

/// The `priors` argument of [`PyWindow::alternate`].
fn priors_arg(arg: &Bound<'_, PyAny>, options: core::TuneOptions) -> PyResult<core::Priors> {
    if let Ok(mode) = arg.extract::<String>() {
        return match mode.as_str() {
            "kernel" => Ok(core::Priors::Tuned {
                options,
                noise: true,
            }),
            "kernel_process" => Ok(core::Priors::Tuned {
                options,
                noise: false,
            }),
            "none" => Ok(core::Priors::None),
            _ => Err(CoreErr(CoreError::InvalidArgument {
                name: "priors",
                value: format!("{mode:?}"),
                reason:
                    "must be 'kernel', 'kernel_process', 'none' or (a or None, b, c) prior tuples"
                        .into(),
            })
            .into()),
        };
    }
    let (a, b, c): (Option<PriorTuple>, PriorTuple, PriorTuple) = arg.extract().map_err(|_| {
        PyErr::from(CoreErr(CoreError::InvalidArgument {
            name: "priors",
            value: "an object of another type".into(),
            reason: "must be 'kernel', 'none' or (a or None, b, c) tuples (kind, size, scale, decay, corr)"
                .into(),
        }))
    })?;
    Ok(core::Priors::Fixed {
        a: a.map(|t| prior_of("priors", t)).transpose()?,
        b: prior_of("priors", b)?,
        c: prior_of("priors", c)?,
    })
}

/// `((h, f, sse), P, Q, lag sums)` of [`PyWindow::temporal_step`].
type TemporalStepTuple = ((f64, f64, f64), [f64; 3], [f64; 3], [f64; 6]);

/// `(P, Q, syt)` of [`PyWindow::temporal_profile`].
type Profile<'py> = (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>, f64);

/// `(mean, count, variance, complete rows)` of [`column_stats`].
type StatsTuple<'py> = (
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<i64>>,
    Bound<'py, PyArray1<f64>>,
    usize,
);

/// Per-column mean, count and variance (`ddof = 1`) over the finite entries of the selected columns of `x`, and
/// the rows finite in all of them ([`core::column_stats`]).
#[pyfunction]
#[pyo3(signature = (x, columns = None))]
fn column_stats<'py>(
    py: Python<'py>,
    x: PyReadonlyArray2<'py, f64>,
    columns: Option<PyReadonlyArray1<'py, bool>>,
) -> CoreResult<StatsTuple<'py>> {
    let (xd, _, cols) = slice2(&x);
    let mask = columns.as_ref().map(bools);
    let st = py.detach(|| core::column_stats(&xd, cols, mask.as_deref()))?;
    let count: Vec<i64> = st.count.iter().map(|&c| c as i64).collect();
    Ok((
        st.mean.into_pyarray(py),
        count.into_pyarray(py),
        st.variance.into_pyarray(py),
        st.complete_rows,
    ))
}

/// `(y, u, bins, scans, y_scale, u_scale)` of [`prepare_window`].
type PreparedTuple<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Option<f64>,
    Option<f64>,
);

/// A window's data prepared for identification ([`core::prepare`]): `point` is `"none"`, `"window"` (its own
/// means) or `"given"` (`y_offset`, `u_offset`).
#[pyfunction]
#[pyo3(signature = (y, u, valid_bins, point, y_offset = None, u_offset = None, scale = true))]
#[allow(clippy::too_many_arguments)]
fn prepare_window<'py>(
    py: Python<'py>,
    y: PyReadonlyArray2<'py, f64>,
    u: PyReadonlyArray2<'py, f64>,
    valid_bins: Option<PyReadonlyArray1<'py, bool>>,
    point: &str,
    y_offset: Option<PyReadonlyArray1<'py, f64>>,
    u_offset: Option<PyReadonlyArray1<'py, f64>>,
    scale: bool,
) -> CoreResult<PreparedTuple<'py>> {
    let (yd, ny, m) = slice2(&y);
    let (ud, nu, n) = slice2(&u);
    if nu != ny {
        return Err(dim_err(
            "u",
            format!("({ny}, n) (the scans of y)"),
            format!("({nu}, {n})"),
        ));
    }
    let vb = valid_bins.as_ref().map(bools);
    let (yo, uo) = (y_offset.as_ref().map(slice1), u_offset.as_ref().map(slice1));
    let mode = match (point, &yo, &uo) {
        ("none", _, _) => core::OperatingPoint::None,
        ("window", _, _) => core::OperatingPoint::WindowMeans,
        ("given", Some(a), Some(b)) => core::OperatingPoint::Given { y: a, u: b },
        _ => {
            return Err(CoreErr(CoreError::InvalidArgument {
                name: "point",
                value: format!("{point:?}"),
                reason: "must be 'none', 'window', or 'given' with both offsets".into(),
            }))
        }
    };
    let out = py.detach(|| core::prepare(&yd, &ud, ny, m, n, vb.as_deref(), mode, scale))?;
    Ok((
        matrix(py, out.y, ny, m)?,
        matrix(py, out.u, ny, n)?,
        out.bins.into_pyarray(py),
        out.scans.into_pyarray(py),
        out.y_scale,
        out.u_scale,
    ))
}

#[pyfunction]
#[pyo3(signature = (gram, rhs, penalty, condition = true))]
fn solve_regularised<'py>(
    py: Python<'py>,
    gram: PyReadonlyArray2<'py, f64>,
    rhs: PyReadonlyArray1<'py, f64>,
    penalty: PyReadonlyArray2<'py, f64>,
    condition: bool,
) -> CoreResult<(Bound<'py, PyArray1<f64>>, f64, bool)> {
    let (g, r) = normal_equations(&gram, &rhs)?;
    let (p, pr, pc) = slice2(&penalty);
    let l = r.len();
    if pr != l || pc != l {
        return Err(dim_err(
            "penalty",
            format!("({l}, {l})"),
            format!("({pr}, {pc})"),
        ));
    }
    let sol = py.detach(|| core::solve_regularised_with(&g, &r, &p, condition))?;
    Ok((sol.x.into_pyarray(py), sol.condition, sol.used_fallback))
}

#[pyfunction]
fn fit_spatial<'py>(
    py: Python<'py>,
    knots: PyReadonlyArray1<'py, f64>,
    bin_width: f64,
    starts: PyReadonlyArray2<'py, f64>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
) -> CoreResult<(Bound<'py, PyArray1<f64>>, f64)> {
    let k = slice1(&knots);
    let (s, sr, sc) = slice2(&starts);
    if sc != 4 || sr == 0 {
        return Err(dim_err(
            "starts",
            "(k, 4) with k >= 1".into(),
            format!("({sr}, {sc})"),
        ));
    }
    let (lo, hi) = (slice1(&lower), slice1(&upper));
    let (th, cost) = py.detach(|| core::fit_spatial(&k, bin_width, &s, &lo, &hi))?;
    Ok((th.to_vec().into_pyarray(py), cost))
}

/// The whitened (generalised least-squares) fit of step 7 (see `cdmpm_core::fit_spatial_whitened`).
#[pyfunction]
#[pyo3(signature = (knots, w, bin_width, start, lower, upper, max_iter = 100))]
#[allow(clippy::too_many_arguments)]
fn fit_spatial_whitened<'py>(
    py: Python<'py>,
    knots: PyReadonlyArray1<'py, f64>,
    w: PyReadonlyArray2<'py, f64>,
    bin_width: f64,
    start: PyReadonlyArray1<'py, f64>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    max_iter: usize,
) -> CoreResult<(Bound<'py, PyArray1<f64>>, f64)> {
    let k = slice1(&knots);
    let (wd, wr, wc) = slice2(&w);
    if (wr, wc) != (k.len(), k.len()) {
        return Err(dim_err(
            "w",
            format!("({0}, {0}), as the knots", k.len()),
            format!("({wr}, {wc})"),
        ));
    }
    let (s, lo, hi) = (slice1(&start), slice1(&lower), slice1(&upper));
    let (th, cost) =
        py.detach(|| core::fit_spatial_whitened(&k, &wd, bin_width, &s, &lo, &hi, max_iter))?;
    Ok((th.to_vec().into_pyarray(py), cost))
}

#[pyfunction]
fn lfilter<'py>(
    py: Python<'py>,
    num: PyReadonlyArray1<'py, f64>,
    den: PyReadonlyArray1<'py, f64>,
    x: PyReadonlyArray2<'py, f64>,
) -> CoreResult<Bound<'py, PyArray2<f64>>> {
    let (b, a) = (slice1(&num), slice1(&den));
    let (xd, t, k) = slice2(&x);
    let y = py.detach(|| core::lfilter(&b, &a, &xd, t, k))?;
    matrix(py, y, t, k)
}

/// `(Z, C, y'y)` of [`mapping_products`].
type ProductsTuple<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>, f64);

/// Indices (scans or bins) from Python's int64, refusing a negative one by `name`.
fn indices(name: &'static str, a: &PyReadonlyArray1<'_, i64>) -> CoreResult<Vec<usize>> {
    a.as_array()
        .iter()
        .map(|&v| usize::try_from(v))
        .collect::<Result<_, _>>()
        .map_err(|_| {
            CoreErr(CoreError::InvalidArgument {
                name,
                value: "a negative index".into(),
                reason: "must be scan or bin indices, at least 0".into(),
            })
        })
}

/// `(M + P, r)` of [`mapping_normal`].
type NormalPair<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>);

/// `(Z, C, y'y)` of the mapping's criterion (see `cdmpm_core::mapping::mapping_products`): `y` `(n_scans,
/// n_bins)` with zeros where unused, `u` `(n_scans, n)`, the usable times and the bins used.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn mapping_products<'py>(
    py: Python<'py>,
    y: PyReadonlyArray2<'py, f64>,
    u: PyReadonlyArray2<'py, f64>,
    a: PyReadonlyArray1<'py, f64>,
    b: PyReadonlyArray1<'py, f64>,
    delay: usize,
    times: PyReadonlyArray1<'py, i64>,
    valid_bins: PyReadonlyArray1<'py, bool>,
) -> CoreResult<ProductsTuple<'py>> {
    let ((yd, t, m), (ud, tu, n)) = (slice2(&y), slice2(&u));
    if tu != t {
        return Err(dim_err(
            "u",
            format!("({t}, n_actuators), as y"),
            format!("({tu}, {n})"),
        ));
    }
    let mask = bools(&valid_bins);
    if mask.len() != m {
        return Err(dim_err(
            "valid_bins",
            format!("({m},), as y's bins"),
            format!("({},)", mask.len()),
        ));
    }
    let times = indices("times", &times)?;
    let (a, b) = (slice1(&a), slice1(&b));
    let out =
        py.detach(|| core::mapping::mapping_products(&yd, &ud, t, &a, &b, delay, &times, &mask))?;
    let mv = mask.iter().filter(|&&v| v).count();
    Ok((matrix(py, out.z, n, n)?, matrix(py, out.c, mv, n)?, out.yty))
}

/// The criterion `F` of the mapping (see `cdmpm_core::mapping::mapping_loss`), or with `derivatives`
/// `(F, gradient (2 + p,), JJ (2, 2), JK (2, p))`.
#[pyfunction]
#[pyo3(signature = (bins, centres, lever, c, z, cm, yty, penalty, derivatives = false))]
#[allow(clippy::too_many_arguments)]
fn mapping_loss<'py>(
    py: Python<'py>,
    bins: PyReadonlyArray1<'py, f64>,
    centres: PyReadonlyArray1<'py, f64>,
    lever: PyReadonlyArray1<'py, f64>,
    c: PyReadonlyArray1<'py, f64>,
    z: PyReadonlyArray2<'py, f64>,
    cm: PyReadonlyArray2<'py, f64>,
    yty: f64,
    penalty: PyReadonlyArray2<'py, f64>,
    derivatives: bool,
) -> CoreResult<Py<PyAny>> {
    let (bins, centres, lever, c) = (slice1(&bins), slice1(&centres), slice1(&lever), slice1(&c));
    let ((zd, _, _), (cd, _, _), (pd, _, _)) = (slice2(&z), slice2(&cm), slice2(&penalty));
    let p = c.len();
    let out = py.detach(|| {
        core::mapping::mapping_loss(&bins, &centres, &lever, &c, &zd, &cd, yty, &pd, derivatives)
    })?;
    if !derivatives {
        return Ok(out
            .value
            .into_pyobject(py)
            .map_err(|e| dim_err("F", String::new(), e.to_string()))?
            .into_any()
            .unbind());
    }
    let grad = out.grad.into_pyarray(py);
    let jj = matrix(py, out.jj.to_vec(), 2, 2)?;
    let jk = matrix(py, out.jk, 2, p)?;
    let tuple = (out.value, grad, jj, jk)
        .into_pyobject(py)
        .map_err(|e| dim_err("result", String::new(), e.to_string()))?;
    Ok(tuple.into_any().unbind())
}

/// Step 3's regularised normal equations at a mapping, `(M + P, r)` (see
/// `cdmpm_core::mapping::mapping_normal`).
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn mapping_normal<'py>(
    py: Python<'py>,
    n_bins: usize,
    used: PyReadonlyArray1<'py, i64>,
    centres: PyReadonlyArray1<'py, f64>,
    p: usize,
    z: PyReadonlyArray2<'py, f64>,
    cm: PyReadonlyArray2<'py, f64>,
    penalty: PyReadonlyArray2<'py, f64>,
) -> CoreResult<NormalPair<'py>> {
    let used = indices("used", &used)?;
    let centres = slice1(&centres);
    let ((zd, _, _), (cd, _, _), (pd, _, _)) = (slice2(&z), slice2(&cm), slice2(&penalty));
    let (gram, rhs) =
        py.detach(|| core::mapping::mapping_normal(n_bins, &used, &centres, p, &zd, &cd, &pd))?;
    Ok((matrix(py, gram, p, p)?, rhs.into_pyarray(py)))
}

/// The values of two `(T, m)` arrays and their shape.
type Paired<'a> = (Cow<'a, [f64]>, Cow<'a, [f64]>, usize, usize);

/// `(T, m)` arrays `e` and `v` of the same shape: their values and the shape.
fn paired<'a>(
    e: &'a PyReadonlyArray2<'_, f64>,
    v: &'a PyReadonlyArray2<'_, f64>,
) -> CoreResult<Paired<'a>> {
    let ((ed, t, m), (vd, tv, mv)) = (slice2(e), slice2(v));
    if (tv, mv) != (t, m) {
        return Err(dim_err(
            "v",
            format!("({t}, {m}), as e"),
            format!("({tv}, {mv})"),
        ));
    }
    Ok((ed, vd, t, m))
}

/// The bins' lag products of `e` and `v` (see `cdmpm_core::lagsums::lag_products`).
#[pyfunction]
fn lag_products<'py>(
    py: Python<'py>,
    e: PyReadonlyArray2<'py, f64>,
    v: PyReadonlyArray2<'py, f64>,
    max_lag: usize,
) -> CoreResult<Bound<'py, PyArray1<f64>>> {
    let (ed, vd, t, m) = paired(&e, &v)?;
    let out = py.detach(|| core::lagsums::lag_products(&ed, &vd, t, m, max_lag))?;
    Ok(out.into_pyarray(py))
}

/// The AR prefilter of the first-lag share (see `cdmpm_core::lagsums::share_prefilter`); None if singular.
#[pyfunction]
#[allow(clippy::too_many_arguments)]
fn share_prefilter<'py>(
    py: Python<'py>,
    y: PyReadonlyArray2<'py, f64>,
    v: PyReadonlyArray2<'py, f64>,
    h: f64,
    f: f64,
    delay: usize,
    na: usize,
    times: PyReadonlyArray1<'py, i64>,
) -> CoreResult<Option<Bound<'py, PyArray1<f64>>>> {
    let ((yd, t, m), (vd, tv, mv)) = (slice2(&y), slice2(&v));
    if (tv, mv) != (t, m) {
        return Err(dim_err(
            "v",
            format!("({t}, {m}), as y"),
            format!("({tv}, {mv})"),
        ));
    }
    let times = indices("times", &times)?;
    let out =
        py.detach(|| core::lagsums::share_prefilter(&yd, &vd, t, m, h, f, delay, na, &times))?;
    Ok(out.map(|a| a.into_pyarray(py)))
}

/// The residuals' sums against the later input (see `cdmpm_core::lagsums::cross_sums`).
#[pyfunction]
fn cross_sums<'py>(
    py: Python<'py>,
    e: PyReadonlyArray2<'py, f64>,
    v: PyReadonlyArray2<'py, f64>,
    max_shift: usize,
) -> CoreResult<Bound<'py, PyArray1<f64>>> {
    let (ed, vd, t, m) = paired(&e, &v)?;
    let out = py.detach(|| core::lagsums::cross_sums(&ed, &vd, t, m, max_shift))?;
    Ok(out.into_pyarray(py))
}

/// Row-major `gram` and `rhs` of a system of normal equations.
type Normals<'a> = (Cow<'a, [f64]>, Cow<'a, [f64]>);

/// The row-major values of a square `gram` and of `rhs`, checked to match.
fn normal_equations<'a>(
    gram: &'a PyReadonlyArray2<'_, f64>,
    rhs: &'a PyReadonlyArray1<'_, f64>,
) -> CoreResult<Normals<'a>> {
    let (g, gr, gc) = slice2(gram);
    let r = slice1(rhs);
    let l = r.len();
    if gr != l || gc != l {
        return Err(dim_err(
            "gram",
            format!("({l}, {l})"),
            format!("({gr}, {gc})"),
        ));
    }
    Ok((g, r))
}

fn kernel_kind(name: &'static str, kind: &str) -> CoreResult<core::KernelKind> {
    match kind {
        "tc" => Ok(core::KernelKind::Tc),
        "dc" => Ok(core::KernelKind::Dc),
        _ => Err(CoreErr(CoreError::InvalidArgument {
            name,
            value: format!("{kind:?}"),
            reason: "the kernel kind must be 'tc' or 'dc'".into(),
        })),
    }
}

/// `(x, value, iterations, evaluations, success, message)` of [`core::tune`].
type TunedTuple<'py> = (Bound<'py, PyArray1<f64>>, f64, usize, usize, bool, String);

#[pyfunction]
#[pyo3(signature = (gram, rhs, yty, n_rows, s2, blocks, x0, lower, upper, max_iter = 200, ftol = 1e-9, gtol = 1e-4))]
#[allow(clippy::too_many_arguments)]
fn tune_kernel_priors<'py>(
    py: Python<'py>,
    gram: PyReadonlyArray2<'py, f64>,
    rhs: PyReadonlyArray1<'py, f64>,
    yty: f64,
    n_rows: f64,
    s2: f64,
    blocks: Vec<(String, usize)>,
    x0: PyReadonlyArray1<'py, f64>,
    lower: PyReadonlyArray1<'py, f64>,
    upper: PyReadonlyArray1<'py, f64>,
    max_iter: usize,
    ftol: f64,
    gtol: f64,
) -> CoreResult<TunedTuple<'py>> {
    let (g, r) = normal_equations(&gram, &rhs)?;
    let mut kinds = Vec::with_capacity(blocks.len());
    for (kind, size) in blocks {
        kinds.push((kernel_kind("blocks", &kind)?, size));
    }
    let (x0, lo, hi) = (slice1(&x0), slice1(&lower), slice1(&upper));
    let options = core::TuneOptions {
        max_iter,
        ftol,
        gtol,
    };
    let t = py.detach(|| core::tune(&g, &r, yty, n_rows, s2, &kinds, &x0, &lo, &hi, options))?;
    Ok((
        t.x.into_pyarray(py),
        t.value,
        t.iterations,
        t.evaluations,
        t.success,
        t.message,
    ))
}

/// `(value, gradient or None)` of [`core::neg_log_marginal_likelihood`].
type Marginal<'py> = (f64, Option<Bound<'py, PyArray1<f64>>>);

#[pyfunction]
#[pyo3(signature = (gram, rhs, yty, n_rows, s2, priors, gradient = true))]
#[allow(clippy::too_many_arguments)]
fn neg_log_marginal_likelihood<'py>(
    py: Python<'py>,
    gram: PyReadonlyArray2<'py, f64>,
    rhs: PyReadonlyArray1<'py, f64>,
    yty: f64,
    n_rows: f64,
    s2: f64,
    priors: Vec<(String, usize, f64, f64, f64)>,
    gradient: bool,
) -> CoreResult<Marginal<'py>> {
    let (g, r) = normal_equations(&gram, &rhs)?;
    let mut blocks = Vec::with_capacity(priors.len());
    for (kind, size, scale, decay, corr) in priors {
        let kind = kernel_kind("priors", &kind)?;
        blocks.push(core::KernelPrior {
            kind,
            size,
            scale,
            decay,
            corr,
        });
    }
    let out = py
        .detach(|| core::neg_log_marginal_likelihood(&g, &r, yty, n_rows, s2, &blocks, gradient))?;
    Ok((out.value, out.gradient.map(|v| v.into_pyarray(py))))
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyBasis>()?;
    m.add_class::<PyCsrMatrix>()?;
    m.add_class::<PyBandedQp>()?;
    m.add_class::<PyWindow>()?;
    m.add_function(wrap_pyfunction!(prepare_window, m)?)?;
    m.add_function(wrap_pyfunction!(column_stats, m)?)?;
    m.add_function(wrap_pyfunction!(solve_regularised, m)?)?;
    m.add_function(wrap_pyfunction!(fit_spatial, m)?)?;
    m.add_function(wrap_pyfunction!(fit_spatial_whitened, m)?)?;
    m.add_function(wrap_pyfunction!(lfilter, m)?)?;
    m.add_function(wrap_pyfunction!(mapping_products, m)?)?;
    m.add_function(wrap_pyfunction!(mapping_loss, m)?)?;
    m.add_function(wrap_pyfunction!(mapping_normal, m)?)?;
    m.add_function(wrap_pyfunction!(lag_products, m)?)?;
    m.add_function(wrap_pyfunction!(share_prefilter, m)?)?;
    m.add_function(wrap_pyfunction!(cross_sums, m)?)?;
    m.add_function(wrap_pyfunction!(neg_log_marginal_likelihood, m)?)?;
    m.add_function(wrap_pyfunction!(tune_kernel_priors, m)?)?;
    Ok(())
}
