//! Heat-kernel maps `Φ_p(x)_j = t_j Σ_i e^{-t_j λ_i} φ_i(p) φ_i(x)` as a GEMM,
//! the landmark energies and the dense-map propagation built on them.

use std::collections::BTreeMap;
use std::sync::Mutex;

use rayon::prelude::*;

use crate::error::{check_finite, check_ids, invalid, Result};
use crate::linf::LinfTree;

/// Output rows per GEMM task. Fixed (not derived from the thread count) so the
/// result is bitwise independent of the number of threads.
const ROWS: usize = 512;

/// A borrowed spectrum: `n × k` row-major eigenvectors and `k` eigenvalues.
#[derive(Clone, Copy, Debug)]
pub struct Spectrum<'a> {
    /// `n × k` row-major, `evecs[x * k + i] = φ_i(x)`.
    pub evecs: &'a [f64],
    /// `k` eigenvalues.
    pub evals: &'a [f64],
    /// Number of vertices.
    pub n: usize,
    /// Number of eigenpairs (row stride of `evecs`).
    pub k: usize,
}

impl<'a> Spectrum<'a> {
    /// Validate and wrap `evecs` (`n × k`, row-major) and `evals` (`k`).
    pub fn new(
        evecs: &'a [f64],
        n: usize,
        k: usize,
        evals: &'a [f64],
        names: (&'static str, &'static str),
    ) -> Result<Self> {
        if n == 0 || k == 0 {
            return Err(invalid(
                names.0,
                format!("must have shape (n, k) with n, k >= 1, got ({n}, {k})"),
            ));
        }
        if evecs.len() != n * k {
            return Err(invalid(
                names.0,
                format!("has {} values, expected n * k = {}", evecs.len(), n * k),
            ));
        }
        if evals.len() != k {
            return Err(invalid(
                names.1,
                format!(
                    "must have one value per column of `{}` (k = {k}), got {}",
                    names.0,
                    evals.len()
                ),
            ));
        }
        check_finite(names.0, evecs)?;
        check_finite(names.1, evals)?;
        Ok(Spectrum { evecs, evals, n, k })
    }
}

/// Validate `times`: non-empty, finite, positive.
pub fn check_times(times: &[f64]) -> Result<()> {
    if times.is_empty() {
        return Err(invalid("times", "is empty"));
    }
    check_finite("times", times)?;
    if let Some(j) = times.iter().position(|&t| t <= 0.0) {
        return Err(invalid(
            "times",
            format!("must be positive, but times[{j}] = {}", times[j]),
        ));
    }
    Ok(())
}

/// Number of columns of the embedding.
fn width(n_landmarks: usize, n_times: usize, hks: bool) -> usize {
    n_landmarks * n_times + if hks { n_times } else { 0 }
}

/// The heat-kernel embedding with the first `kk` eigenpairs of `s`, landmarks
/// `landmarks` (validated vertex ids), rows `rows` (all vertices when `None`).
/// Row-major, `width(L, T, hks)` columns. Runs in the current rayon pool.
fn embed(
    s: &Spectrum<'_>,
    kk: usize,
    times: &[f64],
    landmarks: &[usize],
    hks: bool,
    rows: Option<&[usize]>,
) -> Result<Vec<f64>> {
    let nt = times.len();
    let lt = landmarks.len() * nt;
    let w = width(landmarks.len(), nt, hks);
    // decay[i * T + j] = t_j exp(-t_j λ_i)
    let decay: Vec<f64> = (0..kk)
        .flat_map(|i| times.iter().map(move |&t| t * (-t * s.evals[i]).exp()))
        .collect();
    if let Some(p) = decay.iter().position(|v| !v.is_finite()) {
        return Err(invalid(
            "evals",
            format!(
                "give a non-finite heat kernel coefficient t exp(-t λ) for λ = {} and t = {}",
                s.evals[p / nt],
                times[p % nt]
            ),
        ));
    }
    // coef[i, l*T + j] = decay[i, j] φ_i(p_l)
    let mut coef = vec![0.0f64; kk * lt];
    for i in 0..kk {
        for (l, &p) in landmarks.iter().enumerate() {
            let phi = s.evecs[p * s.k + i];
            for j in 0..nt {
                coef[i * lt + l * nt + j] = decay[i * nt + j] * phi;
            }
        }
    }
    let nrows = rows.map_or(s.n, |r| r.len());
    let mut out = vec![0.0f64; nrows * w];
    out.par_chunks_mut(ROWS * w).enumerate().for_each(|(c, o)| {
        let r0 = c * ROWS;
        let nr = o.len() / w;
        // A: the nr × kk block of eigenvector rows (gathered when `rows` is given).
        let gathered;
        let (a, rsa): (&[f64], usize) = match rows {
            Some(ids) => {
                gathered = ids[r0..r0 + nr]
                    .iter()
                    .flat_map(|&x| s.evecs[x * s.k..x * s.k + kk].iter().copied())
                    .collect::<Vec<f64>>();
                (&gathered, kk)
            }
            None => (&s.evecs[r0 * s.k..], s.k),
        };
        if lt > 0 {
            // SAFETY: a is nr × kk with row stride rsa (rows in bounds by construction),
            // coef is kk × lt contiguous, o is nr × w with the first lt columns written.
            unsafe {
                matrixmultiply::dgemm(
                    nr,
                    kk,
                    lt,
                    1.0,
                    a.as_ptr(),
                    rsa as isize,
                    1,
                    coef.as_ptr(),
                    lt as isize,
                    1,
                    0.0,
                    o.as_mut_ptr(),
                    w as isize,
                    1,
                );
            }
        }
        if hks {
            let sq: Vec<f64> = (0..nr)
                .flat_map(|r| a[r * rsa..r * rsa + kk].iter().map(|v| v * v))
                .collect();
            // SAFETY: sq is nr × kk contiguous, decay kk × T, o's last T columns.
            unsafe {
                matrixmultiply::dgemm(
                    nr,
                    kk,
                    nt,
                    1.0,
                    sq.as_ptr(),
                    kk as isize,
                    1,
                    decay.as_ptr(),
                    nt as isize,
                    1,
                    0.0,
                    o.as_mut_ptr().add(lt),
                    w as isize,
                    1,
                );
            }
        }
    });
    Ok(out)
}

/// Heat-kernel map of a shape: `n × (L·T + (T if hks))`, row-major.
///
/// Column block `l`, column `j`: `t_j Σ_i e^{-t_j λ_i} φ_i(p_l) φ_i(x)`; with `hks`
/// a last block `t_j Σ_i e^{-t_j λ_i} φ_i(x)²`.
pub fn heat_kernel_map(
    s: &Spectrum<'_>,
    times: &[f64],
    landmarks: &[i64],
    hks: bool,
    threads: Option<usize>,
) -> Result<Vec<f64>> {
    check_times(times)?;
    let lm = check_ids("landmarks", landmarks, s.n, "the shape")?;
    if lm.is_empty() && !hks {
        return Err(invalid(
            "landmarks",
            "is empty and `hks` is False: the map would have no columns",
        ));
    }
    crate::pool::run_in_pool(threads, || embed(s, s.k, times, &lm, hks, None))
}

/// Split `pairs` (`L × 2` flattened, one candidate) into validated source and target ids.
fn split_pairs(
    name: &'static str,
    pairs: &[i64],
    ns: usize,
    nt: usize,
) -> Result<(Vec<usize>, Vec<usize>)> {
    let src: Vec<i64> = pairs.iter().step_by(2).copied().collect();
    let tgt: Vec<i64> = pairs.iter().skip(1).step_by(2).copied().collect();
    Ok((
        check_ids(name, &src, ns, "the source shape")?,
        check_ids(name, &tgt, nt, "the target shape")?,
    ))
}

/// Landmark energies `E_r = Σ_{x ∈ sample} min_y ‖Φ_src(x) − Φ_tgt(y)‖∞²` for
/// candidates `candidates` (`c × L × 2` flattened; `[r, l, 0]` source vertex,
/// `[r, l, 1]` target vertex).
///
/// Uses the first `min(k_src, k_tgt)` eigenpairs of each shape. Candidates that
/// share their target landmarks share one kd-tree. Deterministic.
#[allow(clippy::too_many_arguments)] // mirrors the Python signature
pub fn landmark_energies(
    src: &Spectrum<'_>,
    tgt: &Spectrum<'_>,
    times: &[f64],
    candidates: &[i64],
    n_landmarks: usize,
    sample: Option<&[i64]>,
    hks: bool,
    threads: Option<usize>,
) -> Result<Vec<f64>> {
    check_times(times)?;
    if n_landmarks == 0 && !hks {
        return Err(invalid(
            "candidates",
            "has 0 landmark pairs per candidate and `hks` is False",
        ));
    }
    let per = 2 * n_landmarks;
    if per > 0 && !candidates.len().is_multiple_of(per) {
        return Err(invalid("candidates", "must have shape (c, L, 2)"));
    }
    let n_cand = candidates.len().checked_div(per).unwrap_or(0);
    let mut cands = Vec::with_capacity(n_cand);
    for r in 0..n_cand {
        cands.push(split_pairs(
            "candidates",
            &candidates[r * per..(r + 1) * per],
            src.n,
            tgt.n,
        )?);
    }
    let sample_ids: Vec<usize> = match sample {
        Some(ids) => {
            if ids.is_empty() {
                return Err(invalid("sample", "is empty"));
            }
            check_ids("sample", ids, src.n, "the source shape")?
        }
        None => (0..src.n).collect(),
    };
    if n_cand == 0 {
        return Ok(Vec::new());
    }
    let kk = src.k.min(tgt.k);
    let w = width(n_landmarks, times.len(), hks);
    let mut groups: BTreeMap<&[usize], Vec<usize>> = BTreeMap::new();
    for (r, (_, t)) in cands.iter().enumerate() {
        groups.entry(t.as_slice()).or_default().push(r);
    }
    let groups: Vec<(&[usize], Vec<usize>)> = groups.into_iter().collect();
    crate::pool::run_in_pool(threads, || {
        // Larger targets: every tree is built on one shared locality order.
        let shared = (groups.len() > 1 && tgt.n > ORDER_MIN_POINTS)
            .then(|| SharedTarget::new(tgt, kk, times, &groups, hks))
            .transpose()?;
        let tree_energies = |tree: &LinfTree, members: &[usize]| -> Result<Vec<(usize, f64)>> {
            members
                .par_iter()
                .map(|&r| {
                    let phi_s = embed(src, kk, times, &cands[r].0, hks, Some(&sample_ids))?;
                    check_finite("src_evecs", &phi_s)?;
                    let (_, dist) = tree.query(&phi_s);
                    Ok((r, dist.iter().fold(0.0, |acc, d| acc + d * d)))
                })
                .collect()
        };
        let per_group: Vec<Result<Vec<(usize, f64)>>> = groups
            .par_iter()
            .map(|(tl, members)| {
                let tree = match &shared {
                    Some(sh) => sh.tree(tgt, kk, times, tl, hks, w)?,
                    None => {
                        let phi_t = embed(tgt, kk, times, tl, hks, None)?;
                        check_finite("tgt_evecs", &phi_t)?;
                        LinfTree::new_unchecked(&phi_t, w, tgt.n)
                    }
                };
                let out = tree_energies(&tree, members);
                if let Some(sh) = &shared {
                    sh.recycle(tree);
                }
                out
            })
            .collect();
        let mut energies = vec![0.0; n_cand];
        for g in per_group {
            for (r, e) in g? {
                energies[r] = e;
            }
        }
        Ok(energies)
    })
}

/// What the target trees of one [`landmark_energies`] call share: the locality order
/// ([`spectral_order`]) their rows follow and, when they fit in `COLUMN_VALUES`, the
/// heat-kernel columns of every distinct target landmark (key `Some(p)`) and the HKS
/// block (key `None`), embedded once in that order; trees are built in buffers
/// handed back by earlier trees.
struct SharedTarget {
    order: Vec<u32>,
    rows: Vec<usize>,
    columns: Option<BTreeMap<Option<usize>, Vec<f64>>>,
    buffers: Mutex<Vec<Vec<f64>>>,
}

impl SharedTarget {
    fn new(
        tgt: &Spectrum<'_>,
        kk: usize,
        times: &[f64],
        groups: &[(&[usize], Vec<usize>)],
        hks: bool,
    ) -> Result<Self> {
        let order = spectral_order(tgt, kk);
        let rows: Vec<usize> = order.iter().map(|&i| i as usize).collect();
        let mut keys: Vec<Option<usize>> = groups
            .iter()
            .flat_map(|(tl, _)| tl.iter().map(|&p| Some(p)))
            .collect();
        if hks {
            keys.push(None);
        }
        keys.sort_unstable();
        keys.dedup();
        let columns = if keys.len() * tgt.n * times.len() <= COLUMN_VALUES {
            Some(
                keys.par_iter()
                    .map(|&p| {
                        let lm: Vec<usize> = p.into_iter().collect();
                        let c = embed(tgt, kk, times, &lm, p.is_none(), Some(&rows))?;
                        check_finite("tgt_evecs", &c)?;
                        Ok((p, c))
                    })
                    .collect::<Result<_>>()?,
            )
        } else {
            None
        };
        Ok(Self {
            order,
            rows,
            columns,
            buffers: Mutex::new(Vec::new()),
        })
    }

    /// The tree of the target landmarks `tl` (rows in the shared order).
    fn tree(
        &self,
        tgt: &Spectrum<'_>,
        kk: usize,
        times: &[f64],
        tl: &[usize],
        hks: bool,
        w: usize,
    ) -> Result<LinfTree> {
        let Some(columns) = &self.columns else {
            let phi_t = embed(tgt, kk, times, tl, hks, Some(&self.rows))?;
            check_finite("tgt_evecs", &phi_t)?;
            return Ok(LinfTree::from_leaf_rows(phi_t, w, self.order.clone()));
        };
        let mut phi_t = self
            .buffers
            .lock()
            .map(|mut b| b.pop())
            .ok()
            .flatten()
            .unwrap_or_default();
        phi_t.resize(tgt.n * w, 0.0);
        let mut blocks: Vec<&[f64]> = tl.iter().map(|&p| &columns[&Some(p)][..]).collect();
        if hks {
            blocks.push(&columns[&None]);
        }
        let nt = times.len();
        phi_t.par_chunks_mut(w).enumerate().for_each(|(r, row)| {
            for (dst, b) in row.chunks_exact_mut(nt).zip(&blocks) {
                dst.copy_from_slice(&b[r * nt..(r + 1) * nt]);
            }
        });
        Ok(LinfTree::from_leaf_rows(phi_t, w, self.order.clone()))
    }

    /// Hand a finished tree's storage to the next tree (when trees copy columns).
    fn recycle(&self, tree: LinfTree) {
        if self.columns.is_some() {
            if let Ok(mut b) = self.buffers.lock() {
                b.push(tree.into_storage());
            }
        }
    }
}

/// Above this many target vertices, the target trees of [`landmark_energies`] share
/// one locality order ([`spectral_order`]) instead of each sorting its own embedding
/// (the 64 sets of a match, all one-landmark energies: SCAPE, 12.5k vertices,
/// 1.62 -> 0.27 s; faust_r, 5k, 0.83 -> 0.21 s; the same energies).
const ORDER_MIN_POINTS: usize = 2_000;
/// Values (f64) of the target columns [`landmark_energies`] keeps for reuse (1 GiB);
/// beyond, each tree embeds its own.
const COLUMN_VALUES: usize = 1 << 27;
/// Eigenvectors (after the constant one) of the shared locality order.
const ORDER_EIGENVECTORS: usize = 15;

/// Locality order of a shape's vertices, the same for every landmark set: the kd
/// order of the biharmonic-like embedding `φ_i(x) / λ_i`, `i = 1..=ORDER_EIGENVECTORS`
/// (smooth, so nearby vertices are nearby entries and a tree built on this order
/// has tight boxes in any heat-kernel-map embedding of the shape).
fn spectral_order(s: &Spectrum<'_>, kk: usize) -> Vec<u32> {
    let hi = kk.min(ORDER_EIGENVECTORS + 1);
    let cols: Vec<usize> = (1..hi).filter(|&i| s.evals[i] > 0.0).collect();
    if cols.is_empty() {
        return (0..s.n as u32).collect();
    }
    let d = cols.len();
    let rows: Vec<f64> = (0..s.n)
        .flat_map(|x| cols.iter().map(move |&i| s.evecs[x * s.k + i] / s.evals[i]))
        .collect();
    crate::linf::locality_order(&rows, d, s.n)
}

/// Dense map: for each source vertex (or each id of `query`), the target vertex
/// nearest under L∞ in the embedding built from `landmarks` (`L × 2` flattened,
/// source then target id), and the distance. First `min(k_src, k_tgt)` eigenpairs.
pub fn propagate(
    src: &Spectrum<'_>,
    tgt: &Spectrum<'_>,
    times: &[f64],
    landmarks: &[i64],
    hks: bool,
    query: Option<&[i64]>,
    threads: Option<usize>,
) -> Result<(Vec<i64>, Vec<f64>)> {
    check_times(times)?;
    if !landmarks.len().is_multiple_of(2) {
        return Err(invalid("landmarks", "must have shape (L, 2)"));
    }
    let (sl, tl) = split_pairs("landmarks", landmarks, src.n, tgt.n)?;
    if sl.is_empty() && !hks {
        return Err(invalid(
            "landmarks",
            "is empty and `hks` is False: the embedding would have no columns",
        ));
    }
    let qids = match query {
        Some(ids) => {
            if ids.is_empty() {
                return Err(invalid("query", "is empty"));
            }
            Some(check_ids("query", ids, src.n, "the source shape")?)
        }
        None => None,
    };
    let kk = src.k.min(tgt.k);
    let w = width(sl.len(), times.len(), hks);
    crate::pool::run_in_pool(threads, || {
        let phi_t = embed(tgt, kk, times, &tl, hks, None)?;
        check_finite("tgt_evecs", &phi_t)?;
        let tree = LinfTree::new_unchecked(&phi_t, w, tgt.n);
        drop(phi_t);
        let phi_s = embed(src, kk, times, &sl, hks, qids.as_deref())?;
        check_finite("src_evecs", &phi_s)?;
        Ok(tree.query(&phi_s))
    })
}
