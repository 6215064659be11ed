//! The eigen solvers behind the PCA: Lanczos with full re-orthogonalisation for the top three
//! eigenpairs of a `C x C` covariance, implicit QL for the small tridiagonal matrix, Jacobi for
//! the 3 x 3 Rayleigh-Ritz refinement, and the components' sign convention.

use crate::rng::SplitMix64 as SplitMix;

/// Applies the sign convention of [`super::PcaBasis`] components: the entry with the largest
/// absolute value (first on ties) is made positive. Returns whether `v` was negated.
pub(super) fn sign_normalise(v: &mut [f64]) -> bool {
    let mut best = 0;
    for (j, x) in v.iter().enumerate() {
        if x.abs() > v[best].abs() {
            best = j;
        }
    }
    let flip = v.get(best).is_some_and(|&x| x < 0.0);
    if flip {
        v.iter_mut().for_each(|x| *x = -*x);
    }
    flip
}

/// Rayleigh-Ritz in the span of three components: the eigen-decomposition of the 3 x 3
/// covariance `cov` of the projections onto `components`. Returns the variances along the new
/// directions (descending), the rotation `rot` (new direction `k` = sum over `j` of
/// `rot[j][k] * components[j]`) and the new directions themselves, each signed by
/// [`sign_normalise`] (the matching column of `rot` negated with it).
pub(super) fn rayleigh_ritz(
    cov: &[[f64; 3]; 3],
    components: &[Vec<f32>; 3],
) -> ([f64; 3], [[f64; 3]; 3], [Vec<f64>; 3]) {
    let (vals, mut rot) = sym3_eigen(*cov);
    let c = components[0].len();
    let dirs = std::array::from_fn(|k| {
        let mut v: Vec<f64> = (0..c)
            .map(|i| (0..3).map(|j| rot[j][k] * components[j][i] as f64).sum())
            .collect();
        if sign_normalise(&mut v) {
            for row in rot.iter_mut() {
                row[k] = -row[k];
            }
        }
        v
    });
    (vals, rot, dirs)
}

/// Eigenvalues (descending) and eigenvectors (the columns of the returned matrix) of a
/// symmetric 3 x 3 matrix, by cyclic Jacobi rotations.
pub(super) fn sym3_eigen(mut a: [[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _sweep in 0..50 {
        let off = a[0][1].abs() + a[0][2].abs() + a[1][2].abs();
        let scale = a[0][0].abs() + a[1][1].abs() + a[2][2].abs();
        if off <= f64::EPSILON * scale.max(f64::MIN_POSITIVE) {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q] == 0.0 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let sign = if theta >= 0.0 { 1.0 } else { -1.0 };
            let t = sign / (theta.abs() + theta.hypot(1.0));
            let c = 1.0 / t.hypot(1.0);
            let s = t * c;
            // A <- J^T A J with J the rotation in the (p, q) plane; V <- V J.
            for row in a.iter_mut() {
                let (akp, akq) = (row[p], row[q]);
                row[p] = c * akp - s * akq;
                row[q] = s * akp + c * akq;
            }
            let (rp, rq) = (a[p], a[q]);
            a[p] = std::array::from_fn(|k| c * rp[k] - s * rq[k]);
            a[q] = std::array::from_fn(|k| s * rp[k] + c * rq[k]);
            for row in v.iter_mut() {
                let (vp, vq) = (row[p], row[q]);
                row[p] = c * vp - s * vq;
                row[q] = s * vp + c * vq;
            }
        }
    }
    let d = [a[0][0], a[1][1], a[2][2]];
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| d[j].total_cmp(&d[i]));
    let vals = order.map(|i| d[i]);
    let mut vecs = [[0f64; 3]; 3];
    for (k, &i) in order.iter().enumerate() {
        for r in 0..3 {
            vecs[r][k] = v[r][i];
        }
    }
    (vals, vecs)
}

pub(super) fn dot64(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0f64; 4];
    let split = a.len() / 4 * 4;
    for (x, y) in a[..split].chunks_exact(4).zip(b[..split].chunks_exact(4)) {
        for l in 0..4 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = acc[0] + acc[1] + (acc[2] + acc[3]);
    for (x, y) in a[split..].iter().zip(&b[split..]) {
        s += x * y;
    }
    s
}

/// Subtracts from `w` its projection on every (orthonormal) vector of `q`, twice
/// ("twice is enough": one classical Gram-Schmidt pass loses orthogonality in floating point).
pub(super) fn reorthogonalise(w: &mut [f64], q: &[Vec<f64>]) {
    for _ in 0..2 {
        for qi in q {
            let h = dot64(qi, w);
            for (x, y) in w.iter_mut().zip(qi) {
                *x -= h * y;
            }
        }
    }
}

/// Largest Krylov dimension Lanczos may build. Well-separated top eigenvalues converge in a few
/// dozen steps; the cap bounds the cost for adversarial, clustered spectra (the Ritz vectors are
/// then still the best the subspace offers).
pub(super) const KRYLOV_MAX: usize = 192;
/// Relative residual `|A v - theta v| / theta_max` at which a Ritz pair counts as converged.
pub(super) const LANCZOS_TOL: f64 = 1e-9;

/// Top three eigenpairs (descending) of the symmetric `c x c` matrix `a` (row-major): Lanczos
/// with full re-orthogonalisation, restarted with a fresh orthogonal vector on breakdown (an
/// invariant subspace, e.g. rank-deficient data), converged when the three largest Ritz pairs
/// have residual `|beta * s_last|` below [`LANCZOS_TOL`] relative to the largest. For `c < 3` the
/// missing components are zero vectors with eigenvalue 0. Signs follow the largest-entry-positive
/// convention of [`super::PcaBasis`].
pub(super) fn top3_eigen(a: &[f64], c: usize) -> ([Vec<f64>; 3], [f64; 3]) {
    let kmax = c.min(KRYLOV_MAX);
    let mut rng = SplitMix::new(0x5EED_BE57_0000_0001);
    let anorm = (0..c).map(|i| a[i * c + i].abs()).fold(0.0, f64::max);
    let fresh = |rng: &mut SplitMix, q: &[Vec<f64>]| -> Option<Vec<f64>> {
        // A new direction orthogonal to the basis; a few tries cover unlucky draws.
        for _ in 0..4 {
            let mut v: Vec<f64> = (0..c).map(|_| rng.next_signed()).collect();
            reorthogonalise(&mut v, q);
            let nrm = dot64(&v, &v).sqrt();
            if nrm > 1e-8 {
                v.iter_mut().for_each(|x| *x /= nrm);
                return Some(v);
            }
        }
        None
    };
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(kmax);
    let mut alpha: Vec<f64> = Vec::with_capacity(kmax);
    let mut beta: Vec<f64> = Vec::with_capacity(kmax);
    let mut next = fresh(&mut rng, &q);
    let mut w = vec![0f64; c];
    let mut result: Option<(Vec<f64>, Vec<f64>)> = None;
    let mut next_check = 8;
    while let Some(qj) = next.take() {
        for (i, wi) in w.iter_mut().enumerate() {
            *wi = dot64(&a[i * c..(i + 1) * c], &qj);
        }
        let aj = dot64(&qj, &w);
        q.push(qj);
        reorthogonalise(&mut w, &q);
        alpha.push(aj);
        let b = dot64(&w, &w).sqrt();
        let m = q.len();
        let last = m == kmax;
        let breakdown = b <= 1e-12 * anorm.max(f64::MIN_POSITIVE);
        if last || m >= next_check {
            next_check = m + (m / 2).max(8);
            let (theta, z) = tridiagonal_eigen(&alpha, &beta);
            let order = descending(&theta);
            let top = &order[..3.min(m)];
            let scale = theta[order[0]].abs().max(f64::MIN_POSITIVE);
            let converged = breakdown
                || top
                    .iter()
                    .all(|&i| (b * z[(m - 1) * m + i]).abs() <= LANCZOS_TOL * scale);
            if last || (m >= 3.min(c) && converged) {
                result = Some((theta, z));
                break;
            }
        }
        if breakdown {
            next = fresh(&mut rng, &q);
            beta.push(0.0);
        } else {
            next = Some(w.iter().map(|x| x / b).collect());
            beta.push(b);
        }
        if next.is_none() {
            // The basis spans everything reachable: solve what we have.
            break;
        }
    }
    let (theta, z) = result.unwrap_or_else(|| tridiagonal_eigen(&alpha, &beta[..alpha.len() - 1]));
    let m = alpha.len();
    let order = descending(&theta);
    let mut comps: [Vec<f64>; 3] = Default::default();
    let mut vals = [0f64; 3];
    for k in 0..3 {
        let mut v = vec![0f64; c];
        if let Some(&i) = order.get(k) {
            for (j, qj) in q.iter().enumerate() {
                let s = z[j * m + i];
                for (x, y) in v.iter_mut().zip(qj) {
                    *x += s * y;
                }
            }
            let nrm = dot64(&v, &v).sqrt();
            if nrm > 0.0 {
                v.iter_mut().for_each(|x| *x /= nrm);
            }
            vals[k] = theta[i].max(0.0);
            sign_normalise(&mut v);
        }
        comps[k] = v;
    }
    (comps, vals)
}

/// Indices of `v` sorted by decreasing value (stable: ties keep index order).
pub(super) fn descending(v: &[f64]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|&i, &j| v[j].total_cmp(&v[i]));
    idx
}

/// Eigen-decomposition of the symmetric tridiagonal matrix with diagonal `d` and off-diagonal
/// `e` (`e.len() == d.len() - 1`) by the implicit QL method with Wilkinson shifts (tql2 /
/// Numerical Recipes' tqli). Returns the eigenvalues (unsorted) and the eigenvectors as the
/// columns of a row-major `m x m` matrix.
pub(super) fn tridiagonal_eigen(d: &[f64], e: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let n = d.len();
    let mut d = d.to_vec();
    let mut e: Vec<f64> = e.iter().copied().chain(std::iter::once(0.0)).collect();
    e.truncate(n);
    let mut z = vec![0f64; n * n];
    for i in 0..n {
        z[i * n + i] = 1.0;
    }
    for l in 0..n {
        let mut iter = 0;
        loop {
            let mut m = l;
            while m + 1 < n {
                let dd = d[m].abs() + d[m + 1].abs();
                if e[m].abs() <= f64::EPSILON * dd {
                    break;
                }
                m += 1;
            }
            if m == l {
                break;
            }
            iter += 1;
            if iter > 60 {
                // Not converging (never seen for symmetric input); keep what we have.
                break;
            }
            let mut g = (d[l + 1] - d[l]) / (2.0 * e[l]);
            let mut r = g.hypot(1.0);
            g = d[m] - d[l] + e[l] / (g + r.copysign(g));
            let (mut s, mut c, mut p) = (1.0f64, 1.0f64, 0.0f64);
            let mut i = m;
            let mut deflated = false;
            while i > l {
                i -= 1;
                let f = s * e[i];
                let b = c * e[i];
                r = f.hypot(g);
                e[i + 1] = r;
                if r == 0.0 {
                    d[i + 1] -= p;
                    e[m] = 0.0;
                    deflated = true;
                    break;
                }
                s = f / r;
                c = g / r;
                g = d[i + 1] - p;
                r = (d[i] - g) * s + 2.0 * c * b;
                p = s * r;
                d[i + 1] = g + p;
                g = c * r - b;
                for k in 0..n {
                    let zk = &mut z[k * n..(k + 1) * n];
                    let f = zk[i + 1];
                    zk[i + 1] = s * zk[i] + c * f;
                    zk[i] = c * zk[i] - s * f;
                }
            }
            if deflated {
                continue;
            }
            d[l] -= p;
            e[l] = g;
            e[m] = 0.0;
        }
    }
    (d, z)
}
