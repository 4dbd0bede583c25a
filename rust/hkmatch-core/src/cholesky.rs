//! Sparse Cholesky factor of a symmetric positive definite matrix (faer's supernodal
//! `LLᵀ`, nested-dissection or approximate minimum degree ordering) and block solves
//! with it.
//!
//! The fast eigensolver (`hkmatch._eigen`) applies `(L − σM)⁻¹` to blocks of 100–200
//! vectors a few times per level; that is most of its cost. The factorisation is
//! sequential. A block solve splits its right-hand sides into fixed chunks of
//! `SOLVE_CHUNK` columns that run in parallel on the rayon pool, each solved
//! sequentially, so the result does not depend on the number of threads.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::perm::PermRef;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};
use rayon::prelude::*;
use std::sync::Mutex;

use crate::error::{check_finite, invalid, Result};
use crate::ordering::nested_dissection;
use crate::pool::run_in_pool;

/// Right-hand sides per sequential solve (a chunk's cost per column is within a few
/// per cent of a whole block's; fixed, so threads never change the arithmetic).
pub const SOLVE_CHUNK: usize = 40;

/// Error unless `len` values hold `ncols` columns of `n` rows.
fn check_block(name: &'static str, len: usize, n: usize, ncols: usize) -> Result<()> {
    if len == n * ncols {
        Ok(())
    } else {
        Err(invalid(
            name,
            format!("must hold {ncols} columns of {n}, got {len} values"),
        ))
    }
}

/// Error unless `indptr`, `indices` and `data` are a compressed sparse matrix with
/// `n_outer` compressed lines (columns of CSC, rows of CSR) of `n_inner` entries each:
/// `indptr` has n_outer + 1 non-decreasing entries from 0 to nnz, every index is in
/// `0..n_inner` and, with `sorted`, strictly increasing within its line. `names` are
/// the words for an outer and an inner line in the messages.
fn check_compressed(
    indptr: &[i64],
    indices: &[i64],
    data: &[f64],
    n_outer: usize,
    n_inner: usize,
    names: (&str, &str),
    sorted: bool,
) -> Result<()> {
    let (outer, inner) = names;
    if indptr.len() != n_outer + 1 {
        return Err(invalid(
            "indptr",
            format!(
                "must have n + 1 = {} entries, got {}",
                n_outer + 1,
                indptr.len()
            ),
        ));
    }
    if indices.len() != data.len() {
        return Err(invalid(
            "indices",
            format!(
                "must have as many entries as `data` ({}), got {}",
                data.len(),
                indices.len()
            ),
        ));
    }
    if indptr[0] != 0 || indptr[n_outer] as u64 != indices.len() as u64 {
        return Err(invalid(
            "indptr",
            format!(
                "must start at 0 and end at nnz = {}, got {} .. {}",
                indices.len(),
                indptr[0],
                indptr[n_outer]
            ),
        ));
    }
    for j in 0..n_outer {
        let (a, b) = (indptr[j], indptr[j + 1]);
        if b < a {
            return Err(invalid(
                "indptr",
                format!(
                    "must be non-decreasing, but entry {} is {} after {}",
                    j + 1,
                    b,
                    a
                ),
            ));
        }
        let mut prev: i64 = -1;
        for &i in &indices[a as usize..b as usize] {
            if i < 0 || i as u64 >= n_inner as u64 {
                return Err(invalid(
                    "indices",
                    format!(
                        "contains {inner} {i} in {outer} {j} of a matrix with {n_inner} {inner}s"
                    ),
                ));
            }
            if sorted && i <= prev {
                return Err(invalid(
                    "indices",
                    format!("must be strictly increasing within a {outer} ({outer} {j})"),
                ));
            }
            prev = i;
        }
    }
    Ok(())
}

/// Fill-reducing order of the unknowns of a factorisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ordering {
    /// Approximate minimum degree (faer's).
    Amd,
    /// Nested dissection by breadth-first rings ([`crate::ordering`]).
    NestedDissection,
    /// Nested dissection from [`ND_MIN`] unknowns on, minimum degree below.
    Auto,
}

/// From this many unknowns on, [`Ordering::Auto`] is nested dissection. Measured on
/// the generated figure's `L + 1e-3 M` (values stored, factorisation and 158-column
/// solve seconds, medians of 4; AMD → nested dissection): 12.5k 0.58 → 0.41 M,
/// 0.021 → 0.032 s, 0.034 → 0.042 s (the order's own cost and small supernodes
/// lose); 25k 1.37 → 1.30 M, 0.044 → 0.045 s, 0.085 → 0.083 s (even); 100k 6.9 →
/// 6.1 M, 0.29 → 0.22 s, 0.38 → 0.33 s; 500k 46.2 → 35.8 M, 2.4 → 1.6 s, 2.2 → 1.9 s.
pub const ND_MIN: usize = 30_000;

/// A sparse Cholesky factor `A = LLᵀ` (fill-reducing permutation included).
pub struct SparseCholesky {
    symbolic: SymbolicCholesky<usize>,
    values: Vec<f64>,
    n: usize,
    /// solve workspaces kept between calls (a fresh 8·n·SOLVE_CHUNK-byte buffer per
    /// chunk would be paged in anew every time)
    workspaces: Mutex<Vec<MemBuffer>>,
}

impl std::fmt::Debug for SparseCholesky {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SparseCholesky")
            .field("n", &self.n)
            .field("factor_values", &self.values.len())
            .finish()
    }
}

impl SparseCholesky {
    /// Factor the symmetric matrix given in compressed sparse column form (`indptr`
    /// n + 1, `indices` and `data` nnz; row indices strictly increasing within each
    /// column). Only the lower triangle (row ≥ column) is read, so the full
    /// symmetric matrix or its lower half may be passed.
    ///
    /// Errors name the argument at fault; a matrix that is not positive definite is an
    /// error naming the column where the factorisation broke down.
    pub fn factor(n: usize, indptr: &[i64], indices: &[i64], data: &[f64]) -> Result<Self> {
        Self::factor_ordered(n, indptr, indices, data, Ordering::Auto)
    }

    /// [`Self::factor`] with the given fill-reducing order of the unknowns.
    pub fn factor_ordered(
        n: usize,
        indptr: &[i64],
        indices: &[i64],
        data: &[f64],
        ordering: Ordering,
    ) -> Result<Self> {
        check_compressed(indptr, indices, data, n, n, ("column", "row"), true)?;
        check_finite("data", data)?;
        let col_ptr: Vec<usize> = indptr.iter().map(|&p| p as usize).collect();
        let row_idx: Vec<usize> = indices.iter().map(|&i| i as usize).collect();
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
        let mat = SparseColMatRef::<usize, f64>::new(sym, data);
        let dissect = match ordering {
            Ordering::Amd => false,
            Ordering::NestedDissection => true,
            Ordering::Auto => n >= ND_MIN,
        };
        // the nested-dissection permutation and its inverse
        let perm = dissect.then(|| {
            let fwd = nested_dissection(n, indptr, indices);
            let mut inv = vec![0usize; n];
            for (i, &v) in fwd.iter().enumerate() {
                inv[v] = i;
            }
            (fwd, inv)
        });
        let ordering = match &perm {
            Some((fwd, inv)) => SymmetricOrdering::Custom(PermRef::new_checked(fwd, inv, n)),
            None => SymmetricOrdering::Amd,
        };
        let symbolic = factorize_symbolic_cholesky(sym, Side::Lower, ordering, Default::default())
            .map_err(|e| invalid("matrix", format!("symbolic factorisation failed: {e:?}")))?;
        let mut values = Vec::new();
        values
            .try_reserve_exact(symbolic.len_val())
            .map_err(|_| invalid("matrix", "factor does not fit in memory"))?;
        values.resize(symbolic.len_val(), 0.0);
        let par = Par::Seq;
        let mut buf = MemBuffer::try_new(
            symbolic.factorize_numeric_llt_scratch::<f64>(par, Default::default()),
        )
        .map_err(|_| invalid("matrix", "factorisation workspace does not fit in memory"))?;
        symbolic
            .factorize_numeric_llt::<f64>(
                &mut values,
                mat,
                Side::Lower,
                LltRegularization::default(),
                par,
                MemStack::new(&mut buf),
                Default::default(),
            )
            .map_err(|e| invalid("matrix", format!("is not positive definite ({e:?})")))?;
        Ok(Self {
            symbolic,
            values,
            n,
            workspaces: Mutex::new(Vec::new()),
        })
    }

    /// Order of the matrix.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Stored values of the factor (its memory, in f64 words).
    pub fn factor_len(&self) -> usize {
        self.values.len()
    }

    /// Solve one chunk of at most `SOLVE_CHUNK` columns in place, sequentially, with a
    /// workspace from the pool (allocated on first use).
    fn solve_chunk(&self, chunk: &mut [f64]) {
        let n = self.n;
        let cols = chunk.len() / n;
        let llt = LltRef::<usize, f64>::new(&self.symbolic, &self.values);
        let taken = self.workspaces.lock().map(|mut w| w.pop()).unwrap_or(None);
        let mut buf = taken.unwrap_or_else(|| {
            MemBuffer::new(
                self.symbolic
                    .solve_in_place_scratch::<f64>(SOLVE_CHUNK, Par::Seq),
            )
        });
        let rhs = MatMut::from_column_major_slice_mut(chunk, n, cols);
        llt.solve_in_place_with_conj(Conj::No, rhs, Par::Seq, MemStack::new(&mut buf));
        if let Ok(mut w) = self.workspaces.lock() {
            w.push(buf);
        }
    }

    /// Overwrite `b` (n × ncols, column-major: column `j` is `b[j*n..(j+1)*n]`) with
    /// `A⁻¹ b`. `threads: None` runs in rayon's global pool, `Some(t)` in a pool of `t`.
    pub fn solve_in_place(
        &self,
        b: &mut [f64],
        ncols: usize,
        threads: Option<usize>,
    ) -> Result<()> {
        let n = self.n;
        check_block("b", b.len(), n, ncols)?;
        if n == 0 || ncols == 0 {
            return Ok(());
        }
        run_in_pool(threads, || {
            b.par_chunks_mut(n * SOLVE_CHUNK)
                .for_each(|chunk| self.solve_chunk(chunk));
            Ok(())
        })
    }
}

impl SparseCholesky {
    /// One step of a polynomial filter in `A⁻¹ diag(mass)`, fused:
    /// `out = a · A⁻¹ (mass ∘ y1) + b · y1 + c · y0` for blocks of `ncols` columns
    /// (column-major, n rows; `y0: None` reads as zero).
    ///
    /// Each chunk of `SOLVE_CHUNK` columns is scaled, solved and combined by one task,
    /// so the block is streamed once instead of five times; the result does not
    /// depend on the number of threads.
    #[allow(clippy::too_many_arguments)]
    pub fn filter_step(
        &self,
        mass: &[f64],
        y1: &[f64],
        y0: Option<&[f64]>,
        out: &mut [f64],
        ncols: usize,
        coef: [f64; 3],
        threads: Option<usize>,
    ) -> Result<()> {
        let n = self.n;
        if mass.len() != n {
            return Err(invalid(
                "mass",
                format!("must have n = {n} entries, got {}", mass.len()),
            ));
        }
        for (name, len) in [("y1", y1.len()), ("out", out.len())]
            .into_iter()
            .chain(y0.map(|y| ("y0", y.len())))
        {
            check_block(name, len, n, ncols)?;
        }
        if n == 0 || ncols == 0 {
            return Ok(());
        }
        let [a, b, c] = coef;
        let width = n * SOLVE_CHUNK;
        run_in_pool(threads, || {
            out.par_chunks_mut(width)
                .enumerate()
                .for_each(|(k, chunk)| {
                    let lo = k * width;
                    let y1c = &y1[lo..lo + chunk.len()];
                    for (col, ycol) in chunk.chunks_mut(n).zip(y1c.chunks(n)) {
                        for ((o, &y), &m) in col.iter_mut().zip(ycol).zip(mass) {
                            *o = m * y;
                        }
                    }
                    self.solve_chunk(chunk);
                    match y0 {
                        Some(y0) => {
                            let y0c = &y0[lo..lo + chunk.len()];
                            for ((o, &u), &v) in chunk.iter_mut().zip(y1c).zip(y0c) {
                                *o = a * *o + b * u + c * v;
                            }
                        }
                        None => {
                            for (o, &u) in chunk.iter_mut().zip(y1c) {
                                *o = a * *o + b * u;
                            }
                        }
                    }
                });
            Ok(())
        })
    }
}

/// `out = A y` for a CSR matrix `A` (nrows × ncols_a) and a column-major block `y`
/// (ncols_a × r) into the column-major `out` (nrows × r); columns in parallel chunks.
#[allow(clippy::too_many_arguments)]
pub fn csr_matmul(
    nrows: usize,
    ncols_a: usize,
    indptr: &[i64],
    indices: &[i64],
    data: &[f64],
    y: &[f64],
    out: &mut [f64],
    r: usize,
    threads: Option<usize>,
) -> Result<()> {
    check_compressed(
        indptr,
        indices,
        data,
        nrows,
        ncols_a,
        ("row", "column"),
        false,
    )?;
    check_block("y", y.len(), ncols_a, r)?;
    check_block("out", out.len(), nrows, r)?;
    if nrows == 0 || r == 0 {
        return Ok(());
    }
    // Columns in tasks of COLS; within a task one pass over the rows serves all its
    // columns (the matrix is read once per task, not once per column). Each output
    // is the same sum in the same order as a column-by-column product.
    const COLS: usize = 8;
    run_in_pool(threads, || {
        out.par_chunks_mut(nrows * COLS)
            .zip(y.par_chunks(ncols_a * COLS))
            .for_each(|(oc, yc)| {
                let nc = yc.len() / ncols_a;
                let ycols: Vec<&[f64]> = yc.chunks_exact(ncols_a).collect();
                for i in 0..nrows {
                    let (lo, hi) = (indptr[i] as usize, indptr[i + 1] as usize);
                    let mut acc = [0.0f64; COLS];
                    for k in lo..hi {
                        let (a, j) = (data[k], indices[k] as usize);
                        for (s, col) in acc.iter_mut().zip(&ycols) {
                            *s += a * col[j];
                        }
                    }
                    for (c, &s) in acc.iter().enumerate().take(nc) {
                        oc[c * nrows + i] = s;
                    }
                }
            });
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Largest absolute elementwise difference.
    fn max_diff(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    /// 1-D Laplacian plus `shift` on the diagonal, full symmetric CSC.
    fn laplace(n: usize, shift: f64) -> (Vec<i64>, Vec<i64>, Vec<f64>) {
        let (mut p, mut i, mut d) = (vec![0i64], vec![], vec![]);
        for j in 0..n {
            if j > 0 {
                i.push(j as i64 - 1);
                d.push(-1.0);
            }
            i.push(j as i64);
            d.push(2.0 + shift);
            if j + 1 < n {
                i.push(j as i64 + 1);
                d.push(-1.0);
            }
            p.push(i.len() as i64);
        }
        (p, i, d)
    }

    fn matvec(n: usize, p: &[i64], i: &[i64], d: &[f64], x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; n];
        for j in 0..n {
            for k in p[j] as usize..p[j + 1] as usize {
                y[i[k] as usize] += d[k] * x[j];
            }
        }
        y
    }

    #[test]
    fn solves_many_right_hand_sides_whatever_the_threads() {
        let n = 300;
        let (p, i, d) = laplace(n, 0.01);
        let f = SparseCholesky::factor(n, &p, &i, &d).unwrap();
        let ncols = 2 * SOLVE_CHUNK + 7;
        let x: Vec<f64> = (0..n * ncols)
            .map(|k| ((k * 37) % 101) as f64 / 50.0 - 1.0)
            .collect();
        let mut b = Vec::with_capacity(n * ncols);
        for c in 0..ncols {
            b.extend(matvec(n, &p, &i, &d, &x[c * n..(c + 1) * n]));
        }
        let mut one = b.clone();
        f.solve_in_place(&mut one, ncols, Some(1)).unwrap();
        let err = max_diff(&one, &x);
        assert!(err < 1e-8, "max error {err}");
        let mut three = b.clone();
        f.solve_in_place(&mut three, ncols, Some(3)).unwrap();
        assert_eq!(one, three);
    }

    #[test]
    fn reads_the_lower_triangle_only() {
        let n = 50;
        let (p, i, d) = laplace(n, 0.5);
        // lower half only
        let (mut lp, mut li, mut ld) = (vec![0i64], vec![], vec![]);
        for j in 0..n {
            for k in p[j] as usize..p[j + 1] as usize {
                if i[k] as usize >= j {
                    li.push(i[k]);
                    ld.push(d[k]);
                }
            }
            lp.push(li.len() as i64);
        }
        let full = SparseCholesky::factor(n, &p, &i, &d).unwrap();
        let half = SparseCholesky::factor(n, &lp, &li, &ld).unwrap();
        let mut a: Vec<f64> = (0..n).map(|k| k as f64).collect();
        let mut b = a.clone();
        full.solve_in_place(&mut a, 1, None).unwrap();
        half.solve_in_place(&mut b, 1, None).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn indefinite_and_malformed_input_are_errors() {
        let n = 20;
        let (p, i, d) = laplace(n, -1.0); // eigenvalues below zero
        let e = SparseCholesky::factor(n, &p, &i, &d).unwrap_err();
        assert!(e.to_string().contains("not positive definite"), "{e}");
        let (p, i, mut d) = laplace(n, 0.1);
        let e = SparseCholesky::factor(n + 1, &p, &i, &d).unwrap_err();
        assert!(e.to_string().contains("n + 1 = 22"), "{e}");
        let mut bad = i.clone();
        bad[3] = 99;
        let e = SparseCholesky::factor(n, &p, &bad, &d).unwrap_err();
        assert!(e.to_string().contains("row 99"), "{e}");
        let mut unsorted = i.clone();
        unsorted.swap(3, 4);
        let e = SparseCholesky::factor(n, &p, &unsorted, &d).unwrap_err();
        assert!(e.to_string().contains("strictly increasing"), "{e}");
        d[5] = f64::NAN;
        let e = SparseCholesky::factor(n, &p, &i, &d).unwrap_err();
        assert!(e.to_string().contains("finite"), "{e}");
        let f = SparseCholesky::factor(n, &p, &i, &laplace(n, 0.1).2).unwrap();
        let e = f.solve_in_place(&mut [0.0; 7], 1, None).unwrap_err();
        assert!(e.to_string().contains("1 columns of 20"), "{e}");
    }
    #[test]
    fn fused_filter_step_matches_its_parts() {
        let n = 120;
        let (p, i, d) = laplace(n, 0.3);
        let f = SparseCholesky::factor(n, &p, &i, &d).unwrap();
        let ncols = SOLVE_CHUNK + 3;
        let mass: Vec<f64> = (0..n).map(|k| 0.5 + (k % 7) as f64 / 7.0).collect();
        let y1: Vec<f64> = (0..n * ncols)
            .map(|k| ((k * 31) % 97) as f64 / 48.0 - 1.0)
            .collect();
        let y0: Vec<f64> = (0..n * ncols)
            .map(|k| ((k * 17) % 89) as f64 / 44.0 - 1.0)
            .collect();
        let mut want: Vec<f64> = y1
            .iter()
            .enumerate()
            .map(|(k, &v)| mass[k % n] * v)
            .collect();
        f.solve_in_place(&mut want, ncols, Some(1)).unwrap();
        for k in 0..want.len() {
            want[k] = 2.5 * want[k] - 2.0 * y1[k] - y0[k];
        }
        let mut out = vec![0.0; n * ncols];
        f.filter_step(
            &mass,
            &y1,
            Some(&y0),
            &mut out,
            ncols,
            [2.5, -2.0, -1.0],
            Some(2),
        )
        .unwrap();
        let err = max_diff(&out, &want);
        assert!(err < 1e-12, "max difference {err}");
        let e = f
            .filter_step(
                &mass[1..],
                &y1,
                None,
                &mut out,
                ncols,
                [1.0, 0.0, 0.0],
                None,
            )
            .unwrap_err();
        assert!(e.to_string().contains("`mass` must have n = 120"), "{e}");
    }

    #[test]
    fn csr_product_matches_a_dense_one() {
        let n = 30;
        let (p, i, d) = laplace(n, 0.0);
        let r = 11;
        let y: Vec<f64> = (0..n * r).map(|k| (k % 13) as f64).collect();
        let mut out = vec![0.0; n * r];
        csr_matmul(n, n, &p, &i, &d, &y, &mut out, r, Some(3)).unwrap();
        for c in 0..r {
            let want = matvec(n, &p, &i, &d, &y[c * n..(c + 1) * n]);
            assert_eq!(&out[c * n..(c + 1) * n], &want[..]);
        }
        let mut bad = i.clone();
        bad[0] = 30;
        let e = csr_matmul(n, n, &p, &bad, &d, &y, &mut out, r, None).unwrap_err();
        assert!(e.to_string().contains("column 30"), "{e}");
    }
}
