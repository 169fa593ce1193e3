//! Criterion benches of the cdmpm-core kernels at the paper's size (m=222, n=74, N=400, na=20, nb=50, p=30) and
//! at 2000 bins x 300 actuators. `full_window` is the SPEC section 7 unit of work: prepare a window, 5 iterations
//! of (step1, step3), one temporal fit. `alternate_tuned` and `alternate_fixed` are the identification's one core
//! call for steps 1-3 (5 iterations, the priors tuned in the window or held), `window_tuned` that call with the
//! window's preparation and the temporal step: the core's share of a window on `identify`'s default path.
//! `banded_cholesky` is the constrained MPC's unit of work (`cdmpm.qp.BandedQP`: about 12 factorisations a step):
//! issue 11's reproduction at paper size (296 moves; the interior point's band 52, the polish's 79) and at
//! 2000 x 300 (1200 moves; bands 20 and 35).

#![allow(clippy::expect_used)]

use cdmpm_core::banded::BandMatrix;
use cdmpm_core::{
    alternate, fit_spatial, solve_regularised, solve_regularised_with, Basis, Orders, Priors,
    TuneOptions, Window,
};
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;

struct Case {
    name: &'static str,
    basis: Basis,
    y: Vec<f64>,
    u: Vec<f64>,
    nt: usize,
    orders: Orders,
    valid_bins: Vec<bool>,
    valid_scans: Vec<bool>,
    a: Vec<f64>,
    b: Vec<f64>,
    c: Vec<f64>,
}

/// Deterministic pseudo-random values in (-1, 1) (no rand dependency).
fn noise(n: usize, seed: u64) -> Vec<f64> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        })
        .collect()
}

fn case(name: &'static str, m: usize, n: usize, nt: usize) -> Case {
    let (na, nb, p) = (20, 50, 30);
    let k = m as f64 / n as f64;
    let centres: Vec<f64> = (0..n).map(|j| k * j as f64 + (k - 1.0) / 2.0).collect();
    let basis = Basis::new(m, &centres, p).expect("basis");
    Case {
        name,
        basis,
        y: noise(nt * m, 1),
        u: noise(nt * n, 2),
        nt,
        orders: Orders { delay: 1, na, nb },
        valid_bins: vec![true; m],
        valid_scans: vec![true; nt],
        a: noise(na, 3).iter().map(|v| 0.05 * v).collect(),
        b: noise(nb + 1, 4),
        c: (0..p).map(|q| (-(q as f64) / 5.0).exp()).collect(),
    }
}

fn window(cs: &Case) -> Window {
    Window::new(
        &cs.y,
        &cs.u,
        cs.nt,
        &cs.basis,
        cs.orders,
        &cs.valid_bins,
        &cs.valid_scans,
    )
    .expect("window")
}

fn bench_window(cr: &mut Criterion) {
    for cs in [
        case("paper", 222, 74, 400),
        case("2000x300", 2000, 300, 400),
    ] {
        let mut g = cr.benchmark_group(cs.name);
        g.sample_size(20);
        let w = window(&cs);
        g.bench_function("window_new", |bch| bch.iter(|| black_box(window(&cs))));
        g.bench_function("step1", |bch| {
            bch.iter(|| black_box(w.step1(&cs.c).expect("step1")))
        });
        g.bench_function("step3", |bch| {
            bch.iter(|| black_box(w.step3(&cs.a, &cs.b).expect("step3")))
        });
        g.bench_function("temporal_fit", |bch| {
            bch.iter(|| black_box(w.temporal_fit(&cs.a, &cs.c, 0.01, 0.99).expect("temporal")))
        });
        g.bench_function("loss", |bch| {
            bch.iter(|| black_box(w.loss(&cs.a, &cs.b, &cs.c).expect("loss")))
        });
        g.bench_function("residuals", |bch| {
            bch.iter(|| black_box(w.residuals(&cs.a, &cs.b, &cs.c).expect("residuals")))
        });
        g.bench_function("full_window", |bch| {
            bch.iter(|| {
                let w = window(&cs);
                for _ in 0..5 {
                    black_box(w.step1(&cs.c).expect("step1"));
                    black_box(w.step3(&cs.a, &cs.b).expect("step3"));
                }
                black_box(w.temporal_fit(&cs.a, &cs.c, 0.01, 0.99).expect("temporal"))
            })
        });
        let tuned = Priors::Tuned {
            options: TuneOptions::default(),
            noise: true,
        };
        g.bench_function("alternate_tuned", |bch| {
            bch.iter(|| black_box(alternate(&w, &cs.c, &tuned, None, 5, 0.0).expect("alternate")))
        });
        let fixed = match alternate(&w, &cs.c, &tuned, None, 5, 0.0)
            .expect("alternate")
            .priors
        {
            Some((a, b, c)) => Priors::Fixed { a, b, c },
            None => Priors::None,
        };
        g.bench_function("alternate_fixed", |bch| {
            bch.iter(|| black_box(alternate(&w, &cs.c, &fixed, None, 5, 0.0).expect("alternate")))
        });
        g.bench_function("window_tuned", |bch| {
            bch.iter(|| {
                let w = window(&cs);
                let als = alternate(&w, &cs.c, &tuned, None, 5, 0.0).expect("alternate");
                black_box(
                    w.temporal_step(&als.a, &als.c, 0.01, 0.99, 1e-3)
                        .expect("temporal"),
                )
            })
        });
        if cs.name == "paper" {
            let nm = w.step1(&cs.c).expect("step1");
            let l = nm.rhs.len();
            let pen: Vec<f64> = (0..l * l)
                .map(|q| if q % (l + 1) == 0 { 1e-3 } else { 0.0 })
                .collect();
            g.bench_function("solve_regularised_71", |bch| {
                bch.iter(|| black_box(solve_regularised(&nm.gram, &nm.rhs, &pen).expect("solve")))
            });
            g.bench_function("solve_regularised_71_no_condition", |bch| {
                bch.iter(|| {
                    black_box(
                        solve_regularised_with(&nm.gram, &nm.rhs, &pen, false).expect("solve"),
                    )
                })
            });
            let knots: Vec<f64> = (0..30)
                .map(|q| {
                    cdmpm_core::spatial::response(q as f64 * 20.8398, &[0.38, 269.0, 0.10, 1.5])
                })
                .collect();
            g.bench_function("fit_spatial", |bch| {
                bch.iter(|| {
                    black_box(
                        fit_spatial(
                            &knots,
                            20.8398,
                            &[0.3, 200.0, 0.2, 4.0],
                            &[1e-6, 1.0, 0.0, 0.0],
                            &[10.0, 5000.0, 1.0, 50.0],
                        )
                        .expect("fit"),
                    )
                })
            });
            // As identify calls it: eight starts (four widths x two shapes).
            let starts: Vec<f64> = [1.0, 0.6, 1.5, 2.2]
                .iter()
                .flat_map(|w| [[0.3, 200.0 * w, 0.2, 4.0], [0.3, 200.0 * w, 0.05, 1.0]])
                .flatten()
                .collect();
            g.bench_function("fit_spatial_8_starts", |bch| {
                bch.iter(|| {
                    black_box(
                        fit_spatial(
                            &knots,
                            20.8398,
                            &starts,
                            &[1e-6, 1.0, 0.0, 0.0],
                            &[10.0, 5000.0, 1.0, 50.0],
                        )
                        .expect("fit"),
                    )
                })
            });
        }
        g.finish();
    }
}

/// A symmetric positive-definite band whose entries decay with the distance to the diagonal (as `G^T G` does).
fn band(n: usize, bw: usize) -> BandMatrix {
    let mut m = BandMatrix::zeros(n, bw);
    let vals = noise(n * (bw + 1), 7);
    for i in 0..n {
        for j in i.saturating_sub(bw)..=i {
            let s = m.slot(i, j);
            let d = (i - j) as f64;
            m.data_mut()[s] = if i == j {
                2.0 * bw as f64 + 1.0
            } else {
                vals[s] / (1.0 + d)
            };
        }
    }
    m
}

fn bench_banded(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("banded_cholesky");
    for &(n, bw) in &[(296usize, 52usize), (296, 79), (1200, 20), (1200, 35)] {
        let a = band(n, bw);
        let mut f = a.clone();
        let mut inv = Vec::new();
        g.bench_function(format!("n{n}_bw{bw}"), |bch| {
            bch.iter(|| {
                f.data_mut().copy_from_slice(a.data());
                f.cholesky_in_place(&mut inv).expect("positive definite");
                black_box(&f);
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench_window, bench_banded);
criterion_main!(benches);
