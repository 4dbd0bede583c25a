//! Reduced orientation operators of the orientation-aware functional map.
//!
//! For a descriptor `f` (piecewise linear on a triangle mesh), the operator
//! `g ↦ ⟨n × ∇f, ∇g⟩` reduced to the first `k` eigenvectors `Φ`, with the lumped face
//! mass, is `(1/6) Σ_faces u_f ⊗ y_f` where, on a face with corners `v_0, v_1, v_2`
//! wound along its outward normal, `u_f = Σ_c φ(v_c)` and
//! `y_f = Σ_c (f(v_{c−1}) − f(v_{c+1})) φ(v_c)` (the face area cancels).
//!
//! Faces are taken in fixed blocks; each block's `y` and `u` rows are formed
//! directly from the gathered eigenvector rows and its contribution `Uᵀ Y` is one
//! matrix product. Fixed chunks of blocks run in parallel and their sums are added
//! in chunk order, so the result does not depend on the thread count.

use rayon::prelude::*;

use crate::error::{check_finite, check_ids, invalid, Result};
use crate::pool::run_in_pool;

/// Faces per block (one `Uᵀ Y` product).
const FACES_PER_BLOCK: usize = 512;
/// Blocks per parallel task (its partial sum is one `k × d·k` buffer).
const BLOCKS_PER_TASK: usize = 32;

/// The `d` operators `(d, k, k)` (row-major, `out[j, a, b]`) of the descriptor columns.
///
/// * `faces`: `nf × 3` row-major vertex ids, each face wound along its outward normal.
/// * `phi`: `n × kphi` row-major eigenvectors; the first `k <= kphi` columns are used.
/// * `desc`: `n × d` row-major descriptor values.
#[allow(clippy::too_many_arguments)]
pub fn orientation_operators(
    faces: &[i64],
    phi: &[f64],
    n: usize,
    kphi: usize,
    k: usize,
    desc: &[f64],
    d: usize,
    threads: Option<usize>,
) -> Result<Vec<f64>> {
    if !faces.len().is_multiple_of(3) {
        return Err(invalid(
            "faces",
            format!("must have 3 columns, got {} values", faces.len()),
        ));
    }
    if phi.len() != n * kphi {
        return Err(invalid(
            "phi",
            format!("must be {n} × {kphi}, got {} values", phi.len()),
        ));
    }
    if k == 0 || k > kphi {
        return Err(invalid(
            "k",
            format!("must be in 1..={kphi} (the eigenvectors given), got {k}"),
        ));
    }
    if desc.len() != n * d {
        return Err(invalid(
            "descriptors",
            format!(
                "must have one row of {d} values per vertex ({n}), got {} values",
                desc.len()
            ),
        ));
    }
    let f = check_ids("faces", faces, n, "the shape")?;
    check_finite("phi", phi)?;
    check_finite("descriptors", desc)?;
    let nf = f.len() / 3;
    let dk = d * k;
    if nf == 0 || d == 0 {
        return Ok(vec![0.0; d * k * k]);
    }
    let task_faces = FACES_PER_BLOCK * BLOCKS_PER_TASK;
    let partial: Vec<Vec<f64>> = run_in_pool(threads, || {
        Ok(f.par_chunks(3 * task_faces)
            .map(|chunk| {
                let mut acc = vec![0.0f64; k * dk];
                let mut u = vec![0.0f64; FACES_PER_BLOCK * k];
                let mut y = vec![0.0f64; FACES_PER_BLOCK * dk];
                for blk in chunk.chunks(3 * FACES_PER_BLOCK) {
                    let nb = blk.len() / 3;
                    for (r, v) in blk.chunks_exact(3).enumerate() {
                        let ur = &mut u[r * k..(r + 1) * k];
                        let yr = &mut y[r * dk..(r + 1) * dk];
                        ur.fill(0.0);
                        yr.fill(0.0);
                        for c in 0..3 {
                            let (vc, prev, next) = (v[c], v[(c + 2) % 3], v[(c + 1) % 3]);
                            let p = &phi[vc * kphi..vc * kphi + k];
                            for (a, &pa) in ur.iter_mut().zip(p) {
                                *a += pa;
                            }
                            let (dp, dn) = (
                                &desc[prev * d..(prev + 1) * d],
                                &desc[next * d..(next + 1) * d],
                            );
                            for j in 0..d {
                                let w = dp[j] - dn[j];
                                for (o, &pa) in yr[j * k..(j + 1) * k].iter_mut().zip(p) {
                                    *o += w * pa;
                                }
                            }
                        }
                    }
                    // acc (k × dk) += Uᵀ (k × nb) · Y (nb × dk)
                    // SAFETY: u holds nb × k and y nb × dk contiguous rows, acc is k × dk.
                    unsafe {
                        matrixmultiply::dgemm(
                            k,
                            nb,
                            dk,
                            1.0,
                            u.as_ptr(),
                            1,
                            k as isize,
                            y.as_ptr(),
                            dk as isize,
                            1,
                            1.0,
                            acc.as_mut_ptr(),
                            dk as isize,
                            1,
                        );
                    }
                }
                acc
            })
            .collect())
    })?;
    let mut out = vec![0.0f64; d * k * k];
    for acc in &partial {
        for a in 0..k {
            for j in 0..d {
                let src = &acc[a * dk + j * k..a * dk + (j + 1) * k];
                let dst = &mut out[j * k * k + a * k..j * k * k + (a + 1) * k];
                for (o, &s) in dst.iter_mut().zip(src) {
                    *o += s;
                }
            }
        }
    }
    for o in &mut out {
        *o /= 6.0;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The definition, face by face, in the plainest form.
    fn oracle(
        faces: &[i64],
        phi: &[f64],
        kphi: usize,
        k: usize,
        desc: &[f64],
        d: usize,
    ) -> Vec<f64> {
        let mut out = vec![0.0; d * k * k];
        for v in faces.chunks(3) {
            let v: Vec<usize> = v.iter().map(|&x| x as usize).collect();
            for j in 0..d {
                for a in 0..k {
                    let u: f64 = (0..3).map(|c| phi[v[c] * kphi + a]).sum();
                    for b in 0..k {
                        let y: f64 = (0..3)
                            .map(|c| {
                                (desc[v[(c + 2) % 3] * d + j] - desc[v[(c + 1) % 3] * d + j])
                                    * phi[v[c] * kphi + b]
                            })
                            .sum();
                        out[j * k * k + a * k + b] += u * y / 6.0;
                    }
                }
            }
        }
        out
    }

    fn grid(m: usize) -> (Vec<i64>, usize) {
        let mut f = vec![];
        for i in 0..m - 1 {
            for j in 0..m - 1 {
                let a = (i * m + j) as i64;
                f.extend([
                    a,
                    a + 1,
                    a + m as i64 + 1,
                    a,
                    a + m as i64 + 1,
                    a + m as i64,
                ]);
            }
        }
        (f, m * m)
    }

    #[test]
    fn matches_definition_for_any_thread_count() {
        // 200 × 200 grid: 79,202 faces, more than one parallel task
        let (faces, n) = grid(200);
        let (kphi, k, d) = (7, 5, 3);
        let phi: Vec<f64> = (0..n * kphi)
            .map(|x| ((x * 7919) % 113) as f64 / 113.0 - 0.5)
            .collect();
        let desc: Vec<f64> = (0..n * d)
            .map(|x| ((x * 104729) % 97) as f64 / 97.0)
            .collect();
        let want = oracle(&faces, &phi, kphi, k, &desc, d);
        let one = orientation_operators(&faces, &phi, n, kphi, k, &desc, d, Some(1)).unwrap();
        let three = orientation_operators(&faces, &phi, n, kphi, k, &desc, d, Some(3)).unwrap();
        assert_eq!(one, three);
        let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (a, b) in one.iter().zip(&want) {
            assert!((a - b).abs() <= 1e-12 * scale, "{a} vs {b}");
        }
    }

    #[test]
    fn rejects_bad_input() {
        let (faces, n) = grid(4);
        let phi = vec![0.5; n * 3];
        let desc = vec![1.0; n * 2];
        let mut bad = faces.clone();
        bad[4] = n as i64;
        let e = orientation_operators(&bad, &phi, n, 3, 2, &desc, 2, None).unwrap_err();
        assert!(e.to_string().contains(&format!("vertex id {n}")), "{e}");
        let e = orientation_operators(&faces, &phi, n, 3, 4, &desc, 2, None).unwrap_err();
        assert!(e.to_string().contains("`k` must be in 1..=3"), "{e}");
        let e = orientation_operators(&faces, &phi, n, 3, 2, &desc[1..], 2, None).unwrap_err();
        assert!(
            e.to_string().contains("`descriptors` must have one row"),
            "{e}"
        );
        let mut nan = desc.clone();
        nan[5] = f64::NAN;
        let e = orientation_operators(&faces, &phi, n, 3, 2, &nan, 2, None).unwrap_err();
        assert!(
            e.to_string().contains("`descriptors` must be finite"),
            "{e}"
        );
        // a constant descriptor has no gradient
        let z = orientation_operators(&faces, &phi, n, 3, 2, &desc, 2, None).unwrap();
        assert!(z.iter().all(|v| v.abs() < 1e-15));
    }
}
