//! Euclidean (L2) nearest neighbour by blocked matrix products.
//!
//! In the 20–100 dimensions of spectral coordinates a kd-tree barely prunes, so
//! the search is brute force arranged for the cache: `‖x‖² − 2 q·x` for a block
//! of queries against a block of data rows is one small single-precision GEMM
//! (`matrixmultiply::sgemm`), the `CANDIDATES` smallest values per query are kept,
//! and those few are re-ranked with exact double-precision distances. The
//! answer is the exact nearest row unless more than `CANDIDATES` rows lie
//! within single-precision rounding of it (near-ties); ties go to the lowest
//! index. Query blocks run in parallel on the rayon pool; the result does not
//! depend on the number of threads.

use rayon::prelude::*;

use crate::error::{invalid, Result};
use crate::linf::check_points;

/// Queries per parallel task.
const QUERY_BLOCK: usize = 256;
/// Data rows per GEMM block (a QUERY_BLOCK × DATA_BLOCK f32 tile stays in L2).
const DATA_BLOCK: usize = 2048;
/// Approximate candidates re-ranked exactly per query.
const CANDIDATES: usize = 4;

fn to_f32(x: &[f64]) -> Vec<f32> {
    x.iter().map(|&v| v as f32).collect()
}

fn sq_dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// `(index, distance)` of the row of `data` (rows of `d`) among `candidates` nearest
/// to `q`, in double precision, ties to the lowest index: the exact re-ranking of a
/// single-precision search's candidates.
pub(crate) fn closest(
    q: &[f64],
    data: &[f64],
    d: usize,
    candidates: impl IntoIterator<Item = usize>,
) -> (i64, f64) {
    let (mut bi, mut bd) = (usize::MAX, f64::INFINITY);
    for j in candidates {
        let dd = sq_dist(q, &data[j * d..(j + 1) * d]);
        if dd < bd || (dd == bd && j < bi) {
            bd = dd;
            bi = j;
        }
    }
    (bi as i64, bd.sqrt())
}

/// Insert `(value, index)` into the ascending list `best` of at most `CANDIDATES`.
#[inline]
fn push(best: &mut [(f32, u32); CANDIDATES], len: &mut usize, value: f32, index: u32) {
    if *len == CANDIDATES && value >= best[CANDIDATES - 1].0 {
        return;
    }
    let mut i = if *len < CANDIDATES {
        *len += 1;
        *len - 1
    } else {
        CANDIDATES - 1
    };
    // strict `<`: an equal value found later (higher index) stays behind
    while i > 0 && value < best[i - 1].0 {
        best[i] = best[i - 1];
        i -= 1;
    }
    best[i] = (value, index);
}

/// Euclidean nearest row of `data` (m × d, row-major) for every row of `query` (n × d).
///
/// Returns `(index, distance)`, ties to the lowest index. `threads: None` runs
/// in rayon's global pool, `Some(t)` in a pool of `t` threads. On CPUs with
/// AVX-512, or AVX2 with FMA, the fused kernel of `l2_fused` runs (products and
/// running minimum in registers); elsewhere [`l2_nearest_portable`]. All give the
/// exact nearest row up to single-precision near-ties.
pub fn l2_nearest(
    query: &[f64],
    data: &[f64],
    d: usize,
    threads: Option<usize>,
) -> Result<(Vec<i64>, Vec<f64>)> {
    #[cfg(target_arch = "x86_64")]
    if let Some(isa) = crate::l2_fused::detect() {
        if let Some(out) = fused(isa, query, data, d, threads)? {
            return Ok(out);
        }
    }
    l2_nearest_portable(query, data, d, threads)
}

/// [`l2_nearest`] by the fused kernel of `isa`; `None` when there are too many data
/// rows for its 32-bit row ids.
#[cfg(target_arch = "x86_64")]
fn fused(
    isa: crate::l2_fused::Isa,
    query: &[f64],
    data: &[f64],
    d: usize,
    threads: Option<usize>,
) -> Result<Option<(Vec<i64>, Vec<f64>)>> {
    let n = check_points("query", query, d)?;
    let m = check_points("data", data, d)?;
    if m > i32::MAX as usize {
        return Ok(None);
    }
    crate::pool::run_in_pool(threads, || {
        Ok(Some(crate::l2_fused::nearest(isa, query, data, d, n, m)))
    })
}

/// [`l2_nearest`] by blocked single-precision GEMM (`matrixmultiply`) on any CPU.
pub fn l2_nearest_portable(
    query: &[f64],
    data: &[f64],
    d: usize,
    threads: Option<usize>,
) -> Result<(Vec<i64>, Vec<f64>)> {
    let n = check_points("query", query, d)?;
    let m = check_points("data", data, d)?;
    if m > u32::MAX as usize {
        return Err(invalid("data", format!("has {m} rows, more than 2^32 - 1")));
    }
    crate::pool::run_in_pool(threads, || {
        let q32 = to_f32(query);
        let x32 = to_f32(data);
        let norms: Vec<f32> = x32
            .par_chunks(d)
            .map(|r| r.iter().map(|v| v * v).sum())
            .collect();
        Ok(by_query_blocks(n, QUERY_BLOCK, |q0, idx_out, dist_out| {
            let nq = idx_out.len();
            let qb = &q32[q0 * d..(q0 + nq) * d];
            let mut tile = vec![0f32; nq * DATA_BLOCK];
            let mut best = vec![[(f32::INFINITY, 0u32); CANDIDATES]; nq];
            let mut lens = vec![0usize; nq];
            for x0 in (0..m).step_by(DATA_BLOCK) {
                let nx = DATA_BLOCK.min(m - x0);
                // SAFETY: qb is nq × d row-major, the data block nx × d row-major read
                // as its transpose (d × nx: row stride 1, column stride d), tile nq × nx
                // with row stride nx; all in bounds by construction.
                unsafe {
                    matrixmultiply::sgemm(
                        nq,
                        d,
                        nx,
                        -2.0,
                        qb.as_ptr(),
                        d as isize,
                        1,
                        x32[x0 * d..].as_ptr(),
                        1,
                        d as isize,
                        0.0,
                        tile.as_mut_ptr(),
                        nx as isize,
                        1,
                    );
                }
                let nb = &norms[x0..x0 + nx];
                for r in 0..nq {
                    let row = &tile[r * nx..(r + 1) * nx];
                    let (bst, len) = (&mut best[r], &mut lens[r]);
                    for (j, (&g, &s)) in row.iter().zip(nb).enumerate() {
                        let v = g + s;
                        if *len < CANDIDATES || v < bst[CANDIDATES - 1].0 {
                            push(bst, len, v, (x0 + j) as u32);
                        }
                    }
                }
            }
            // exact re-ranking of the candidates in double precision
            for r in 0..nq {
                let qr = &query[(q0 + r) * d..(q0 + r + 1) * d];
                let cands = best[r][..lens[r]].iter().map(|&(_, j)| j as usize);
                (idx_out[r], dist_out[r]) = closest(qr, data, d, cands);
            }
        }))
    })
}

/// `(index, distance)` of `n` queries, filled in parallel blocks of `block`:
/// `fill(q0, index, distance)` writes the block of queries `q0..q0 + index.len()`.
pub(crate) fn by_query_blocks<F>(n: usize, block: usize, fill: F) -> (Vec<i64>, Vec<f64>)
where
    F: Fn(usize, &mut [i64], &mut [f64]) + Sync + Send,
{
    let mut index = vec![0i64; n];
    let mut dist = vec![0f64; n];
    index
        .par_chunks_mut(block)
        .zip(dist.par_chunks_mut(block))
        .enumerate()
        .for_each(|(b, (idx_out, dist_out))| fill(b * block, idx_out, dist_out));
    (index, dist)
}

/// Steps after which a descent stops even if it could still move (a safeguard: every
/// step strictly decreases the distance, so a descent always ends on its own).
const MAX_STEPS: usize = 10_000;

/// Greedy descent on a graph towards the Euclidean nearest row of `data`.
///
/// Every query `i` starts at row `start[i]` and moves to the closest of the rows
/// `nbr[cur]` (a row of `width` ids, conventionally `cur` itself first and padded
/// with it; entries equal to `cur` are not read) while that is strictly closer than
/// where it is; ties go to the earlier id in the row. Each step computes the
/// distances of `cur`'s other neighbours only (the one where it is comes from the
/// step before). Returns the row where each descent stopped: a local
/// minimum of the distance on the graph. Queries run in parallel; the result
/// does not depend on the number of threads.
pub fn l2_descend(
    query: &[f64],
    data: &[f64],
    d: usize,
    nbr: &[i64],
    width: usize,
    start: &[i64],
    threads: Option<usize>,
) -> Result<Vec<i64>> {
    l2_descend_strided(query, data, d, d, nbr, width, start, threads)
}

/// [`l2_descend`] towards the nearest row of the first `d` columns of `data`, whose
/// rows hold `stride ≥ d` values: the leading columns of a spectral embedding without
/// copying them out (ZoomOut's iterations read growing prefixes of one embedding).
#[allow(clippy::too_many_arguments)]
pub fn l2_descend_strided(
    query: &[f64],
    data: &[f64],
    d: usize,
    stride: usize,
    nbr: &[i64],
    width: usize,
    start: &[i64],
    threads: Option<usize>,
) -> Result<Vec<i64>> {
    let n = check_points("query", query, d)?;
    if stride < d {
        return Err(invalid(
            "data",
            format!("must have at least as many columns as `query` ({d}), got {stride}"),
        ));
    }
    let m = check_points("data", data, stride)?;
    if width == 0 || nbr.len() != m * width {
        return Err(invalid(
            "nbr",
            format!("must have one row of at least one id per data row ({m}), got {} ids in rows of {width}", nbr.len()),
        ));
    }
    if let Some(&bad) = nbr.iter().find(|&&j| j < 0 || j as usize >= m) {
        return Err(invalid("nbr", format!("holds id {bad}, outside 0..{m}")));
    }
    if start.len() != n {
        return Err(invalid(
            "start",
            format!("must have one id per query ({n}), got {}", start.len()),
        ));
    }
    if let Some(&bad) = start.iter().find(|&&j| j < 0 || j as usize >= m) {
        return Err(invalid("start", format!("holds id {bad}, outside 0..{m}")));
    }
    // the grouped search's vectorised distances (one fixed order per CPU)
    let kern = crate::l2_grouped::Kernel::detect();
    crate::pool::run_in_pool(threads, || {
        let mut out = start.to_vec();
        out.par_iter_mut().enumerate().for_each(|(i, cur)| {
            let q = &query[i * d..(i + 1) * d];
            let mut at = *cur as usize;
            // the distance where the descent is (carried over from the step that
            // moved it there: the same function, so the same value)
            let mut here = kern.dist(q, &data[at * stride..at * stride + d]);
            for _ in 0..MAX_STEPS {
                let row = &nbr[at * width..(at + 1) * width];
                let (mut best, mut bd) = (at, here);
                for &j in row {
                    let j = j as usize;
                    if j == at {
                        continue; // the row's own entry and its padding
                    }
                    let dd = kern.dist(q, &data[j * stride..j * stride + d]);
                    if dd < bd {
                        bd = dd;
                        best = j;
                    }
                }
                if best == at {
                    break;
                }
                (at, here) = (best, bd);
            }
            *cur = at as i64;
        });
        Ok(out)
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn brute(q: &[f64], x: &[f64], d: usize) -> Vec<(i64, f64)> {
        q.chunks(d)
            .map(|qr| {
                let mut best = (0i64, f64::INFINITY);
                for (j, xr) in x.chunks(d).enumerate() {
                    let dd = sq_dist(qr, xr);
                    if dd < best.1 {
                        best = (j as i64, dd);
                    }
                }
                (best.0, best.1.sqrt())
            })
            .collect()
    }

    /// Row `from` of `x` (rows of `d`) copied over the rows `to`; returns the row.
    fn copy_row(x: &mut [f64], d: usize, from: usize, to: &[usize]) -> Vec<f64> {
        let row = x[from * d..(from + 1) * d].to_vec();
        for &j in to {
            x[j * d..(j + 1) * d].copy_from_slice(&row);
        }
        row
    }

    /// Uniform values in [-1, 1) from a fixed linear congruential sequence.
    pub(crate) fn lcg(seed: u64, len: usize) -> Vec<f64> {
        let mut s = seed;
        (0..len)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn matches_brute_force_at_several_dimensions() {
        for &d in &[1usize, 3, 20, 37, 100] {
            let (n, m) = (150, 1300);
            let q = lcg(d as u64, n * d);
            let x = lcg(1000 + d as u64, m * d);
            let want = brute(&q, &x, d);
            // every kernel this CPU runs, against brute force
            for search in searches() {
                let (idx, dist) = search(&q, &x, d, Some(2)).unwrap();
                for (r, &(bi, bd)) in want.iter().enumerate() {
                    assert_eq!(idx[r], bi, "d={d} row {r}");
                    assert!((dist[r] - bd).abs() <= 1e-12 * bd.max(1.0));
                }
            }
        }
    }

    #[test]
    fn small_and_ragged_sizes_match_brute_force() {
        // fewer data rows than one panel or one GEMM block, queries not a whole tile
        for &(n, m, d) in &[
            (1usize, 1usize, 3usize),
            (7, 5, 2),
            (9, 17, 64),
            (65, 33, 8),
            (3, 4100, 5),
        ] {
            let q = lcg(n as u64 + 31, n * d);
            let x = lcg(m as u64 + 77, m * d);
            let want = brute(&q, &x, d);
            for search in searches() {
                let (idx, _) = search(&q, &x, d, None).unwrap();
                let got: Vec<i64> = want.iter().map(|w| w.0).collect();
                assert_eq!(idx, got, "n={n} m={m} d={d}");
            }
        }
    }

    #[test]
    fn copies_in_one_lane_resolve_to_the_lowest_index() {
        // rows 3, 19, 35 and 51 are equal: one lane of the AVX-512 kernel's panels
        // (16 lanes) and of the AVX2 kernel's (8 lanes)
        let d = 6;
        let mut x = lcg(11, 200 * d);
        let r = copy_row(&mut x, d, 3, &[19, 35, 51]);
        let q: Vec<f64> = r.iter().map(|v| v - 2e-3).collect();
        for search in searches() {
            assert_eq!(search(&q, &x, d, Some(2)).unwrap().0, vec![3]);
        }
    }

    type Search = Box<dyn Fn(&[f64], &[f64], usize, Option<usize>) -> Result<(Vec<i64>, Vec<f64>)>>;

    /// The dispatching search, the portable one and every fused kernel this CPU runs.
    fn searches() -> Vec<Search> {
        let mut out: Vec<Search> = vec![Box::new(l2_nearest), Box::new(l2_nearest_portable)];
        #[cfg(target_arch = "x86_64")]
        for isa in [crate::l2_fused::Isa::Avx512, crate::l2_fused::Isa::Avx2] {
            if crate::l2_fused::supports(isa) {
                out.push(Box::new(move |q: &[f64], x: &[f64], d, t| {
                    Ok(fused(isa, q, x, d, t)?.unwrap())
                }));
            }
        }
        out
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn the_dispatch_takes_the_widest_kernel() {
        use crate::l2_fused::{detect, supports, Isa};
        match detect() {
            Some(Isa::Avx512) => assert!(supports(Isa::Avx512)),
            Some(Isa::Avx2) => assert!(supports(Isa::Avx2) && !supports(Isa::Avx512)),
            None => assert!(!supports(Isa::Avx2) && !supports(Isa::Avx512)),
        }
    }

    /// A path graph 0 - 1 - ... - (m-1), self first in every row.
    fn path(m: usize) -> Vec<i64> {
        let mut nbr = Vec::with_capacity(3 * m);
        for i in 0..m {
            let prev = if i > 0 { i - 1 } else { i };
            let next = if i + 1 < m { i + 1 } else { i };
            nbr.extend([i as i64, prev as i64, next as i64]);
        }
        nbr
    }

    #[test]
    fn descent_stops_at_the_nearest_point_of_a_line() {
        // points on a line, queried from both ends: the descent walks to the closest
        let m = 50;
        let data: Vec<f64> = (0..m).flat_map(|i| [i as f64, 0.0]).collect();
        let query = vec![17.2, 1.0, 3.6, -2.0, 60.0, 0.0];
        let start = vec![0, 49, 3];
        for t in [Some(1), Some(2)] {
            let got = l2_descend(&query, &data, 2, &path(m), 3, &start, t).unwrap();
            assert_eq!(got, vec![17, 4, 49]);
        }
    }

    #[test]
    fn strided_descent_reads_only_the_leading_columns() {
        // the second column pulls every query to row 0, but only the first is compared
        let m = 50;
        let data: Vec<f64> = (0..m).flat_map(|i| [i as f64, 1e3 * i as f64]).collect();
        let query = vec![17.2, 3.6, 60.0];
        let got = l2_descend_strided(&query, &data, 1, 2, &path(m), 3, &[0, 49, 3], None).unwrap();
        assert_eq!(got, vec![17, 4, 49]);
        let e = l2_descend_strided(&query, &data, 3, 2, &path(m), 3, &[0], None).unwrap_err();
        assert_eq!(
            e.to_string(),
            "`data` must have at least as many columns as `query` (3), got 2"
        );
    }

    #[test]
    fn descent_stops_in_a_local_minimum_and_ties_stay() {
        // distances along the path: 0:5 1:4 2:6 3:1 -> from 0 it stops at 1, from 2 at 3
        let data = vec![5.0, 4.0, 6.0, 1.0];
        let query = vec![0.0, 0.0];
        let got = l2_descend(&query, &data, 1, &path(4), 3, &[0, 2], None).unwrap();
        assert_eq!(got, vec![1, 3]);
        // a neighbour exactly as close as the current row does not move it
        let got = l2_descend(&[0.0], &[1.0, -1.0], 1, &path(2), 3, &[0], None).unwrap();
        assert_eq!(got, vec![0]);
    }

    #[test]
    fn descent_ignores_where_and_how_often_a_row_lists_itself() {
        // the rows of path(m) with the vertex itself moved to the end and repeated as
        // padding (width 5): the same descents, and the distances the steps carry over
        // are the ones a full re-evaluation finds
        let m = 40;
        let data: Vec<f64> = (0..m)
            .flat_map(|i| {
                let t = i as f64 * 0.3;
                [t.cos() * 10.0, t.sin() * 10.0, (i % 7) as f64]
            })
            .collect();
        let mut wide = Vec::with_capacity(5 * m);
        for i in 0..m {
            let prev = if i > 0 { i - 1 } else { i };
            let next = if i + 1 < m { i + 1 } else { i };
            wide.extend([prev as i64, i as i64, next as i64, i as i64, i as i64]);
        }
        let query: Vec<f64> = (0..25)
            .flat_map(|r| {
                let t = r as f64 * 0.47;
                [t.cos() * 9.0, t.sin() * 11.0, (r % 5) as f64]
            })
            .collect();
        let start: Vec<i64> = (0..25).map(|r| (r * 13 % m) as i64).collect();
        let got = l2_descend(&query, &data, 3, &wide, 5, &start, Some(2)).unwrap();
        assert_eq!(
            got,
            l2_descend(&query, &data, 3, &path(m), 3, &start, Some(1)).unwrap()
        );
        // every end is a local minimum on the path, reached by strictly closer steps
        for (r, &end) in got.iter().enumerate() {
            let q = &query[3 * r..3 * r + 3];
            let at = |j: usize| sq_dist(q, &data[3 * j..3 * j + 3]);
            let e = end as usize;
            assert!(e == 0 || at(e - 1) >= at(e));
            assert!(e + 1 == m || at(e + 1) >= at(e));
            assert!(at(e) <= at(start[r] as usize));
        }
    }

    #[test]
    fn descent_rejects_bad_ids_and_shapes() {
        let data = vec![0.0, 1.0, 2.0];
        let e = l2_descend(&[0.5], &data, 1, &[0, 1, 7], 1, &[0], None).unwrap_err();
        assert_eq!(e.to_string(), "`nbr` holds id 7, outside 0..3");
        let e = l2_descend(&[0.5], &data, 1, &[0, 1], 1, &[0], None).unwrap_err();
        assert!(e
            .to_string()
            .contains("one row of at least one id per data row (3)"));
        let e = l2_descend(&[0.5], &data, 1, &path(3), 3, &[-1], None).unwrap_err();
        assert_eq!(e.to_string(), "`start` holds id -1, outside 0..3");
        let e = l2_descend(&[0.5], &data, 1, &path(3), 3, &[0, 1], None).unwrap_err();
        assert_eq!(
            e.to_string(),
            "`start` must have one id per query (1), got 2"
        );
    }

    #[test]
    fn ties_go_to_the_lowest_index_and_threads_do_not_matter() {
        let d = 4;
        let mut x = lcg(7, 3000 * d);
        // rows 100, 2000 and 2999 are copies of row 5: exact ties
        let r5 = copy_row(&mut x, d, 5, &[100, 2000, 2999]);
        let q = r5.iter().map(|v| v + 1e-3).collect::<Vec<_>>();
        let q2 = lcg(9, 500 * d);
        for search in searches() {
            let (idx, _) = search(&q, &x, d, Some(1)).unwrap();
            assert_eq!(idx, vec![5]);
            assert_eq!(
                search(&q2, &x, d, Some(1)).unwrap(),
                search(&q2, &x, d, Some(3)).unwrap()
            );
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(l2_nearest(&[1.0, 2.0], &[1.0, 2.0, 3.0], 2, None).is_err());
        assert!(l2_nearest(&[], &[1.0, 2.0], 2, None).is_err());
        assert!(l2_nearest(&[f64::NAN, 0.0], &[1.0, 2.0], 2, None).is_err());
    }
}
