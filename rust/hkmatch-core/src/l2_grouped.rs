//! Exact Euclidean nearest rows by a search pruned over groups of data rows.
//!
//! The rows of a spectral embedding lie on a two-dimensional surface in 20–100
//! dimensions, and a query (a source vertex pushed through a functional map) lies
//! close to it. Cut the data into compact groups ([`l2_groups`]: greedy farthest-point
//! centres, each row in the group of its nearest centre) and every group `g` has a
//! centroid `c_g` and a radius `R_g`; no row of `g` is closer to a query `q` than
//! `‖q − c_g‖ − R_g` (triangle inequality). [`l2_nearest_grouped`] scans the group
//! of the nearest centroid first, which bounds the answer, and then only the groups
//! whose lower bound is below it: on SCAPE maps, 50–75 of 5000 rows per query with
//! groups of about 12 rows, where the blocked search of [`crate::l2`] reads all 5000.
//!
//! Distances to the rows are exact double-precision sums in one fixed order; the
//! centroid distances come from a double-precision matrix product, and the bound
//! subtracts that product's worst-case rounding, so no group is skipped that
//! could hold a closer row. The answer is the row a double-precision brute force
//! with the same distance function returns, ties to the lowest index, for any
//! grouping and any number of threads.

use rayon::prelude::*;

use crate::error::{invalid, Result};
#[cfg(target_arch = "x86_64")]
use crate::l2_fused::Isa;
use crate::linf::check_points;

/// Queries per parallel task.
const QUERY_BLOCK: usize = 64;

/// Squared Euclidean distance in a fixed order (eight running sums, then a tail):
/// every path of this module computes the same value for the same pair of rows.
#[inline(always)]
fn sq_dist(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ta, tb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        let x: &[f64; 8] = x.try_into().unwrap();
        let y: &[f64; 8] = y.try_into().unwrap();
        for l in 0..8 {
            let t = x[l] - y[l];
            acc[l] += t * t;
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ta.iter().zip(tb) {
        let t = x - y;
        s += t * t;
    }
    s
}

/// Which distance kernel runs: AVX-512 (FMA, four 8-lane sums), AVX2 with FMA (four
/// 4-lane sums) or the portable sums. Each computes one fixed order, so within a run
/// every path gives the same value for the same pair of rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kernel {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl Kernel {
    /// The widest kernel the CPU runs (the fused search's feature checks).
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        match crate::l2_fused::detect() {
            Some(Isa::Avx512) => return Kernel::Avx512,
            Some(Isa::Avx2) => return Kernel::Avx2,
            None => {}
        }
        Kernel::Portable
    }

    /// Squared Euclidean distance of two rows of equal length.
    #[inline]
    fn dist(self, a: &[f64], b: &[f64]) -> f64 {
        match self {
            Kernel::Portable => sq_dist(a, b),
            // SAFETY: `Avx512` is chosen only when the CPU reports the feature.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => unsafe { sq_dist_avx512(a, b) },
            // SAFETY: `Avx2` is chosen only when the CPU reports AVX2 and FMA.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { sq_dist_avx2(a, b) },
        }
    }

    /// Fold the rows `lo..hi` of `data` into `best = (squared distance, row)`: strictly
    /// closer, or as close with a lower row.
    #[inline]
    fn scan(
        self,
        q: &[f64],
        data: &[f64],
        d: usize,
        lo: usize,
        hi: usize,
        best: &mut (f64, usize),
    ) {
        for j in lo..hi {
            let dd = self.dist(q, &data[j * d..(j + 1) * d]);
            if dd < best.0 || (dd == best.0 && j < best.1) {
                *best = (dd, j);
            }
        }
    }
}

/// [`sq_dist`] with AVX-512: four running 8-lane sums of fused products, the tail
/// masked, then one reduction (a fixed order, so the same value for the same rows).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sq_dist_avx512(a: &[f64], b: &[f64]) -> f64 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let mut acc = [_mm512_setzero_pd(); 4];
    let mut i = 0;
    // SAFETY (all loads): indices below `n`, the masked load reads only lanes < n - i.
    while i + 32 <= n {
        for (k, s) in acc.iter_mut().enumerate() {
            let t = _mm512_sub_pd(
                _mm512_loadu_pd(pa.add(i + 8 * k)),
                _mm512_loadu_pd(pb.add(i + 8 * k)),
            );
            *s = _mm512_fmadd_pd(t, t, *s);
        }
        i += 32;
    }
    let mut k = 0;
    while i + 8 <= n {
        let t = _mm512_sub_pd(_mm512_loadu_pd(pa.add(i)), _mm512_loadu_pd(pb.add(i)));
        acc[k] = _mm512_fmadd_pd(t, t, acc[k]);
        k += 1;
        i += 8;
    }
    if i < n {
        let mask: __mmask8 = ((1u32 << (n - i)) - 1) as u8;
        let t = _mm512_sub_pd(
            _mm512_maskz_loadu_pd(mask, pa.add(i)),
            _mm512_maskz_loadu_pd(mask, pb.add(i)),
        );
        acc[3] = _mm512_fmadd_pd(t, t, acc[3]);
    }
    let s = _mm512_add_pd(_mm512_add_pd(acc[0], acc[1]), _mm512_add_pd(acc[2], acc[3]));
    _mm512_reduce_add_pd(s)
}

/// [`sq_dist`] with AVX2 and FMA: four running 4-lane sums of fused products, then
/// one reduction and the tail of fewer than four columns (a fixed order).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sq_dist_avx2(a: &[f64], b: &[f64]) -> f64 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let mut acc = [_mm256_setzero_pd(); 4];
    let mut i = 0;
    // SAFETY (all loads): indices below `n`.
    while i + 16 <= n {
        for (k, s) in acc.iter_mut().enumerate() {
            let t = _mm256_sub_pd(
                _mm256_loadu_pd(pa.add(i + 4 * k)),
                _mm256_loadu_pd(pb.add(i + 4 * k)),
            );
            *s = _mm256_fmadd_pd(t, t, *s);
        }
        i += 16;
    }
    let mut k = 0;
    while i + 4 <= n {
        let t = _mm256_sub_pd(_mm256_loadu_pd(pa.add(i)), _mm256_loadu_pd(pb.add(i)));
        acc[k] = _mm256_fmadd_pd(t, t, acc[k]);
        k += 1;
        i += 4;
    }
    let s = _mm256_add_pd(_mm256_add_pd(acc[0], acc[1]), _mm256_add_pd(acc[2], acc[3]));
    let hi = _mm256_extractf128_pd::<1>(s);
    let lo = _mm256_castpd256_pd128(s);
    let h = _mm_add_pd(lo, hi);
    let mut out = _mm_cvtsd_f64(h) + _mm_cvtsd_f64(_mm_unpackhi_pd(h, h));
    while i < n {
        let t = *pa.add(i) - *pb.add(i);
        out += t * t;
        i += 1;
    }
    out
}

/// Groups of the rows of `data` (m × d) for [`l2_nearest_grouped`]: the group of
/// every row, `0..g` with `g = min(groups, distinct rows)`.
///
/// Greedy farthest-point centres (Gonzalez): row 0 first, then repeatedly the row
/// farthest from every centre so far (ties to the lowest index); each row is in the
/// group of its nearest centre (ties to the earlier centre). The largest group
/// radius is then within twice the smallest possible for `g` groups. A new centre
/// `c` is compared only with the rows it can take: a row at `r` from its centre
/// `c'` stays unless `‖c − c'‖ < 2r` (triangle inequality), so the cost falls well
/// below `O(m d g)` once the groups are small. Sequential: the same groups on any
/// machine and thread count.
pub fn l2_groups(data: &[f64], d: usize, groups: usize) -> Result<Vec<i64>> {
    let m = check_points("data", data, d)?;
    if groups == 0 {
        return Err(invalid("groups", "must be at least 1, got 0"));
    }
    let (label, _) = farthest_point(data, d, m, groups);
    Ok(label.into_iter().map(|l| l as i64).collect())
}

/// [`l2_groups`]' labels and its centres (row ids, in the order chosen).
fn farthest_point(data: &[f64], d: usize, m: usize, groups: usize) -> (Vec<usize>, Vec<usize>) {
    let kern = Kernel::detect();
    let row = |i: usize| &data[i * d..(i + 1) * d];
    let mut label = vec![0usize; m];
    let mut centres = vec![0usize];
    let mut dmin: Vec<f64> = (0..m).map(|i| kern.dist(row(i), row(0))).collect();
    // generous against the rounding of the squared distances compared below
    let tol = 1.0 + 4.0 * (d as f64 + 8.0) * f64::EPSILON;
    let mut cc = Vec::with_capacity(groups);
    while centres.len() < groups.min(m) {
        let mut far = 0;
        for i in 1..m {
            if dmin[i] > dmin[far] {
                far = i;
            }
        }
        if dmin[far] <= 0.0 {
            break; // every row is a copy of a centre
        }
        let g = centres.len();
        let c = row(far);
        cc.clear();
        cc.extend(centres.iter().map(|&j| kern.dist(c, row(j))));
        for i in 0..m {
            // ‖c − c'‖² ≥ 4 r²: the row is at least r from c, so it stays
            if cc[label[i]] >= 4.0 * dmin[i] * tol {
                continue;
            }
            let dd = kern.dist(row(i), c);
            // strictly closer: a tie stays with the earlier centre
            if dd < dmin[i] {
                dmin[i] = dd;
                label[i] = g;
            }
        }
        centres.push(far);
    }
    (label, centres)
}

/// Validated group boundaries: `starts[0] = 0`, non-decreasing, last `= m`.
fn check_starts(starts: &[i64], m: usize) -> Result<Vec<usize>> {
    if starts.len() < 2 || starts[0] != 0 || *starts.last().unwrap() != m as i64 {
        return Err(invalid(
            "starts",
            format!("must run from 0 to the number of data rows ({m}) in at least two entries"),
        ));
    }
    if starts.windows(2).any(|w| w[1] < w[0]) {
        return Err(invalid("starts", "must be non-decreasing"));
    }
    Ok(starts.iter().map(|&s| s as usize).collect())
}

/// Centroid (g × d) and radius (g) of every group; an empty group has radius −∞.
fn centroids(data: &[f64], d: usize, starts: &[usize], kern: Kernel) -> (Vec<f64>, Vec<f64>) {
    let g = starts.len() - 1;
    let mut cen = vec![0f64; g * d];
    let mut rad = vec![f64::NEG_INFINITY; g];
    cen.par_chunks_mut(d)
        .zip(rad.par_iter_mut())
        .enumerate()
        .for_each(|(k, (c, r))| {
            let (lo, hi) = (starts[k], starts[k + 1]);
            if lo == hi {
                return;
            }
            for j in lo..hi {
                for (cv, &x) in c.iter_mut().zip(&data[j * d..(j + 1) * d]) {
                    *cv += x;
                }
            }
            let inv = 1.0 / (hi - lo) as f64;
            c.iter_mut().for_each(|v| *v *= inv);
            let far = (lo..hi)
                .map(|j| kern.dist(c, &data[j * d..(j + 1) * d]))
                .fold(0f64, f64::max);
            *r = far.sqrt();
        });
    (cen, rad)
}

/// Euclidean nearest row of `data` (m × d, row-major, in groups of consecutive rows
/// `starts[k]..starts[k + 1]`) for every row of `query` (n × d).
///
/// Returns `(index, distance)`: the exact double-precision nearest row, ties to the
/// lowest index, whatever the grouping (the grouping only decides how much is read;
/// compact groups from [`l2_groups`] make it a few per cent of the rows). `threads:
/// None` runs in rayon's global pool, `Some(t)` in a pool of `t` threads; the
/// result does not depend on it.
pub fn l2_nearest_grouped(
    query: &[f64],
    data: &[f64],
    d: usize,
    starts: &[i64],
    threads: Option<usize>,
) -> Result<(Vec<i64>, Vec<f64>)> {
    let n = check_points("query", query, d)?;
    let m = check_points("data", data, d)?;
    let starts = check_starts(starts, m)?;
    let g = starts.len() - 1;
    let kern = Kernel::detect();
    crate::pool::run_in_pool(threads, || {
        let (cen, rad) = centroids(data, d, &starts, kern);
        let cnorm: Vec<f64> = cen
            .chunks(d)
            .map(|c| c.iter().map(|v| v * v).sum())
            .collect();
        // worst-case rounding of ‖q‖² − 2 q·c + ‖c‖² in double precision, relative to
        // ‖q‖² + ‖c‖² (Higham's γ for d + 2 terms, doubled), and of the distances
        let gamma = 2.0 * (d as f64 + 4.0) * f64::EPSILON;
        let tol = 1.0 + 4.0 * (d as f64 + 8.0) * f64::EPSILON;
        Ok(crate::l2::by_query_blocks(
            n,
            QUERY_BLOCK,
            |q0, idx_out, dist_out| {
                let nq = idx_out.len();
                let qb = &query[q0 * d..(q0 + nq) * d];
                let mut tile = vec![0f64; nq * g];
                // SAFETY: qb is nq × d row-major, the centroids g × d row-major read as
                // their transpose (d × g: row stride 1, column stride d), tile nq × g.
                unsafe {
                    matrixmultiply::dgemm(
                        nq,
                        d,
                        g,
                        -2.0,
                        qb.as_ptr(),
                        d as isize,
                        1,
                        cen.as_ptr(),
                        1,
                        d as isize,
                        0.0,
                        tile.as_mut_ptr(),
                        g as isize,
                        1,
                    );
                }
                for r in 0..nq {
                    let q = &qb[r * d..(r + 1) * d];
                    let qn: f64 = q.iter().map(|v| v * v).sum();
                    let row = &mut tile[r * g..(r + 1) * g];
                    // a lower bound of ‖q − c_k‖² in every entry; the nearest centroid's
                    // group is scanned first, which bounds the answer
                    let mut first = (f64::INFINITY, usize::MAX);
                    for (k, t) in row.iter_mut().enumerate() {
                        if rad[k] == f64::NEG_INFINITY {
                            *t = f64::INFINITY;
                            continue;
                        }
                        let approx = *t + qn + cnorm[k];
                        if approx < first.0 {
                            first = (approx, k);
                        }
                        *t = approx - gamma * (qn + cnorm[k]);
                    }
                    let mut best = (f64::INFINITY, usize::MAX);
                    let k0 = first.1;
                    kern.scan(q, data, d, starts[k0], starts[k0 + 1], &mut best);
                    let mut reach = best.0.sqrt();
                    for (k, &lb2) in row.iter().enumerate() {
                        // group k may hold a row as close as the best when
                        // ‖q − c_k‖ − R_k ≤ best, i.e. ‖q − c_k‖² ≤ (best + R_k)²
                        let r2 = (reach + rad[k]) * (reach + rad[k]) * tol;
                        if k == k0 || lb2 > r2 {
                            continue;
                        }
                        let before = best.0;
                        kern.scan(q, data, d, starts[k], starts[k + 1], &mut best);
                        if best.0 < before {
                            reach = best.0.sqrt();
                        }
                    }
                    idx_out[r] = best.1 as i64;
                    dist_out[r] = best.0.sqrt();
                }
            },
        ))
    })
}

/// The exact double-precision brute force that [`l2_nearest_grouped`] equals (the
/// same distance function, ties to the lowest index): the oracle of the tests.
#[cfg(test)]
fn l2_nearest_exact(query: &[f64], data: &[f64], d: usize) -> Result<(Vec<i64>, Vec<f64>)> {
    let n = check_points("query", query, d)?;
    let m = check_points("data", data, d)?;
    let kern = Kernel::detect();
    let mut idx = vec![0i64; n];
    let mut dist = vec![0f64; n];
    for r in 0..n {
        let mut best = (f64::INFINITY, usize::MAX);
        kern.scan(&query[r * d..(r + 1) * d], data, d, 0, m, &mut best);
        idx[r] = best.1 as i64;
        dist[r] = best.0.sqrt();
    }
    Ok((idx, dist))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::l2::tests::lcg;

    /// Rows of `data` reordered by group: (reordered rows, starts, original id of each).
    fn grouped(data: &[f64], d: usize, label: &[i64]) -> (Vec<f64>, Vec<i64>, Vec<usize>) {
        let g = *label.iter().max().unwrap() as usize + 1;
        let mut order: Vec<usize> = (0..label.len()).collect();
        order.sort_by_key(|&i| label[i]);
        let mut starts = vec![0i64; g + 1];
        for &l in label {
            starts[l as usize + 1] += 1;
        }
        for k in 0..g {
            starts[k + 1] += starts[k];
        }
        let rows = order
            .iter()
            .flat_map(|&i| data[i * d..(i + 1) * d].to_vec())
            .collect();
        (rows, starts, order)
    }

    /// Points near a curve in `d` dimensions (a low-dimensional set, like an embedding).
    fn curve(seed: u64, m: usize, d: usize, noise: f64) -> Vec<f64> {
        let e = lcg(seed, m * d);
        (0..m)
            .flat_map(|i| {
                let s = i as f64 / m as f64 * 6.0;
                (0..d)
                    .map(|k| ((k + 1) as f64 * s).sin() / (k + 1) as f64 + noise * e[i * d + k])
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    #[test]
    fn equals_the_brute_force_for_any_grouping() {
        for &(m, d, groups) in &[
            (500usize, 20usize, 40usize),
            (777, 37, 1),
            (300, 3, 300),
            (64, 100, 7),
            (2000, 9, 150),
        ] {
            let data = curve(m as u64, m, d, 0.01);
            let query = curve(5, 200, d, 0.05);
            let want = l2_nearest_exact(&query, &data, d).unwrap();
            for label in [
                l2_groups(&data, d, groups).unwrap(),
                (0..m as i64).map(|i| (i * 7919) % groups as i64).collect(), // scattered groups
            ] {
                let (rows, starts, order) = grouped(&data, d, &label);
                for t in [Some(1), Some(3)] {
                    let (idx, dist) = l2_nearest_grouped(&query, &rows, d, &starts, t).unwrap();
                    for r in 0..idx.len() {
                        assert_eq!(
                            order[idx[r] as usize] as i64, want.0[r],
                            "m={m} d={d} row {r}"
                        );
                        assert_eq!(dist[r], want.1[r]);
                    }
                }
                // a prefix of the columns: the same groups, the balls of those columns
                let dp = d.div_ceil(2);
                let cut = |x: &[f64]| {
                    x.chunks(d)
                        .flat_map(|r| r[..dp].to_vec())
                        .collect::<Vec<_>>()
                };
                let (qp, xp) = (cut(&query), cut(&rows));
                assert_eq!(
                    l2_nearest_grouped(&qp, &xp, dp, &starts, None).unwrap(),
                    l2_nearest_exact(&qp, &xp, dp).unwrap()
                );
            }
        }
    }

    #[test]
    fn groups_are_compact_and_every_row_is_with_its_nearest_centre() {
        let (m, d) = (2000, 10);
        // points along a segment: a compact group is a short run of consecutive rows
        let e = lcg(1, m * d);
        let data: Vec<f64> = (0..m * d)
            .map(|i| (i / d) as f64 / m as f64 + 1e-4 * e[i])
            .collect();
        let label = l2_groups(&data, d, 200).unwrap();
        assert_eq!(*label.iter().max().unwrap(), 199);
        let mut lo = vec![usize::MAX; 200];
        let mut hi = vec![0usize; 200];
        for (i, &l) in label.iter().enumerate() {
            lo[l as usize] = lo[l as usize].min(i);
            hi[l as usize] = hi[l as usize].max(i);
        }
        let widest = (0..200).map(|k| hi[k] - lo[k]).max().unwrap();
        assert!(widest < 25, "{widest}");
        // the pruning skips nothing: every row is with its nearest centre, the
        // earliest of equally near ones
        let (lab, centres) = farthest_point(&data, d, m, 200);
        let kern = Kernel::detect();
        for (i, &l) in lab.iter().enumerate() {
            let di = |c: usize| kern.dist(&data[i * d..(i + 1) * d], &data[c * d..(c + 1) * d]);
            let own = di(centres[l]);
            for (k, &c) in centres.iter().enumerate() {
                assert!(if k < l { di(c) > own } else { di(c) >= own }, "row {i}");
            }
            assert_eq!(label[i], l as i64);
        }
    }

    #[test]
    fn every_kernel_agrees_with_the_portable_sums() {
        let mut kernels = vec![Kernel::Portable];
        #[cfg(target_arch = "x86_64")]
        for (isa, k) in [(Isa::Avx512, Kernel::Avx512), (Isa::Avx2, Kernel::Avx2)] {
            if crate::l2_fused::supports(isa) {
                kernels.push(k);
            }
        }
        assert!(kernels.contains(&Kernel::detect()));
        for d in 1..=70 {
            let a = lcg(d as u64, d);
            let b = lcg(500 + d as u64, d);
            let want: f64 = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum();
            for &k in &kernels {
                let got = k.dist(&a, &b);
                assert!(
                    (got - want).abs() <= 1e-14 * want.max(1e-300),
                    "{k:?} d={d}"
                );
                assert_eq!(got, k.dist(&a, &b));
            }
        }
    }

    #[test]
    fn ties_go_to_the_lowest_row_across_groups() {
        let d = 5;
        let mut data = lcg(3, 100 * d);
        let r = data[10 * d..11 * d].to_vec();
        for j in [40usize, 90] {
            data[j * d..(j + 1) * d].copy_from_slice(&r);
        }
        // rotated by 85 rows, the copies are rows 5, 25 and 55, in three groups
        let mut rows = data.clone();
        rows.rotate_left(85 * d);
        let q: Vec<f64> = r.iter().map(|v| v + 1e-9).collect();
        for starts in [vec![0, 6, 30, 100], vec![0, 20, 50, 100], vec![0, 100]] {
            let (idx, dist) = l2_nearest_grouped(&q, &rows, d, &starts, None).unwrap();
            assert_eq!(idx, vec![5], "{starts:?}");
            assert_eq!((idx, dist), l2_nearest_exact(&q, &rows, d).unwrap());
        }
    }

    #[test]
    fn empty_groups_and_duplicate_rows() {
        let d = 2;
        let data = vec![0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0];
        let label = l2_groups(&data, d, 10).unwrap();
        assert_eq!(label, vec![0, 0, 1, 1]); // two distinct rows: two groups
        let starts = vec![0, 0, 2, 2, 4, 4];
        let (idx, dist) =
            l2_nearest_grouped(&[0.9, 0.9, 0.1, -0.1], &data, d, &starts, None).unwrap();
        assert_eq!(idx, vec![2, 0]);
        assert!((dist[0] - (0.02f64).sqrt()).abs() < 1e-15);
    }

    #[test]
    fn bad_input_is_an_error() {
        let data = vec![0.0, 1.0, 2.0, 3.0];
        let e = l2_nearest_grouped(&[0.5], &data, 1, &[0, 2, 3], None).unwrap_err();
        assert!(
            e.to_string()
                .contains("from 0 to the number of data rows (4)"),
            "{e}"
        );
        let e = l2_nearest_grouped(&[0.5], &data, 1, &[0, 3, 2, 4], None).unwrap_err();
        assert_eq!(e.to_string(), "`starts` must be non-decreasing");
        assert!(l2_nearest_grouped(&[f64::NAN], &data, 1, &[0, 4], None).is_err());
        let e = l2_groups(&data, 1, 0).unwrap_err();
        assert_eq!(e.to_string(), "`groups` must be at least 1, got 0");
    }
}
