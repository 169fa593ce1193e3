//! `cdmpm-core`: the numerical core of cdmpm, pure Rust and free of Python.
//!
//! The identification of a CD process (SPEC section 2) is dominated by the pooled Gram matrices of its two
//! alternating least-squares steps. They are formed here from lagged products in actuator space, never from the
//! stacked `(m N) x L` regressor; see [`window::Window`].

#![cfg_attr(
    test,
    allow(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::needless_range_loop,
        clippy::too_many_arguments
    )
)]

pub mod alternate;
pub mod augmented;
pub mod banded;
pub mod basis;
pub mod error;
pub mod filter;
pub mod kernels;
pub mod lagged;
pub mod lagsums;
pub mod mapping;
pub mod marginal;
pub mod prepare;
pub mod qp;
pub mod solve;
pub mod sparse;
pub mod spatial;
pub mod temporal;
#[cfg(test)]
pub(crate) mod testutil;
pub mod window;

pub use alternate::{alternate, Alternated, Priors, Tuning};
pub use basis::Basis;
pub use error::{CoreError, Result};
pub use filter::lfilter;
pub use marginal::{
    neg_log_marginal_likelihood, tune, KernelKind, KernelPrior, MarginalLikelihood, TuneOptions,
    Tuned,
};
pub use prepare::{column_stats, prepare, ColumnStats, OperatingPoint, Prepared};
pub use qp::{BandedQp, QpSettings, QpSolution};
pub use solve::{solve_regularised, solve_regularised_with, Solution};
pub use sparse::CsrMatrix;
pub use spatial::{fit_spatial, fit_spatial_whitened};
pub use window::{Normal, Orders, TemporalFit, Window};
