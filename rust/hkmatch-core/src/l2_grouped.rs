//! Exact Euclidean nearest rows by a search pruned over groups of data rows.
//!
//! The rows of a spectral embedding lie on a two-dimensional surface in 20–100
//! dimensions, and a query (a source vertex pushed through a functional map) lies
//! close to it. Cut the data into compact groups ([`l2_groups`]: greedy farthest-point
//! centres, each row in the group of its nearest centre) and every group `g` has a
//! centroid `c_g`, and every row `x` of it a distance `ρ_x = ‖x − c_g‖` to it, the
//! largest being the radius `R_g`. [`l2_nearest_grouped`] bounds at two levels, by the
//! triangle inequality: no row of `g` is closer to a query `q` than `‖q − c_g‖ − R_g`,
//! and no row `x` closer than `‖q − c_g‖ − ρ_x`. It scans the group of the nearest
//! centroid first, which bounds the answer, then only the groups whose bound is
//! below the best so far, and in them only the rows whose bound is. On SCAPE maps
//! (5000 rows in 312 groups, 20–100 columns) 3–5 groups pass per query and about
//! half of their rows are read: 28–41 distances, where the blocked search of
//! [`crate::l2`] computes 5000. A level above the groups (super groups of centroids,
//! with their own radius) does not pay there: from 60 columns on the distances
//! concentrate (a super group of 16 groups has a radius close to the typical
//! distance between rows), so two thirds of the super groups pass even against the
//! final best, and nearly every centroid distance is still needed.
//!
//! The centroid distances of a block of queries are one single-precision matrix
//! product (queries and centroids scaled by a power of two, then rounded to `f32`).
//! Every bound subtracts that product's worst-case rounding and adds what the
//! rounding to `f32` moved a query or a centroid (`‖q − q₃₂‖`, `‖c − c₃₂‖`), and
//! widens the radii and the best distance by a relative and an absolute slack that
//! cover the rounding of the double-precision distances, so no row is skipped that
//! could be as close as the best. Distances to the rows are exact double-precision
//! sums in one fixed order, the same function in every path. The answer is the row
//! a double-precision brute force with that distance function returns, ties to the
//! lowest index, for any grouping and any number of threads.

use rayon::prelude::*;

use crate::error::{invalid, Result};
#[cfg(target_arch = "x86_64")]
use crate::l2_fused::Isa;
use crate::linf::check_points;

/// Queries per parallel task (one matrix product of the block against every centroid).
const QUERY_BLOCK: usize = 128;
/// Absolute slack of a distance or radius against subnormal squares, whose rounding
/// is absolute (below 1e-158 after the root for any realistic number of columns).
const TINY: f64 = 1e-150;
/// Largest query entry, after scaling, whose bounds are trusted (below it no
/// single-precision product overflows); a query with a larger one prunes nothing.
const BIG: f64 = (1u64 << 40) as f64;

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
pub(crate) enum Kernel {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx512,
    #[cfg(target_arch = "x86_64")]
    Avx2,
}

impl Kernel {
    /// The widest kernel the CPU runs (the fused search's feature checks).
    pub(crate) fn detect() -> Self {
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
    pub(crate) fn dist(self, a: &[f64], b: &[f64]) -> f64 {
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
    /// closer, or as close with a lower row (the brute force of the tests).
    #[cfg(test)]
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

    /// [`Kernel::scan`] of the rows `lo..hi` of one group, skipping every row `j` whose
    /// bound `b` lets it be no closer than `reach` (updated with `best`); the distances
    /// are inlined into the loop (the same function, so the same values).
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn scan_pruned(
        self,
        q: &[f64],
        data: &[f64],
        d: usize,
        lo: usize,
        hi: usize,
        b: RowBound,
        reach: &mut f64,
        best: &mut (f64, usize),
    ) {
        match self {
            Kernel::Portable => scan_pruned_rows!(sq_dist, q, data, d, lo, hi, b, reach, best),
            // SAFETY: `Avx512` is chosen only when the CPU reports the feature.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx512 => unsafe { scan_pruned_avx512(q, data, d, lo, hi, b, reach, best) },
            // SAFETY: `Avx2` is chosen only when the CPU reports AVX2 and FMA.
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2 => unsafe { scan_pruned_avx2(q, data, d, lo, hi, b, reach, best) },
        }
    }
}

/// What the row bound of one group needs (all but `lb2` shared by the groups).
#[derive(Clone, Copy)]
struct RowBound<'a> {
    /// Lower bound of the group's squared centroid distance, scaled (`‖q₃₂ − c₃₂‖²`).
    lb2: f64,
    /// Per data row, `(ρ + TINY) s + ‖s c − c₃₂‖`: the scaled distance to its centroid,
    /// widened by what the rounding to `f32` moved that centroid.
    rho_up: &'a [f64],
    /// Relative slack of the squared bound.
    tol: f64,
    /// The power-of-two scale `s`.
    scale: f64,
    /// `‖s q − q₃₂‖`, rounded up (+∞ when the query's bounds are not trusted).
    dq: f64,
}

impl RowBound<'_> {
    /// The scaled reach of a best squared distance `dd`: `(√dd + TINY) s + ‖s q − q₃₂‖`.
    #[inline(always)]
    fn reach(&self, dd: f64) -> f64 {
        (dd.sqrt() + TINY) * self.scale + self.dq
    }

    /// Whether a ball of scaled radius `r_up` (rounded up) around the centroid holds
    /// no row as close as `reach`: `‖q − c‖ − r > reach`, squared, with the slack.
    #[inline(always)]
    fn skips(lb2: f64, reach: f64, r_up: f64, tol: f64) -> bool {
        let t = reach + r_up;
        lb2 > t * t * tol
    }
}

/// The loop of [`Kernel::scan_pruned`] with the distance function `$dist`.
macro_rules! scan_pruned_rows {
    ($dist:ident, $q:expr, $data:expr, $d:expr, $lo:expr, $hi:expr, $b:expr, $reach:expr, $best:expr) => {
        for j in $lo..$hi {
            if RowBound::skips($b.lb2, *$reach, $b.rho_up[j], $b.tol) {
                continue;
            }
            let dd = $dist($q, &$data[j * $d..(j + 1) * $d]);
            if dd < $best.0 || (dd == $best.0 && j < $best.1) {
                *$best = (dd, j);
                *$reach = $b.reach(dd);
            }
        }
    };
}
use scan_pruned_rows;

/// [`Kernel::scan_pruned`] with the AVX-512 distances inlined.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn scan_pruned_avx512(
    q: &[f64],
    data: &[f64],
    d: usize,
    lo: usize,
    hi: usize,
    b: RowBound,
    reach: &mut f64,
    best: &mut (f64, usize),
) {
    scan_pruned_rows!(sq_dist_avx512, q, data, d, lo, hi, b, reach, best)
}

/// [`Kernel::scan_pruned`] with the AVX2 distances inlined.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn scan_pruned_avx2(
    q: &[f64],
    data: &[f64],
    d: usize,
    lo: usize,
    hi: usize,
    b: RowBound,
    reach: &mut f64,
    best: &mut (f64, usize),
) {
    scan_pruned_rows!(sq_dist_avx2, q, data, d, lo, hi, b, reach, best)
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

/// Centroid (g × d) and radius (g) of every group (an empty group has radius −∞), and
/// the distance from every row to its group's centroid (m).
fn centroids(
    data: &[f64],
    d: usize,
    starts: &[usize],
    kern: Kernel,
) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let g = starts.len() - 1;
    let m = starts[g];
    let mut cen = vec![0f64; g * d];
    let mut rad = vec![f64::NEG_INFINITY; g];
    let mut rho = vec![0f64; m];
    // the rows' distances in one slice per group
    let mut parts = Vec::with_capacity(g);
    let mut rest = rho.as_mut_slice();
    for k in 0..g {
        let (part, tail) = rest.split_at_mut(starts[k + 1] - starts[k]);
        parts.push(part);
        rest = tail;
    }
    cen.par_chunks_mut(d)
        .zip(rad.par_iter_mut())
        .zip(parts.into_par_iter())
        .enumerate()
        .for_each(|(k, ((c, r), rh))| {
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
            for (j, p) in (lo..hi).zip(rh.iter_mut()) {
                *p = kern.dist(c, &data[j * d..(j + 1) * d]).sqrt();
            }
            *r = rh.iter().copied().fold(0f64, f64::max);
        });
    (cen, rad, rho)
}

/// The power of two `s` that brings the largest `|v|` of `values` into `[0.5, 1)`
/// (within `2^±1000`; 1 for all zeros).
fn pow2_scale(values: &[f64]) -> f64 {
    let top = values.iter().fold(0f64, |a, &v| a.max(v.abs()));
    if top == 0.0 {
        return 1.0;
    }
    let e = (-(top.log2().floor() as i32) - 1).clamp(-1000, 1000);
    f64::from_bits(((1023 + e) as u64) << 52)
}

/// `‖a − b₃₂‖` of a scaled row and its single-precision rounding, rounded up by `e`
/// (relative) and [`TINY`] (absolute).
#[inline]
fn moved(a: &[f64], b: &[f32], e: f64) -> f64 {
    let s: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x - y as f64) * (x - y as f64))
        .sum();
    s.sqrt() * (1.0 + e) + TINY
}

/// Lower bounds of the scaled squared centroid distances of one query, in `row`, from
/// its row `tile` of the product `−2 q₃₂·c₃₂`: `‖q₃₂‖² − 2 q₃₂·c₃₂ + ‖c₃₂‖²` less
/// `gamma (‖q₃₂‖² + ‖c₃₂‖²) + tiny2`, plus `pen` (+∞ for an empty group). Returns the
/// first group of the smallest bound (`usize::MAX` if none is below +∞).
fn bounds(
    tile: &[f32],
    row: &mut [f64],
    cnorm: &[f64],
    pen: &[f64],
    qn: f64,
    gamma: f64,
    tiny2: f64,
) -> usize {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU reports AVX2.
        return unsafe { bounds_avx2(tile, row, cnorm, pen, qn, gamma, tiny2) };
    }
    bounds_portable(tile, row, cnorm, pen, qn, gamma, tiny2)
}

/// One group's bound of [`bounds`]: `(t + s2) − gamma s2 − tiny2 + pen`, `s2 = ‖q₃₂‖² +
/// ‖c₃₂‖²` (the vector code does the same operations in the same order).
#[inline(always)]
fn bound(t: f32, cn: f64, pen: f64, qn: f64, gamma: f64, tiny2: f64) -> f64 {
    let s2 = qn + cn;
    (t as f64 + s2) - gamma * s2 - tiny2 + pen
}

/// [`bounds`] in scalar code (the same operations in the same order).
fn bounds_portable(
    tile: &[f32],
    row: &mut [f64],
    cnorm: &[f64],
    pen: &[f64],
    qn: f64,
    gamma: f64,
    tiny2: f64,
) -> usize {
    for (((b, &t), &cn), &p) in row.iter_mut().zip(tile).zip(cnorm).zip(pen) {
        *b = bound(t, cn, p, qn, gamma, tiny2);
    }
    let (mut k0, mut near) = (usize::MAX, f64::INFINITY);
    for (k, &b) in row.iter().enumerate() {
        if b < near {
            (k0, near) = (k, b);
        }
    }
    k0
}

/// [`bounds`] with AVX2, four groups at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn bounds_avx2(
    tile: &[f32],
    row: &mut [f64],
    cnorm: &[f64],
    pen: &[f64],
    qn: f64,
    gamma: f64,
    tiny2: f64,
) -> usize {
    use std::arch::x86_64::*;
    let g = row.len();
    assert!(tile.len() == g && cnorm.len() == g && pen.len() == g);
    let (vqn, vg, vt) = (
        _mm256_set1_pd(qn),
        _mm256_set1_pd(gamma),
        _mm256_set1_pd(tiny2),
    );
    let mut vmin = _mm256_set1_pd(f64::INFINITY);
    let mut k = 0;
    // SAFETY (all loads and stores): indices below g, the length of every slice.
    while k + 4 <= g {
        let t = _mm256_cvtps_pd(_mm_loadu_ps(tile.as_ptr().add(k)));
        let s2 = _mm256_add_pd(vqn, _mm256_loadu_pd(cnorm.as_ptr().add(k)));
        let a = _mm256_sub_pd(_mm256_add_pd(t, s2), _mm256_mul_pd(vg, s2));
        let b = _mm256_add_pd(_mm256_sub_pd(a, vt), _mm256_loadu_pd(pen.as_ptr().add(k)));
        _mm256_storeu_pd(row.as_mut_ptr().add(k), b);
        // a NaN lane keeps the minimum so far (the second operand)
        vmin = _mm256_min_pd(b, vmin);
        k += 4;
    }
    let mut lanes = [0f64; 4];
    _mm256_storeu_pd(lanes.as_mut_ptr(), vmin);
    let mut near = f64::INFINITY;
    for &v in &lanes {
        if v < near {
            near = v;
        }
    }
    for j in k..g {
        let b = bound(tile[j], cnorm[j], pen[j], qn, gamma, tiny2);
        row[j] = b;
        if b < near {
            near = b;
        }
    }
    if near < f64::INFINITY {
        row.iter().position(|&b| b == near).unwrap()
    } else {
        usize::MAX
    }
}

/// The groups other than `skip` that the group bound does not skip at `reach`
/// (`!RowBound::skips(lb2[k], reach, rad_up[k], tol)`), in ascending order, into `out`.
fn collect(lb2: &[f64], rad_up: &[f64], reach: f64, tol: f64, skip: usize, out: &mut Vec<usize>) {
    out.clear();
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU reports AVX2.
        return unsafe { collect_avx2(lb2, rad_up, reach, tol, skip, out) };
    }
    collect_portable(lb2, rad_up, reach, tol, 0, skip, out)
}

/// [`collect`] in scalar code, from group `from` on.
fn collect_portable(
    lb2: &[f64],
    rad_up: &[f64],
    reach: f64,
    tol: f64,
    from: usize,
    skip: usize,
    out: &mut Vec<usize>,
) {
    for k in from..lb2.len() {
        if !RowBound::skips(lb2[k], reach, rad_up[k], tol) && k != skip {
            out.push(k);
        }
    }
}

/// [`collect`] with AVX2: the same comparison, four groups at a time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn collect_avx2(
    lb2: &[f64],
    rad_up: &[f64],
    reach: f64,
    tol: f64,
    skip: usize,
    out: &mut Vec<usize>,
) {
    use std::arch::x86_64::*;
    let g = lb2.len();
    assert!(rad_up.len() == g);
    let (vr, vtol) = (_mm256_set1_pd(reach), _mm256_set1_pd(tol));
    let mut k = 0;
    // SAFETY (all loads): indices below g, the length of both slices.
    while k + 4 <= g {
        let t = _mm256_add_pd(vr, _mm256_loadu_pd(rad_up.as_ptr().add(k)));
        let thr = _mm256_mul_pd(_mm256_mul_pd(t, t), vtol);
        let lb = _mm256_loadu_pd(lb2.as_ptr().add(k));
        // not greater, or unordered: a NaN bound skips nothing
        let mut mask = _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_NGT_UQ>(lb, thr)) as u32;
        while mask != 0 {
            let j = k + mask.trailing_zeros() as usize;
            mask &= mask - 1;
            if j != skip {
                out.push(j);
            }
        }
        k += 4;
    }
    collect_portable(lb2, rad_up, reach, tol, k, skip, out);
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
    let kern = Kernel::detect();
    crate::pool::run_in_pool(threads, || Ok(search(query, data, d, n, &starts, kern)))
}

/// [`l2_nearest_grouped`] of validated input with the distance kernel `kern`.
///
/// Why no row is skipped that could be as close as the best. Write `u = 2⁻⁵³`, `s`
/// for the scale, `c` for the stored centroid of a row `x`, `ρ = ‖x − c‖` exactly and
/// `ρ̃` as computed; a computed double-precision distance is within `(d + 12) u` of
/// the exact one, relative, and `TINY` covers the absolute error of subnormal squares.
/// By the triangle inequality `s ‖q − x‖ ≥ ‖q₃₂ − c₃₂‖ − ‖s q − q₃₂‖ − ‖s c − c₃₂‖ − s ρ`,
/// and `lb2 ≤ ‖q₃₂ − c₃₂‖²`: a single-precision product errs by at most
/// `γ_d (‖q₃₂‖² + ‖c₃₂‖²)`, a quarter of `gamma`, and `tiny2` covers subnormal
/// products. A row (a group: `R` for `ρ`) is skipped only when
/// `lb2 > (reach + r)² tol`, with `reach = (√best + TINY) s + ‖s q − q₃₂‖` and
/// `r = (ρ̃ + TINY) s + ‖s c − c₃₂‖` (both norms rounded up). The roundings of these
/// sums and products are a few `u`, far below `e = 8 (d + 8) u`, so then
/// `‖q₃₂ − c₃₂‖ > (reach + r)(1 + e/3)` and `‖q − x‖ > (√best + TINY)(1 + e/3)`
/// (as `ρ ≤ (ρ̃ + TINY)(1 + e/3)`): the computed distance of `x` exceeds `best`,
/// strictly, so not even a tie is skipped. Scaling by a power of two is exact;
/// entries below 2⁴⁰ keep every single-precision product finite, and a query with a
/// larger one gets an infinite `‖s q − q₃₂‖`, which skips nothing.
fn search(
    query: &[f64],
    data: &[f64],
    d: usize,
    n: usize,
    starts: &[usize],
    kern: Kernel,
) -> (Vec<i64>, Vec<f64>) {
    let g = starts.len() - 1;
    let (cen, rad, rho) = centroids(data, d, starts, kern);
    // relative slack, generous against the rounding of the double-precision distances
    // (about (d + 12) u for d squares), their roots and the products and sums of the
    // bounds; `tol` widens a squared bound by it
    let e = 4.0 * (d as f64 + 8.0) * f64::EPSILON;
    let tol = 1.0 + e;
    // queries and centroids scaled by a power of two (exact), then rounded to f32
    let scale = pow2_scale(&cen);
    let cs: Vec<f64> = cen.iter().map(|&v| v * scale).collect();
    let c32: Vec<f32> = cs.iter().map(|&v| v as f32).collect();
    let cnorm: Vec<f64> = c32
        .chunks(d)
        .map(|c| c.iter().map(|&v| v as f64 * v as f64).sum())
        .collect();
    let dc: Vec<f64> = cs
        .chunks(d)
        .zip(c32.chunks(d))
        .map(|(a, b)| moved(a, b, e))
        .collect();
    // radii scaled, widened by the absolute slack and by what the rounding moved the
    // centroid; +∞ added to an empty group's bound: never the nearest, never read
    let rad_up: Vec<f64> = (0..g)
        .map(|k| (rad[k].max(0.0) + TINY) * scale + dc[k])
        .collect();
    let mut rho_up = vec![0f64; starts[g]];
    for k in 0..g {
        for j in starts[k]..starts[k + 1] {
            rho_up[j] = (rho[j] + TINY) * scale + dc[k];
        }
    }
    let pen: Vec<f64> = rad
        .iter()
        .map(|&r| {
            if r == f64::NEG_INFINITY {
                f64::INFINITY
            } else {
                0.0
            }
        })
        .collect();
    let first_live = pen.iter().position(|&p| p == 0.0).unwrap();
    // worst-case rounding of ‖q₃₂‖² − 2 q₃₂·c₃₂ + ‖c₃₂‖² relative to ‖q₃₂‖² + ‖c₃₂‖²
    // (Higham's γ for d + 2 single-precision terms, doubled), and an absolute slack
    // against subnormal single-precision products (scaled entries stay below 2^40)
    let gamma = 2.0 * (d as f64 + 4.0) * f32::EPSILON as f64;
    let tiny2 = (d as f64 + 4.0) * 2f64.powi(-140);
    crate::l2::by_query_blocks(n, QUERY_BLOCK, |q0, idx_out, dist_out| {
        let nq = idx_out.len();
        let qb = &query[q0 * d..(q0 + nq) * d];
        let q32: Vec<f32> = qb.iter().map(|&v| (v * scale) as f32).collect();
        let mut tile = vec![0f32; nq * g];
        // SAFETY: q32 is nq × d row-major, the centroids g × d row-major read as their
        // transpose (d × g: row stride 1, column stride d), tile nq × g.
        unsafe {
            matrixmultiply::sgemm(
                nq,
                d,
                g,
                -2.0,
                q32.as_ptr(),
                d as isize,
                1,
                c32.as_ptr(),
                1,
                d as isize,
                0.0,
                tile.as_mut_ptr(),
                g as isize,
                1,
            );
        }
        let mut lb2 = vec![0f64; g];
        let mut cands: Vec<usize> = Vec::new();
        let mut qs = vec![0f64; d];
        for r in 0..nq {
            let q = &qb[r * d..(r + 1) * d];
            let qr = &q32[r * d..(r + 1) * d];
            let qn: f64 = qr.iter().map(|&v| v as f64 * v as f64).sum();
            qs.iter_mut().zip(q).for_each(|(s, &v)| *s = v * scale);
            let trusted = qs.iter().all(|v| v.abs() <= BIG);
            let dq = if trusted {
                moved(&qs, qr, e)
            } else {
                f64::INFINITY
            };
            let b = RowBound {
                lb2: 0.0,
                rho_up: &rho_up,
                tol,
                scale,
                dq,
            };
            let tile_r = &tile[r * g..(r + 1) * g];
            let mut k0 = bounds(tile_r, &mut lb2, &cnorm, &pen, qn, gamma, tiny2);
            if k0 == usize::MAX {
                k0 = first_live;
            }
            // the group of the nearest centroid first: it bounds the answer
            let mut best = (f64::INFINITY, usize::MAX);
            let mut reach = f64::INFINITY;
            let b0 = RowBound { lb2: lb2[k0], ..b };
            kern.scan_pruned(
                q,
                data,
                d,
                starts[k0],
                starts[k0 + 1],
                b0,
                &mut reach,
                &mut best,
            );
            // then every group that may hold a row as close as the best:
            // ‖q − c_k‖ − R_k ≤ best, i.e. ‖q − c_k‖² ≤ (best + R_k)², with the slacks
            collect(&lb2, &rad_up, reach, tol, k0, &mut cands);
            for &k in &cands {
                if RowBound::skips(lb2[k], reach, rad_up[k], tol) {
                    continue;
                }
                let bk = RowBound { lb2: lb2[k], ..b };
                kern.scan_pruned(
                    q,
                    data,
                    d,
                    starts[k],
                    starts[k + 1],
                    bk,
                    &mut reach,
                    &mut best,
                );
            }
            idx_out[r] = best.1 as i64;
            dist_out[r] = best.0.sqrt();
        }
    })
}

/// The exact double-precision brute force that [`l2_nearest_grouped`] equals (the
/// same distance function, ties to the lowest index): the oracle of the tests.
#[cfg(test)]
fn l2_nearest_exact(query: &[f64], data: &[f64], d: usize) -> Result<(Vec<i64>, Vec<f64>)> {
    exact_with(Kernel::detect(), query, data, d)
}

/// [`l2_nearest_exact`] with the distance kernel `kern`.
#[cfg(test)]
fn exact_with(kern: Kernel, query: &[f64], data: &[f64], d: usize) -> Result<(Vec<i64>, Vec<f64>)> {
    let n = check_points("query", query, d)?;
    let m = check_points("data", data, d)?;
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

    /// Every kernel this CPU runs.
    fn kernels() -> Vec<Kernel> {
        let mut kernels = vec![Kernel::Portable];
        #[cfg(target_arch = "x86_64")]
        for (isa, k) in [(Isa::Avx512, Kernel::Avx512), (Isa::Avx2, Kernel::Avx2)] {
            if crate::l2_fused::supports(isa) {
                kernels.push(k);
            }
        }
        kernels
    }

    /// Labels in `0..groups` from pseudo-random numbers: groups scattered over the data.
    fn random_labels(seed: u64, m: usize, groups: usize) -> Vec<i64> {
        lcg(seed, m)
            .iter()
            .map(|&v| (((v + 1.0) / 2.0 * groups as f64) as i64).min(groups as i64 - 1))
            .collect()
    }

    /// The grouped search of `query` among `data` grouped by `label` (rows reordered by
    /// group, as the Python layer does) equals the brute force, for 1, 2 and the
    /// global pool's threads, with every kernel.
    fn assert_exact(query: &[f64], data: &[f64], d: usize, label: &[i64], what: &str) {
        let (rows, starts, order) = grouped(data, d, label);
        for kern in kernels() {
            let want = exact_with(kern, query, &rows, d).unwrap();
            let st = check_starts(&starts, rows.len() / d).unwrap();
            let got = search(query, &rows, d, query.len() / d, &st, kern);
            assert_eq!(got, want, "{what} {kern:?}");
        }
        let want = l2_nearest_exact(query, &rows, d).unwrap();
        for t in [Some(1), Some(2), None] {
            let got = l2_nearest_grouped(query, &rows, d, &starts, t).unwrap();
            assert_eq!(got, want, "{what} threads {t:?}");
        }
        // the same distances in the original row order (the row may differ by a tie)
        let plain = l2_nearest_exact(query, data, d).unwrap();
        assert_eq!(want.1, plain.1, "{what}");
        for r in 0..want.0.len() {
            let i = order[want.0[r] as usize];
            let dd = Kernel::detect().dist(&query[r * d..(r + 1) * d], &data[i * d..(i + 1) * d]);
            assert_eq!(dd.sqrt(), plain.1[r], "{what} row {r}");
        }
    }

    #[test]
    fn equals_the_brute_force_with_many_groups() {
        // hundreds of compact groups, and the same rows in scattered groups of huge radius
        for &(m, d, groups) in &[
            (6000usize, 40usize, 400usize),
            (3000, 13, 250),
            (2500, 100, 160),
        ] {
            let data = curve(m as u64 + 1, m, d, 0.01);
            let query = curve(9, 300, d, 0.03);
            let compact = l2_groups(&data, d, groups).unwrap();
            assert_exact(&query, &data, d, &compact, "compact");
            assert_exact(&query, &data, d, &random_labels(4, m, groups), "random");
            // every group two rows from opposite ends of the curve
            let pairs: Vec<i64> = (0..m)
                .map(|i| (i.min(m - 1 - i) % (m / 2)) as i64)
                .collect();
            assert_exact(&query, &data, d, &pairs, "pairs");
        }
    }

    #[test]
    fn a_single_group_singletons_and_empty_groups() {
        let (m, d) = (400, 21);
        let data = curve(2, m, d, 0.02);
        let query = curve(3, 150, d, 0.05);
        assert_exact(&query, &data, d, &vec![0; m], "one group");
        assert_exact(
            &query,
            &data,
            d,
            &(0..m as i64).collect::<Vec<_>>(),
            "singletons",
        );
        // labels that skip most values: empty groups before, between and after
        let sparse: Vec<i64> = l2_groups(&data, d, 30)
            .unwrap()
            .iter()
            .map(|&l| 3 + 7 * l)
            .collect();
        let (rows, mut starts, _) = grouped(&data, d, &sparse);
        starts.extend([m as i64; 5]);
        let want = l2_nearest_exact(&query, &rows, d).unwrap();
        for t in [Some(1), Some(2)] {
            assert_eq!(
                l2_nearest_grouped(&query, &rows, d, &starts, t).unwrap(),
                want
            );
        }
        // one row only, in the last of many groups
        let one = &data[..d];
        let starts = [0i64, 0, 0, 0, 1];
        let (idx, dist) = l2_nearest_grouped(&query, one, d, &starts, None).unwrap();
        assert!(idx.iter().all(|&i| i == 0));
        assert_eq!((idx, dist), l2_nearest_exact(&query, one, d).unwrap());
    }

    #[test]
    fn ties_go_to_the_lowest_row_across_many_groups() {
        let d = 11;
        let base = curve(8, 600, d, 0.01);
        // every 50th row copied into 11 places; rows ±x about the origin (equal
        // distances from a query at the origin, exactly)
        let mut data = base.clone();
        for j in (0..600).step_by(50) {
            for c in 1..12 {
                let to = (j + 37 * c) % 600;
                let row = base[j * d..(j + 1) * d].to_vec();
                data[to * d..(to + 1) * d].copy_from_slice(&row);
            }
        }
        let x: Vec<f64> = lcg(5, d).iter().map(|v| v * 1e-3).collect();
        for (j, sign) in [(599usize, 1.0), (3, -1.0), (300, 1.0)] {
            for (k, v) in x.iter().enumerate() {
                data[j * d + k] = sign * v;
            }
        }
        let mut query: Vec<f64> = base[..60 * d].to_vec(); // on copied rows, among others
        query.extend(vec![0.0; d]);
        for label in [
            l2_groups(&data, d, 40).unwrap(),
            random_labels(6, 600, 40),
            (0..600).map(|i| ((599 - i) / 15) as i64).collect(), // reversed groups
            (0..600).collect(), // singletons: the group bound is the distance itself
        ] {
            assert_exact(&query, &data, d, &label, "ties");
            let (rows, starts, order) = grouped(&data, d, &label);
            let (idx, dist) = l2_nearest_grouped(&query, &rows, d, &starts, None).unwrap();
            // the query at the origin: rows 3, 300 and 599 tie, the lowest in `rows` wins
            let tied: Vec<usize> = (0..600)
                .filter(|&i| [3, 300, 599].contains(&order[i]))
                .collect();
            assert_eq!(idx[60] as usize, tied[0]);
            assert_eq!(dist[60], x.iter().map(|v| v * v).sum::<f64>().sqrt());
        }
    }

    #[test]
    fn any_number_of_columns() {
        for d in [1usize, 2, 3, 4, 5, 7, 9, 13, 17, 31, 33, 63, 65, 101] {
            let m = 700;
            let data = curve(d as u64, m, d, 0.02);
            let query = curve(77, 120, d, 0.05);
            assert_exact(
                &query,
                &data,
                d,
                &l2_groups(&data, d, 45).unwrap(),
                &format!("d={d}"),
            );
            assert_exact(
                &query,
                &data,
                d,
                &random_labels(d as u64, m, 45),
                &format!("d={d} random"),
            );
        }
    }

    #[test]
    fn tiny_huge_and_distant_values() {
        let (m, d) = (500, 12);
        let data = curve(12, m, d, 0.01);
        let query = curve(13, 80, d, 0.05);
        let label = l2_groups(&data, d, 30).unwrap();
        // scaled so that the squares are subnormal, or near the top of the range, or
        // overflow (every distance +∞: the lowest row); the queries near, or 1e20 away
        for scale in [1e-160, 1e-200, 1e-310, 1e150, 1e160, 1e200, 1.0] {
            let x: Vec<f64> = data.iter().map(|v| v * scale).collect();
            let q: Vec<f64> = query.iter().map(|v| v * scale).collect();
            assert_exact(&q, &x, d, &label, &format!("scale {scale:e}"));
            let far: Vec<f64> = q.iter().map(|v| v * 1e20 + scale).collect();
            assert_exact(&far, &x, d, &label, &format!("far, scale {scale:e}"));
        }
        // one huge entry among ordinary ones, in the data and in a query
        let mut x = data.clone();
        x[17 * d + 3] = 1e300;
        let mut q = query.clone();
        q[5 * d + 1] = -1e300;
        assert_exact(&q, &x, d, &label, "one huge entry");
    }

    #[test]
    fn the_vector_bounds_equal_the_scalar_ones() {
        for g in [1usize, 3, 4, 5, 8, 13, 64, 101] {
            let t: Vec<f32> = lcg(g as u64, g).iter().map(|&v| v as f32 * -3.0).collect();
            let cn: Vec<f64> = lcg(g as u64 + 9, g).iter().map(|v| 2.0 + v).collect();
            let pen: Vec<f64> = (0..g)
                .map(|k| if k % 3 == 1 { f64::INFINITY } else { 0.0 })
                .collect();
            let (mut a, mut b) = (vec![0f64; g], vec![0f64; g]);
            let ka = bounds(&t, &mut a, &cn, &pen, 1.5, 1e-5, 1e-30);
            let kb = bounds_portable(&t, &mut b, &cn, &pen, 1.5, 1e-5, 1e-30);
            assert_eq!((ka, &a), (kb, &b), "g={g}");
            a[g - 1] = f64::NAN; // a NaN bound skips nothing
            let rad: Vec<f64> = lcg(g as u64 + 5, g).iter().map(|v| v.abs()).collect();
            for reach in [0.0, 0.3, 1.0, f64::INFINITY] {
                let (mut ca, mut cb) = (Vec::new(), Vec::new());
                collect(&a, &rad, reach, 1.0 + 1e-12, 2, &mut ca);
                collect_portable(&a, &rad, reach, 1.0 + 1e-12, 0, 2, &mut cb);
                assert_eq!(ca, cb, "g={g} reach={reach}");
                if g - 1 != 2 {
                    assert!(ca.contains(&(g - 1)));
                }
            }
        }
        // every bound +∞ or NaN: no nearest group
        let mut row = vec![0f64; 6];
        let pen = vec![f64::INFINITY; 6];
        assert_eq!(
            bounds(&[0f32; 6], &mut row, &[0.0; 6], &pen, 0.0, 0.0, 0.0),
            usize::MAX
        );
    }

    #[test]
    fn the_pruned_scan_computes_the_same_distances() {
        let d = 37;
        let data = lcg(40, 90 * d);
        let q = lcg(41, d);
        for kern in kernels() {
            let mut want = (f64::INFINITY, usize::MAX);
            kern.scan(&q, &data, d, 10, 80, &mut want);
            // a bound that skips nothing
            let rho = vec![0f64; 90];
            let b = RowBound {
                lb2: f64::NEG_INFINITY,
                rho_up: &rho,
                tol: 1.0,
                scale: 1.0,
                dq: 0.0,
            };
            let (mut best, mut reach) = ((f64::INFINITY, usize::MAX), f64::INFINITY);
            kern.scan_pruned(&q, &data, d, 10, 80, b, &mut reach, &mut best);
            assert_eq!(best, want, "{kern:?}");
            assert_eq!(best.0, kern.dist(&q, &data[best.1 * d..(best.1 + 1) * d]));
            assert_eq!(reach, best.0.sqrt() + TINY);
        }
    }
}
