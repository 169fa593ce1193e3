//! Property test: whatever shapes and values a caller passes, the core returns a value or a `CoreError`, never
//! a panic.

use cdmpm_core::{fit_spatial, lfilter, solve_regularised, Basis, Orders, Window};
use proptest::prelude::*;

fn value() -> impl Strategy<Value = f64> {
    prop_oneof![8 => -3.0f64..3.0, 1 => Just(f64::NAN), 1 => Just(f64::INFINITY), 1 => Just(0.0)]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 96, ..ProptestConfig::default() })]

    #[test]
    fn window_never_panics(
        m in 1usize..9, n in 0usize..4, nt in 0usize..25, p in 1usize..5,
        delay in 0usize..4, na in 0usize..4, nb in 0usize..4,
        centres in prop::collection::vec(-2.0f64..10.0, 0..4),
        data in prop::collection::vec(value(), 0..300),
        flags in prop::collection::vec(any::<bool>(), 0..40),
        extra in -1isize..2,
    ) {
        let centres: Vec<f64> = centres.into_iter().take(n).collect();
        let Ok(basis) = Basis::new(m, &centres, p) else { return Ok(()); };
        let n = centres.len();
        let take = |len: usize, off: usize| -> Vec<f64> { (0..len).map(|k| data.get((k + off) % data.len().max(1)).copied().unwrap_or(0.5)).collect() };
        let ylen = ((nt * m) as isize + extra).max(0) as usize;
        let y = take(ylen, 0);
        let u = take(nt * n, 7);
        let vb: Vec<bool> = (0..m).map(|k| flags.get(k).copied().unwrap_or(true)).collect();
        let vs: Vec<bool> = (0..nt).map(|k| flags.get(k + 3).copied().unwrap_or(true)).collect();
        let c = take(p, 3);
        let _ = basis.dense(&c);
        let _ = basis.apply(&c, &u, nt);
        let _ = basis.apply_transpose(&c, &y, nt);
        if let Ok(w) = Window::new(&y, &u, nt, &basis, Orders { delay, na, nb }, &vb, &vs) {
            let a = take(na, 1);
            let b = take(nb + 1, 2);
            let _ = w.step1(&c);
            let _ = w.step3(&a, &b);
            let _ = w.loss(&a, &b, &c);
            let _ = w.residual_covariance(&a, &b, &c);
            let _ = w.temporal_fit(&a, &c, 0.0, 0.99);
            let _ = w.step1(&take(p + 1, 0));
        }
    }

    #[test]
    fn small_functions_never_panic(
        l in 0usize..5,
        vals in prop::collection::vec(value(), 0..60),
        t in 0usize..6, k in 0usize..3,
        bw in -1.0f64..50.0,
    ) {
        let take = |len: usize, off: usize| -> Vec<f64> { (0..len).map(|q| vals.get((q + off) % vals.len().max(1)).copied().unwrap_or(1.0)).collect() };
        let _ = solve_regularised(&take(l * l, 0), &take(l, 1), &take(l * l, 2));
        let _ = lfilter(&take(k + 1, 0), &take(k, 1), &take(t * k, 2), t, k);
        let r = fit_spatial(&take(l, 0), bw, &take(4 * k, 3), &take(4, 1), &take(4, 2));
        if let Ok((th, c)) = r {
            prop_assert!(!c.is_nan() && th.iter().all(|v| !v.is_nan()));
        }
    }
}
