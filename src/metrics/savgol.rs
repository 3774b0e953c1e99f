//! Savitzky-Golay smoothing and differentiation as scipy's `savgol_filter` computes it in its
//! default `interp` mode, the filter NAVSIM's comfort metrics use: each output is the
//! least-squares polynomial of order `poly` over a window of `window` samples (centred, or
//! the first / last window near the ends), or its `deriv`-th derivative, at that sample.
//! A window as long as the series is one global polynomial fit.

/// `y` sampled every `delta` seconds; `window` odd with `poly < window <= y.len()`
/// (clamped to the longest odd window that fits; a series too short to fit `poly` comes
/// back as zeros).
pub fn savgol(y: &[f64], window: usize, poly: usize, deriv: usize, delta: f64) -> Vec<f64> {
    let n = y.len();
    let mut w = window.min(n);
    if w.is_multiple_of(2) {
        w = w.saturating_sub(1);
    }
    if w <= poly || n == 0 {
        return vec![0.0; n];
    }
    let half = w / 2;
    let mut out = vec![0.0; n];
    let mut fit: Option<(usize, Vec<f64>)> = None;
    for (i, o) in out.iter_mut().enumerate() {
        let start = i.saturating_sub(half).min(n - w);
        if fit.as_ref().is_none_or(|(s, _)| *s != start) {
            fit = Some((start, poly_fit(&y[start..start + w], poly)));
        }
        let c = &fit.as_ref().unwrap().1;
        // t in [-1, 1] across the window: d/dk = (1 / half) d/dt
        let t = (i as f64 - (start + half) as f64) / half as f64;
        let mut v = 0.0;
        for (j, cj) in c.iter().enumerate().skip(deriv) {
            let falling: f64 = (0..deriv).map(|r| (j - r) as f64).product();
            v += cj * falling * t.powi((j - deriv) as i32);
        }
        *o = v / (half as f64 * delta).powi(deriv as i32);
    }
    out
}

/// Least-squares coefficients c_0..c_poly of sum c_j t^j over `y`, t evenly in [-1, 1]
/// (normal equations by Gaussian elimination; indices as in the maths).
#[allow(clippy::needless_range_loop)]
fn poly_fit(y: &[f64], poly: usize) -> Vec<f64> {
    let k = poly + 1;
    let half = (y.len() / 2) as f64;
    let mut ata = vec![vec![0.0; k]; k];
    let mut aty = vec![0.0; k];
    for (i, &yi) in y.iter().enumerate() {
        let t = (i as f64 - half) / half;
        let pw: Vec<f64> = (0..k).map(|j| t.powi(j as i32)).collect();
        for a in 0..k {
            aty[a] += pw[a] * yi;
            for b in 0..k {
                ata[a][b] += pw[a] * pw[b];
            }
        }
    }
    // Gaussian elimination with partial pivoting (k <= 4)
    for c in 0..k {
        let p = (c..k)
            .max_by(|&a, &b| ata[a][c].abs().total_cmp(&ata[b][c].abs()))
            .unwrap();
        ata.swap(c, p);
        aty.swap(c, p);
        for r in c + 1..k {
            let f = ata[r][c] / ata[c][c];
            for j in c..k {
                ata[r][j] -= f * ata[c][j];
            }
            aty[r] -= f * aty[c];
        }
    }
    let mut x = vec![0.0; k];
    for r in (0..k).rev() {
        let s: f64 = (r + 1..k).map(|j| ata[r][j] * x[j]).sum();
        x[r] = (aty[r] - s) / ata[r][r];
    }
    x
}
