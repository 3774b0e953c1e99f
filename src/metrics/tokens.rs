//! Scene-token diagnostics of one view's N_s x D token matrix, in f64 on the host:
//! - `mean_cosine_similarity`: mean of cos(t_i, t_j) over the N_s (N_s - 1) ordered pairs
//!   i != j (1 when all tokens point the same way: collapse);
//! - `effective_rank`: exp(H(p)), p_i = sigma_i / sum sigma, H the Shannon entropy (natural
//!   log), sigma the singular values of the token matrix (Roy and Vetterli 2007): 1 for a
//!   rank-1 matrix, N_s for N_s orthogonal tokens of equal norm.
//!
//! The singular values come from a cyclic Jacobi eigen-solve of the N_s x N_s Gram matrix
//! T T^T (sigma_i = sqrt(lambda_i)), which is exact to rounding for the few tokens a view has.
use crate::{Error, Result};

fn check(tokens: &[f32], n: usize, d: usize) -> Result<()> {
    if n == 0 || d == 0 || tokens.len() != n * d {
        return Err(Error::Shape {
            op: "token diagnostics",
            detail: format!("need {n} x {d} = {} values, got {}", n * d, tokens.len()),
        });
    }
    if let Some(i) = tokens.iter().position(|v| !v.is_finite()) {
        return Err(Error::NonFinite(format!(
            "token diagnostics: token {} element {} is {}",
            i / d,
            i % d,
            tokens[i]
        )));
    }
    Ok(())
}

/// Gram matrix G = T T^T (n x n, row-major) of `tokens` (n x d, row-major).
fn gram(tokens: &[f32], n: usize, d: usize) -> Vec<f64> {
    let row = |i: usize| &tokens[i * d..(i + 1) * d];
    let mut g = vec![0.0f64; n * n];
    for i in 0..n {
        for j in i..n {
            let v: f64 = row(i)
                .iter()
                .zip(row(j))
                .map(|(&a, &b)| a as f64 * b as f64)
                .sum();
            g[i * n + j] = v;
            g[j * n + i] = v;
        }
    }
    g
}

/// Eigenvalues of a symmetric n x n matrix (row-major) by cyclic Jacobi rotations.
pub fn symmetric_eigenvalues(mut a: Vec<f64>, n: usize) -> Vec<f64> {
    assert_eq!(a.len(), n * n, "symmetric_eigenvalues: {n} x {n} matrix");
    let scale: f64 = a.iter().map(|v| v * v).sum::<f64>().sqrt();
    for _sweep in 0..100 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * n + j] * a[i * n + j])
            .sum::<f64>()
            .sqrt();
        if off <= 1e-15 * scale.max(f64::MIN_POSITIVE) {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq == 0.0 {
                    continue;
                }
                // Rotation angle that zeroes a[p][q] (Golub and Van Loan, alg. 8.4.1).
                let tau = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
                let t = tau.signum() / (tau.abs() + (1.0 + tau * tau).sqrt());
                let t = if tau == 0.0 { 1.0 } else { t };
                let c = 1.0 / (1.0 + t * t).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[k * n + p], a[k * n + q]);
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[p * n + k], a[q * n + k]);
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
            }
        }
    }
    (0..n).map(|i| a[i * n + i]).collect()
}

/// Singular values of the n x d token matrix, largest first.
pub fn singular_values(tokens: &[f32], n: usize, d: usize) -> Result<Vec<f64>> {
    check(tokens, n, d)?;
    let mut s: Vec<f64> = symmetric_eigenvalues(gram(tokens, n, d), n)
        .into_iter()
        .map(|l| l.max(0.0).sqrt())
        .collect();
    s.sort_by(|a, b| b.total_cmp(a));
    Ok(s)
}

/// exp(entropy of the normalised singular values); an all-zero matrix is an error.
pub fn effective_rank(tokens: &[f32], n: usize, d: usize) -> Result<f64> {
    let s = singular_values(tokens, n, d)?;
    let total: f64 = s.iter().sum();
    if total <= 0.0 {
        return Err(Error::Data(
            "effective rank: the token matrix is all zeros".into(),
        ));
    }
    let h: f64 = s
        .iter()
        .map(|&v| v / total)
        .filter(|&p| p > 0.0)
        .map(|p| -p * p.ln())
        .sum();
    Ok(h.exp())
}

/// Mean off-diagonal cosine similarity; needs n >= 2 and no zero token.
pub fn mean_cosine_similarity(tokens: &[f32], n: usize, d: usize) -> Result<f64> {
    check(tokens, n, d)?;
    if n < 2 {
        return Err(Error::Shape {
            op: "token similarity",
            detail: format!("needs at least 2 tokens, got {n}"),
        });
    }
    let g = gram(tokens, n, d);
    if let Some(i) = (0..n).find(|&i| g[i * n + i] == 0.0) {
        return Err(Error::Data(format!(
            "token similarity: token {i} is all zeros (no direction)"
        )));
    }
    let mut sum = 0.0;
    for i in 0..n {
        for j in 0..n {
            if i != j {
                sum += g[i * n + j] / (g[i * n + i] * g[j * n + j]).sqrt();
            }
        }
    }
    Ok(sum / (n * (n - 1)) as f64)
}

/// Both diagnostics of one view.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct TokenStats {
    pub similarity: f64,
    pub effective_rank: f64,
}

pub fn token_stats(tokens: &[f32], n: usize, d: usize) -> Result<TokenStats> {
    Ok(TokenStats {
        similarity: mean_cosine_similarity(tokens, n, d)?,
        effective_rank: effective_rank(tokens, n, d)?,
    })
}

/// Stats of each of `views` views of a [views, n, d] token buffer, and their mean.
pub fn per_view_stats(
    tokens: &[f32],
    views: usize,
    n: usize,
    d: usize,
) -> Result<(Vec<TokenStats>, TokenStats)> {
    if views == 0 || tokens.len() != views * n * d {
        return Err(Error::Shape {
            op: "token diagnostics",
            detail: format!(
                "need {views} views x {n} x {d} = {} values, got {}",
                views * n * d,
                tokens.len()
            ),
        });
    }
    let each = tokens
        .chunks(n * d)
        .enumerate()
        .map(|(v, t)| token_stats(t, n, d).map_err(|e| Error::Data(format!("view {v}: {e}"))))
        .collect::<Result<Vec<_>>>()?;
    let k = views as f64;
    let mean = TokenStats {
        similarity: each.iter().map(|s| s.similarity).sum::<f64>() / k,
        effective_rank: each.iter().map(|s| s.effective_rank).sum::<f64>() / k,
    };
    Ok((each, mean))
}
