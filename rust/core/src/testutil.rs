//! Test helpers: a small deterministic generator and random window problems with gaps, invalid bins and NaN
//! in the places the window must never read.

pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407)
            | 1)
    }
    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Roughly standard normal (sum of uniforms).
    pub fn normal(&mut self) -> f64 {
        (0..6).map(|_| self.uniform()).sum::<f64>() - 3.0
    }
    pub fn vec(&mut self, n: usize) -> Vec<f64> {
        (0..n).map(|_| self.normal()).collect()
    }
}

pub struct Problem {
    pub m: usize,
    pub n: usize,
    pub nt: usize,
    pub p: usize,
    pub centres: Vec<f64>,
    pub y: Vec<f64>,
    pub u: Vec<f64>,
    pub valid_bins: Vec<bool>,
    pub valid_scans: Vec<bool>,
}

/// A random problem; `gaps` marks scans invalid (and NaN), invalid bins are NaN in y.
pub fn problem(
    seed: u64,
    m: usize,
    n: usize,
    nt: usize,
    p: usize,
    gaps: &[usize],
    bad_bins: &[usize],
) -> Problem {
    let mut rng = Rng::new(seed);
    let spacing = m as f64 / n as f64;
    let centres: Vec<f64> = (0..n)
        .map(|j| spacing * j as f64 + 0.37 + 0.2 * rng.uniform())
        .collect();
    let mut y = rng.vec(nt * m);
    let mut u = rng.vec(nt * n);
    let mut valid_scans = vec![true; nt];
    let mut valid_bins = vec![true; m];
    for &t in gaps {
        valid_scans[t] = false;
        y[t * m..(t + 1) * m].iter_mut().for_each(|v| *v = f64::NAN);
        u[t * n..(t + 1) * n].iter_mut().for_each(|v| *v = f64::NAN);
    }
    for &i in bad_bins {
        valid_bins[i] = false;
        for t in 0..nt {
            y[t * m + i] = f64::NAN;
        }
    }
    Problem {
        m,
        n,
        nt,
        p,
        centres,
        y,
        u,
        valid_bins,
        valid_scans,
    }
}

/// `y`/`u` with NaN (unusable values) replaced by 0.
pub fn zeroed(x: &[f64]) -> Vec<f64> {
    x.iter()
        .map(|v| if v.is_finite() { *v } else { 0.0 })
        .collect()
}

pub fn close(a: f64, b: f64, scale: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (scale.abs() + 1e-300)
}
