//! The Euclidean nearest-row search with SIMD: distances and the running minimum
//! fused in one kernel, on AVX-512 (16 lanes) or AVX2 with FMA (8 lanes).
//!
//! The portable search in [`crate::l2`] writes a tile of `‖x‖² − 2 q·x` values with a
//! GEMM and then scans it; at the 20–100 columns of spectral coordinates the tile's
//! write and read cost as much as the products. Here twelve queries (`TILE`) are held
//! against `L` data rows (one register of `L` lanes per query) while the products
//! accumulate, and the values go straight into a per-lane record of the two smallest.
//! Data rows are stored in panels of `L`, column-major inside the panel, so every step
//! loads one register of data and broadcasts one query value per query.
//!
//! After the scan each query holds `2 L` single-precision candidates (the two smallest
//! of every lane `j mod L`). Those within single-precision rounding of the smallest
//! are re-ranked with exact double-precision distances, ties to the lowest index.
//! The answer is the exact nearest row unless three rows of one lane lie within
//! rounding of it (near-ties). Queries run in parallel blocks; the result does not
//! depend on the number of threads.

use std::arch::x86_64::*;

use rayon::prelude::*;

/// Queries of one register tile.
const TILE: usize = 12;
/// Queries per parallel task.
const QUERY_BLOCK: usize = 8 * TILE;
/// Bytes of data panels scanned per pass over a query block (kept in L2).
const CHUNK_BYTES: usize = 256 * 1024;

/// The instruction set of the kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Isa {
    /// AVX-512F: 16 lanes.
    Avx512,
    /// AVX2 and FMA: 8 lanes.
    Avx2,
}

/// The best kernel this CPU runs (checked by `is_x86_feature_detected`), if any.
pub(crate) fn detect() -> Option<Isa> {
    [Isa::Avx512, Isa::Avx2]
        .into_iter()
        .find(|&isa| supports(isa))
}

/// Whether this CPU runs `isa`.
pub(crate) fn supports(isa: Isa) -> bool {
    match isa {
        Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
        Isa::Avx2 => {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        }
    }
}

/// Data rows in panels of `L`: panel `p` holds `d × L` values,
/// `[k * L + lane] = x[p * L + lane][k]`; padding rows are zero with an
/// infinite norm, so they are never the smallest.
struct Panels<const L: usize> {
    values: Vec<f32>,
    norms: Vec<f32>,
    count: usize,
}

impl<const L: usize> Panels<L> {
    fn new(data: &[f64], d: usize, m: usize) -> Self {
        let count = m.div_ceil(L);
        let mut values = vec![0f32; count * L * d];
        let mut norms = vec![f32::INFINITY; count * L];
        values
            .par_chunks_mut(L * d)
            .zip(norms.par_chunks_mut(L))
            .enumerate()
            .for_each(|(p, (panel, nrm))| {
                for lane in 0..L.min(m - p * L) {
                    let row = &data[(p * L + lane) * d..(p * L + lane + 1) * d];
                    let mut s = 0f32;
                    for (k, &v) in row.iter().enumerate() {
                        let v = v as f32;
                        panel[k * L + lane] = v;
                        s += v * v;
                    }
                    nrm[lane] = s;
                }
            });
        Panels {
            values,
            norms,
            count,
        }
    }
}

/// The two smallest values of every lane and their rows, for the queries of one tile.
struct Best<const L: usize> {
    v1: [[f32; L]; TILE],
    v2: [[f32; L]; TILE],
    i1: [[i32; L]; TILE],
    i2: [[i32; L]; TILE],
}

impl<const L: usize> Best<L> {
    fn new() -> Self {
        Best {
            v1: [[f32::INFINITY; L]; TILE],
            v2: [[f32::INFINITY; L]; TILE],
            i1: [[0; L]; TILE],
            i2: [[0; L]; TILE],
        }
    }
}

/// A kernel: scan panels `p0..p1` for one tile of queries (`q`: `TILE × d`, row-major).
type Scan<const L: usize> = unsafe fn(&[f32], usize, &Panels<L>, usize, usize, &mut Best<L>);

/// [`Scan`] with AVX-512.
///
/// # Safety
/// The CPU must support AVX-512F; `q` holds `TILE * d` values and `panels` the
/// panels `p0..p1`.
#[target_feature(enable = "avx512f")]
unsafe fn scan_avx512(
    q: &[f32],
    d: usize,
    panels: &Panels<16>,
    p0: usize,
    p1: usize,
    best: &mut Best<16>,
) {
    let iota = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    let minus_two = _mm512_set1_ps(-2.0);
    let qp = q.as_ptr();
    for p in p0..p1 {
        let xp = panels.values.as_ptr().add(p * 16 * d);
        let mut acc = [_mm512_setzero_ps(); TILE];
        for k in 0..d {
            let xv = _mm512_loadu_ps(xp.add(k * 16));
            for (r, a) in acc.iter_mut().enumerate() {
                *a = _mm512_fmadd_ps(_mm512_set1_ps(*qp.add(r * d + k)), xv, *a);
            }
        }
        let nv = _mm512_loadu_ps(panels.norms.as_ptr().add(p * 16));
        let idx = _mm512_add_epi32(_mm512_set1_epi32((p * 16) as i32), iota);
        for (r, a) in acc.iter().enumerate() {
            let v = _mm512_fmadd_ps(*a, minus_two, nv);
            let b1 = _mm512_loadu_ps(best.v1[r].as_ptr());
            let b2 = _mm512_loadu_ps(best.v2[r].as_ptr());
            // strictly smaller only: an equal value found later (higher row) stays behind
            let lt1 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, b1);
            let lt2 = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(v, b2);
            if lt2 == 0 {
                continue;
            }
            let j1 = _mm512_loadu_si512(best.i1[r].as_ptr().cast());
            let j2 = _mm512_loadu_si512(best.i2[r].as_ptr().cast());
            // second: the old first where v beats the first, else v where it beats the second
            let n2 = _mm512_mask_blend_ps(lt1, _mm512_mask_blend_ps(lt2, b2, v), b1);
            let m2 = _mm512_mask_blend_epi32(lt1, _mm512_mask_blend_epi32(lt2, j2, idx), j1);
            _mm512_storeu_ps(best.v2[r].as_mut_ptr(), n2);
            _mm512_storeu_si512(best.i2[r].as_mut_ptr().cast(), m2);
            _mm512_storeu_ps(best.v1[r].as_mut_ptr(), _mm512_mask_blend_ps(lt1, b1, v));
            _mm512_storeu_si512(
                best.i1[r].as_mut_ptr().cast(),
                _mm512_mask_blend_epi32(lt1, j1, idx),
            );
        }
    }
}

/// [`Scan`] with AVX2 and FMA: the same steps on 8 lanes, the masks as vectors.
///
/// # Safety
/// The CPU must support AVX2 and FMA; `q` holds `TILE * d` values and `panels` the
/// panels `p0..p1`.
#[target_feature(enable = "avx2,fma")]
unsafe fn scan_avx2(
    q: &[f32],
    d: usize,
    panels: &Panels<8>,
    p0: usize,
    p1: usize,
    best: &mut Best<8>,
) {
    let iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let minus_two = _mm256_set1_ps(-2.0);
    let qp = q.as_ptr();
    for p in p0..p1 {
        let xp = panels.values.as_ptr().add(p * 8 * d);
        let mut acc = [_mm256_setzero_ps(); TILE];
        for k in 0..d {
            let xv = _mm256_loadu_ps(xp.add(k * 8));
            for (r, a) in acc.iter_mut().enumerate() {
                *a = _mm256_fmadd_ps(_mm256_set1_ps(*qp.add(r * d + k)), xv, *a);
            }
        }
        let nv = _mm256_loadu_ps(panels.norms.as_ptr().add(p * 8));
        let idx = _mm256_add_epi32(_mm256_set1_epi32((p * 8) as i32), iota);
        for (r, a) in acc.iter().enumerate() {
            let v = _mm256_fmadd_ps(*a, minus_two, nv);
            let b1 = _mm256_loadu_ps(best.v1[r].as_ptr());
            let b2 = _mm256_loadu_ps(best.v2[r].as_ptr());
            // strictly smaller only: an equal value found later (higher row) stays behind
            let lt1 = _mm256_cmp_ps::<_CMP_LT_OQ>(v, b1);
            let lt2 = _mm256_cmp_ps::<_CMP_LT_OQ>(v, b2);
            if _mm256_movemask_ps(lt2) == 0 {
                continue;
            }
            let (k1, k2) = (_mm256_castps_si256(lt1), _mm256_castps_si256(lt2));
            let j1 = _mm256_loadu_si256(best.i1[r].as_ptr().cast());
            let j2 = _mm256_loadu_si256(best.i2[r].as_ptr().cast());
            // second: the old first where v beats the first, else v where it beats the second
            let n2 = _mm256_blendv_ps(_mm256_blendv_ps(b2, v, lt2), b1, lt1);
            let m2 = _mm256_blendv_epi8(_mm256_blendv_epi8(j2, idx, k2), j1, k1);
            _mm256_storeu_ps(best.v2[r].as_mut_ptr(), n2);
            _mm256_storeu_si256(best.i2[r].as_mut_ptr().cast(), m2);
            _mm256_storeu_ps(best.v1[r].as_mut_ptr(), _mm256_blendv_ps(b1, v, lt1));
            _mm256_storeu_si256(
                best.i1[r].as_mut_ptr().cast(),
                _mm256_blendv_epi8(j1, idx, k1),
            );
        }
    }
}

/// The exact nearest row among the candidates of query `r` of a tile: those within
/// `tol` of the smallest single-precision value.
fn rerank<const L: usize>(
    query: &[f64],
    data: &[f64],
    d: usize,
    best: &Best<L>,
    r: usize,
    tol: f32,
) -> (i64, f64) {
    let lo = best.v1[r].iter().fold(f32::INFINITY, |a, &b| a.min(b));
    let cands = best.v1[r]
        .iter()
        .zip(&best.i1[r])
        .chain(best.v2[r].iter().zip(&best.i2[r]))
        .filter(|&(&v, _)| v.is_finite() && v <= lo + tol)
        .map(|(_, &j)| j as usize);
    crate::l2::closest(query, data, d, cands)
}

/// `(index, distance)` of the nearest row of `data` (m × d) for every row of `query`.
///
/// The caller checks the shapes (n, m ≥ 1, m < 2^31) and that the CPU runs `isa`
/// ([`supports`]), and runs this inside the thread pool it wants.
pub(crate) fn nearest(
    isa: Isa,
    query: &[f64],
    data: &[f64],
    d: usize,
    n: usize,
    m: usize,
) -> (Vec<i64>, Vec<f64>) {
    match isa {
        Isa::Avx512 => run::<16>(scan_avx512, query, data, d, n, m),
        Isa::Avx2 => run::<8>(scan_avx2, query, data, d, n, m),
    }
}

fn run<const L: usize>(
    scan: Scan<L>,
    query: &[f64],
    data: &[f64],
    d: usize,
    n: usize,
    m: usize,
) -> (Vec<i64>, Vec<f64>) {
    let panels = Panels::<L>::new(data, d, m);
    let max_norm = panels.norms[..m]
        .iter()
        .fold(0f32, |a, &b| if b.is_finite() { a.max(b) } else { a });
    // rounding of the f32 values ‖x‖² − 2 q·x: the conversions and a d-term dot
    // product, each within d·2⁻²⁴ of (‖q‖² + ‖x‖²); eight times that as the margin
    let rel = 8.0 * (d as f32 + 2.0) * f32::EPSILON / 2.0;
    let chunk = (CHUNK_BYTES / (4 * L * d)).max(1);
    crate::l2::by_query_blocks(n, QUERY_BLOCK, |q0, idx_out, dist_out| {
        let nq = idx_out.len();
        let tiles = nq.div_ceil(TILE);
        // the block's queries in f32, padded to whole tiles with zero rows
        let mut q32 = vec![0f32; tiles * TILE * d];
        for (i, v) in query[q0 * d..(q0 + nq) * d].iter().enumerate() {
            q32[i] = *v as f32;
        }
        let mut best: Vec<Best<L>> = (0..tiles).map(|_| Best::new()).collect();
        for p0 in (0..panels.count).step_by(chunk) {
            let p1 = (p0 + chunk).min(panels.count);
            for (t, bt) in best.iter_mut().enumerate() {
                // SAFETY: the caller checked that the CPU runs the kernel; the tile
                // holds TILE * d values and p1 <= panels.count.
                unsafe {
                    scan(
                        &q32[t * TILE * d..(t + 1) * TILE * d],
                        d,
                        &panels,
                        p0,
                        p1,
                        bt,
                    )
                };
            }
        }
        for i in 0..nq {
            let (t, r) = (i / TILE, i % TILE);
            let qr = &query[(q0 + i) * d..(q0 + i + 1) * d];
            let qn: f32 = q32[i * d..(i + 1) * d].iter().map(|v| v * v).sum();
            let tol = rel * (qn + max_norm);
            let (bi, bd) = rerank(qr, data, d, &best[t], r, tol);
            idx_out[i] = bi;
            dist_out[i] = bd;
        }
    })
}
