//! Python bindings of hkmatch-core: thin wrappers that validate and convert
//! arrays, release the GIL around the work and map core errors to `ValueError`.

use hkmatch_core as core;
use hkmatch_core::{CoreError, Spectrum};
use numpy::ndarray::{Array2, Array3};
use numpy::prelude::*;
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArray};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

/// `(index, distance)` arrays returned by the nearest-neighbour functions.
type IndexAndDistance<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<f64>>);

/// Wrapper that carries a [`CoreError`] to Python (orphan rule: `PyErr` and
/// `CoreError` are both foreign here).
struct PyCoreError(CoreError);

impl From<CoreError> for PyCoreError {
    fn from(e: CoreError) -> Self {
        PyCoreError(e)
    }
}

impl From<PyCoreError> for PyErr {
    fn from(e: PyCoreError) -> PyErr {
        match e.0 {
            CoreError::ThreadPool(_) => PyRuntimeError::new_err(e.0.to_string()),
            other => PyValueError::new_err(other.to_string()),
        }
    }
}

/// `.py()?` turns a core result into a `PyResult`.
trait IntoPyResult<T> {
    fn py(self) -> PyResult<T>;
}

impl<T> IntoPyResult<T> for Result<T, CoreError> {
    fn py(self) -> PyResult<T> {
        self.map_err(|e| PyCoreError(e).into())
    }
}

/// A shape the way Python prints it: `(2, 3)`, `(5,)`.
fn shape_str(shape: &[usize]) -> String {
    match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

fn describe(obj: &Bound<'_, PyAny>) -> String {
    if let Ok(a) = obj.cast::<PyUntypedArray>() {
        format!(
            "an array of dtype {} and shape {}",
            a.dtype(),
            shape_str(a.shape())
        )
    } else {
        match obj.get_type().name() {
            Ok(n) => format!("an object of type {n}"),
            Err(_) => "an object of unknown type".to_string(),
        }
    }
}

/// Borrow `obj` as a C-contiguous array of `T` with `ndim` dimensions, else `ValueError`.
fn array<'py, T: numpy::Element>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    ndim: usize,
    want: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let type_name = std::any::type_name::<T>();
    let dtype = if type_name == "f64" {
        "float64"
    } else {
        "int64"
    };
    let bad = || {
        PyValueError::new_err(format!(
            "`{name}` must be a C-contiguous {dtype} numpy array of shape {want}, got {}",
            describe(obj)
        ))
    };
    let a = obj.cast::<PyArrayDyn<T>>().map_err(|_| bad())?;
    if a.ndim() != ndim || !a.is_c_contiguous() {
        return Err(if a.ndim() != ndim {
            bad()
        } else {
            PyValueError::new_err(format!(
                "`{name}` must be C-contiguous (use numpy.ascontiguousarray), got a non-C-contiguous array (Fortran order or strided view) of shape {}",
                shape_str(a.shape())
            ))
        });
    }
    a.try_readonly()
        .map_err(|e| PyValueError::new_err(format!("`{name}` cannot be read: {e}")))
}

/// `query (n, d)` and `data (m, d)` float64 point sets with the same `d`, else `ValueError`.
fn query_and_data<'py>(
    query: &Bound<'py, PyAny>,
    data: &Bound<'py, PyAny>,
) -> PyResult<(
    PyReadonlyArrayDyn<'py, f64>,
    PyReadonlyArrayDyn<'py, f64>,
    usize,
)> {
    let q = array::<f64>(query, "query", 2, "(n, d)")?;
    let x = array::<f64>(data, "data", 2, "(m, d)")?;
    let d = q.shape()[1];
    if x.shape()[1] != d {
        return Err(PyValueError::new_err(format!(
            "`data` must have as many columns as `query` ({d}), got shape {}",
            shape_str(x.shape())
        )));
    }
    Ok((q, x, d))
}

fn opt_array<'py, T: numpy::Element>(
    obj: Option<&Bound<'py, PyAny>>,
    name: &str,
    ndim: usize,
    want: &str,
) -> PyResult<Option<PyReadonlyArrayDyn<'py, T>>> {
    match obj {
        Some(o) if !o.is_none() => Ok(Some(array(o, name, ndim, want)?)),
        _ => Ok(None),
    }
}

fn slice<'a, T: numpy::Element>(a: &'a PyReadonlyArrayDyn<'_, T>) -> &'a [T] {
    // Contiguity was checked in `array`.
    a.as_slice().unwrap_or(&[])
}

/// The two arrays of a spectrum, borrowed.
fn spectrum<'a>(
    evecs: &'a PyReadonlyArrayDyn<'_, f64>,
    evals: &'a PyReadonlyArrayDyn<'_, f64>,
    names: (&'static str, &'static str),
) -> PyResult<Spectrum<'a>> {
    let s = evecs.shape();
    Spectrum::new(slice(evecs), s[0], s[1], slice(evals), names).py()
}

/// Exact nearest neighbour of each query row under the (weighted) L∞ norm.
///
/// Parameters
/// ----------
/// query : (n, d) float64
/// data : (m, d) float64
/// weights : (d,) float64, optional
///     Positive per-column weights; distances are computed as
///     ``max_j |w_j q_j - w_j x_j|`` (coordinates are scaled by ``w`` first).
/// threads : int, optional
///     Number of threads (default: rayon's global pool).
///
/// Returns
/// -------
/// index : (n,) int64
///     Row of ``data`` nearest to each query; ties go to the lowest index.
/// distance : (n,) float64
///     The L∞ distance to it.
#[pyfunction]
#[pyo3(signature = (query, data, weights=None, threads=None))]
fn linf_nearest<'py>(
    py: Python<'py>,
    query: &Bound<'py, PyAny>,
    data: &Bound<'py, PyAny>,
    weights: Option<&Bound<'py, PyAny>>,
    threads: Option<i64>,
) -> PyResult<IndexAndDistance<'py>> {
    let threads = core::check_threads(threads).py()?;
    let (q, x, d) = query_and_data(query, data)?;
    let w = opt_array::<f64>(weights, "weights", 1, "(d,)")?;
    let (qs, xs, ws) = (slice(&q), slice(&x), w.as_ref().map(slice));
    let (idx, dist) = py
        .detach(|| core::linf_nearest(qs, xs, d, ws, threads))
        .py()?;
    Ok((PyArray1::from_vec(py, idx), PyArray1::from_vec(py, dist)))
}

/// Euclidean nearest neighbour of each query row among the data rows.
///
/// Blocked single-precision matrix products find a few candidates per query,
/// which are re-ranked with exact double-precision distances.
///
/// Parameters
/// ----------
/// query : (n, d) float64
/// data : (m, d) float64
/// threads : int, optional
///     Number of threads (default: rayon's global pool).
///
/// Returns
/// -------
/// index : (n,) int64
///     Row of ``data`` nearest to each query; ties go to the lowest index.
/// distance : (n,) float64
///     The Euclidean distance to it.
#[pyfunction]
#[pyo3(signature = (query, data, threads=None))]
fn l2_nearest<'py>(
    py: Python<'py>,
    query: &Bound<'py, PyAny>,
    data: &Bound<'py, PyAny>,
    threads: Option<i64>,
) -> PyResult<IndexAndDistance<'py>> {
    let threads = core::check_threads(threads).py()?;
    let (q, x, d) = query_and_data(query, data)?;
    let (qs, xs) = (slice(&q), slice(&x));
    let (idx, dist) = py.detach(|| core::l2_nearest(qs, xs, d, threads)).py()?;
    Ok((PyArray1::from_vec(py, idx), PyArray1::from_vec(py, dist)))
}

/// Groups of the rows of ``data`` for :func:`l2_nearest_grouped`.
///
/// Greedy farthest-point centres (row 0 first, then the row farthest from every
/// centre so far, ties to the lowest index); each row is in the group of its nearest
/// centre (ties to the earlier one). Sequential and deterministic.
///
/// Parameters
/// ----------
/// data : (m, d) float64
/// groups : int
///     Number of groups (at least 1; fewer when ``data`` has fewer distinct rows).
///
/// Returns
/// -------
/// (m,) int64
///     The group of every row, ``0 .. g - 1``.
#[pyfunction]
#[pyo3(signature = (data, groups))]
fn l2_groups<'py>(
    py: Python<'py>,
    data: &Bound<'py, PyAny>,
    groups: i64,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let x = array::<f64>(data, "data", 2, "(m, d)")?;
    if groups < 1 {
        return Err(PyValueError::new_err(format!(
            "`groups` must be at least 1, got {groups}"
        )));
    }
    let d = x.shape()[1];
    let xs = slice(&x);
    let out = py.detach(|| core::l2_groups(xs, d, groups as usize)).py()?;
    Ok(PyArray1::from_vec(py, out))
}

/// Exact Euclidean nearest row of ``data``, the rows in groups, for every row of ``query``.
///
/// The rows of group ``k`` are ``starts[k]:starts[k + 1]``; a group is read only when
/// the bound from its centroid and radius (in ``data``'s own columns) lets it hold a
/// row as close as the best so far, so compact groups (:func:`l2_groups`) make the
/// search read a few per cent of the rows. The answer is exact in double precision
/// and does not depend on the grouping.
///
/// Parameters
/// ----------
/// query : (n, d) float64
/// data : (m, d) float64
/// starts : (g + 1,) int64
///     ``0``, non-decreasing, ending at ``m``.
/// threads : int, optional
///
/// Returns
/// -------
/// index : (n,) int64
///     Row of ``data`` nearest to each query; ties go to the lowest index.
/// distance : (n,) float64
#[pyfunction]
#[pyo3(signature = (query, data, starts, threads=None))]
fn l2_nearest_grouped<'py>(
    py: Python<'py>,
    query: &Bound<'py, PyAny>,
    data: &Bound<'py, PyAny>,
    starts: &Bound<'py, PyAny>,
    threads: Option<i64>,
) -> PyResult<IndexAndDistance<'py>> {
    let threads = core::check_threads(threads).py()?;
    let (q, x, d) = query_and_data(query, data)?;
    let st = array::<i64>(starts, "starts", 1, "(g + 1,)")?;
    let (qs, xs, ss) = (slice(&q), slice(&x), slice(&st));
    let (idx, dist) = py
        .detach(|| core::l2_nearest_grouped(qs, xs, d, ss, threads))
        .py()?;
    Ok((PyArray1::from_vec(py, idx), PyArray1::from_vec(py, dist)))
}

/// Greedy descent on a graph towards the Euclidean nearest row of ``data``.
///
/// Every query starts at ``start[i]`` and moves to the closest row among
/// ``nbr[cur]`` while that is strictly closer (ties to the earlier id in the row).
///
/// Parameters
/// ----------
/// query : (n, d) float64
/// data : (m, D) float64, D >= d
///     Only the first ``d`` columns are compared (the leading eigenvectors of an
///     embedding, read in place).
/// nbr : (m, w) int64
///     Graph neighbours of every data row (conventionally itself first, padded with itself).
/// start : (n,) int64
///     Row each descent starts from.
/// threads : int, optional
///
/// Returns
/// -------
/// (n,) int64
///     Where each descent stopped (a local minimum of the distance on the graph).
#[pyfunction]
#[pyo3(signature = (query, data, nbr, start, threads=None))]
fn l2_descend<'py>(
    py: Python<'py>,
    query: &Bound<'py, PyAny>,
    data: &Bound<'py, PyAny>,
    nbr: &Bound<'py, PyAny>,
    start: &Bound<'py, PyAny>,
    threads: Option<i64>,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let threads = core::check_threads(threads).py()?;
    let q = array::<f64>(query, "query", 2, "(n, d)")?;
    let x = array::<f64>(data, "data", 2, "(m, D)")?;
    let (d, stride) = (q.shape()[1], x.shape()[1]);
    if stride < d {
        return Err(PyValueError::new_err(format!(
            "`data` must have at least as many columns as `query` ({d}), got shape {}",
            shape_str(x.shape())
        )));
    }
    let nb = array::<i64>(nbr, "nbr", 2, "(m, w)")?;
    let st = array::<i64>(start, "start", 1, "(n,)")?;
    if nb.shape()[0] != x.shape()[0] {
        return Err(PyValueError::new_err(format!(
            "`nbr` must have one row per data row ({}), got shape {}",
            x.shape()[0],
            shape_str(nb.shape())
        )));
    }
    let width = nb.shape()[1];
    let (qs, xs, ns, ss) = (slice(&q), slice(&x), slice(&nb), slice(&st));
    let out = py
        .detach(|| core::l2_descend_strided(qs, xs, d, stride, ns, width, ss, threads))
        .py()?;
    Ok(PyArray1::from_vec(py, out))
}

/// Heat-kernel map of a shape from landmark vertices.
///
/// Parameters
/// ----------
/// evecs : (n, k) float64
///     Eigenvectors (M-orthonormal), one per column.
/// evals : (k,) float64
/// times : (T,) float64
///     Positive diffusion times.
/// landmarks : (L,) int64
///     Landmark vertex ids.
/// hks : bool
///     Append the heat kernel signature block.
/// threads : int, optional
///
/// Returns
/// -------
/// (n, L*T + (T if hks else 0)) float64
///     Column ``l*T + j`` is ``t_j * sum_i exp(-t_j λ_i) φ_i(p_l) φ_i(x)``; the
///     last ``T`` columns (with ``hks``) are ``t_j * sum_i exp(-t_j λ_i) φ_i(x)²``.
#[pyfunction]
#[pyo3(signature = (evecs, evals, times, landmarks, hks=false, threads=None))]
fn heat_kernel_map<'py>(
    py: Python<'py>,
    evecs: &Bound<'py, PyAny>,
    evals: &Bound<'py, PyAny>,
    times: &Bound<'py, PyAny>,
    landmarks: &Bound<'py, PyAny>,
    hks: bool,
    threads: Option<i64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let threads = core::check_threads(threads).py()?;
    let ev = array::<f64>(evecs, "evecs", 2, "(n, k)")?;
    let el = array::<f64>(evals, "evals", 1, "(k,)")?;
    let t = array::<f64>(times, "times", 1, "(T,)")?;
    let lm = array::<i64>(landmarks, "landmarks", 1, "(L,)")?;
    let s = spectrum(&ev, &el, ("evecs", "evals"))?;
    let (ts, lms) = (slice(&t), slice(&lm));
    let n = s.n;
    let out = py
        .detach(|| core::heat_kernel_map(&s, ts, lms, hks, threads))
        .py()?;
    let w = out.len() / n;
    let arr =
        Array2::from_shape_vec((n, w), out).map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// Landmark energies of candidate landmark sets.
///
/// ``E_r = sum_{x in sample} min_y ||Φ_src(x) - Φ_tgt(y)||_∞²`` where the
/// embeddings are heat-kernel maps (as in :func:`heat_kernel_map`) from the
/// source and target landmarks of candidate ``r`` (plus the HKS block with
/// ``hks``). Both shapes use their first ``min(k, k2)`` eigenpairs.
///
/// Parameters
/// ----------
/// src_evecs : (ns, k) float64
/// src_evals : (k,) float64
/// tgt_evecs : (nt, k2) float64
/// tgt_evals : (k2,) float64
/// times : (T,) float64
/// candidates : (c, L, 2) int64
///     ``candidates[r, l] = (source vertex, target vertex)``.
/// sample : (s,) int64, optional
///     Source vertices to sum over (all when None).
/// hks : bool
/// threads : int, optional
///
/// Returns
/// -------
/// (c,) float64
#[pyfunction]
#[pyo3(signature = (src_evecs, src_evals, tgt_evecs, tgt_evals, times, candidates, sample=None, hks=false, threads=None))]
#[allow(clippy::too_many_arguments)]
fn landmark_energies<'py>(
    py: Python<'py>,
    src_evecs: &Bound<'py, PyAny>,
    src_evals: &Bound<'py, PyAny>,
    tgt_evecs: &Bound<'py, PyAny>,
    tgt_evals: &Bound<'py, PyAny>,
    times: &Bound<'py, PyAny>,
    candidates: &Bound<'py, PyAny>,
    sample: Option<&Bound<'py, PyAny>>,
    hks: bool,
    threads: Option<i64>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let threads = core::check_threads(threads).py()?;
    let se = array::<f64>(src_evecs, "src_evecs", 2, "(ns, k)")?;
    let sl = array::<f64>(src_evals, "src_evals", 1, "(k,)")?;
    let te = array::<f64>(tgt_evecs, "tgt_evecs", 2, "(nt, k2)")?;
    let tl = array::<f64>(tgt_evals, "tgt_evals", 1, "(k2,)")?;
    let t = array::<f64>(times, "times", 1, "(T,)")?;
    let c = array::<i64>(candidates, "candidates", 3, "(c, L, 2)")?;
    if c.shape()[2] != 2 {
        return Err(PyValueError::new_err(format!(
            "`candidates` must have shape (c, L, 2), got {}",
            shape_str(c.shape())
        )));
    }
    let smp = opt_array::<i64>(sample, "sample", 1, "(s,)")?;
    let src = spectrum(&se, &sl, ("src_evecs", "src_evals"))?;
    let tgt = spectrum(&te, &tl, ("tgt_evecs", "tgt_evals"))?;
    let n_landmarks = c.shape()[1];
    let (ts, cs, ss) = (slice(&t), slice(&c), smp.as_ref().map(slice));
    let e = py
        .detach(|| core::landmark_energies(&src, &tgt, ts, cs, n_landmarks, ss, hks, threads))
        .py()?;
    Ok(PyArray1::from_vec(py, e))
}

/// Dense map by L∞ nearest neighbours in the heat-kernel embedding.
///
/// For each source vertex (or each id in ``query``), the target vertex ``y``
/// minimising ``||Φ_src(x) - Φ_tgt(y)||_∞`` with the embedding of
/// :func:`landmark_energies` built from ``landmarks``.
///
/// Parameters
/// ----------
/// src_evecs : (ns, k) float64
/// src_evals : (k,) float64
/// tgt_evecs : (nt, k2) float64
/// tgt_evals : (k2,) float64
/// times : (T,) float64
/// landmarks : (L, 2) int64
///     ``(source vertex, target vertex)`` pairs.
/// hks : bool
/// query : (s,) int64, optional
///     Source vertices to map (all when None).
/// threads : int, optional
///
/// Returns
/// -------
/// index : (s,) or (ns,) int64
///     Target vertex of each source vertex; ties go to the lowest id.
/// distance : (s,) or (ns,) float64
///     The L∞ embedding distance.
#[pyfunction]
#[pyo3(signature = (src_evecs, src_evals, tgt_evecs, tgt_evals, times, landmarks, hks=false, query=None, threads=None))]
#[allow(clippy::too_many_arguments)]
fn propagate<'py>(
    py: Python<'py>,
    src_evecs: &Bound<'py, PyAny>,
    src_evals: &Bound<'py, PyAny>,
    tgt_evecs: &Bound<'py, PyAny>,
    tgt_evals: &Bound<'py, PyAny>,
    times: &Bound<'py, PyAny>,
    landmarks: &Bound<'py, PyAny>,
    hks: bool,
    query: Option<&Bound<'py, PyAny>>,
    threads: Option<i64>,
) -> PyResult<IndexAndDistance<'py>> {
    let threads = core::check_threads(threads).py()?;
    let se = array::<f64>(src_evecs, "src_evecs", 2, "(ns, k)")?;
    let sl = array::<f64>(src_evals, "src_evals", 1, "(k,)")?;
    let te = array::<f64>(tgt_evecs, "tgt_evecs", 2, "(nt, k2)")?;
    let tl = array::<f64>(tgt_evals, "tgt_evals", 1, "(k2,)")?;
    let t = array::<f64>(times, "times", 1, "(T,)")?;
    let lm = array::<i64>(landmarks, "landmarks", 2, "(L, 2)")?;
    if lm.shape()[1] != 2 {
        return Err(PyValueError::new_err(format!(
            "`landmarks` must have shape (L, 2), got {}",
            shape_str(lm.shape())
        )));
    }
    let q = opt_array::<i64>(query, "query", 1, "(s,)")?;
    let src = spectrum(&se, &sl, ("src_evecs", "src_evals"))?;
    let tgt = spectrum(&te, &tl, ("tgt_evecs", "tgt_evals"))?;
    let (ts, lms, qs) = (slice(&t), slice(&lm), q.as_ref().map(slice));
    let (idx, dist) = py
        .detach(|| core::propagate(&src, &tgt, ts, lms, hks, qs, threads))
        .py()?;
    Ok((PyArray1::from_vec(py, idx), PyArray1::from_vec(py, dist)))
}

/// Shortest-path distances along mesh edges between vertex pairs.
///
/// Edge lengths are Euclidean; the graph is the undirected edge graph of the
/// triangles. One Dijkstra per distinct source, stopped once its targets are settled.
///
/// Parameters
/// ----------
/// V : (n, 3) float64
/// F : (m, 3) int64
/// sources : (s,) int64
/// targets : (s,) int64
/// threads : int, optional
///
/// Returns
/// -------
/// (s,) float64
///     Distance from ``sources[r]`` to ``targets[r]``; ``inf`` when unreachable.
#[pyfunction]
#[pyo3(signature = (V, F, sources, targets, threads=None))]
#[allow(non_snake_case)]
fn pair_geodesic<'py>(
    py: Python<'py>,
    V: &Bound<'py, PyAny>,
    F: &Bound<'py, PyAny>,
    sources: &Bound<'py, PyAny>,
    targets: &Bound<'py, PyAny>,
    threads: Option<i64>,
) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let threads = core::check_threads(threads).py()?;
    let v = array::<f64>(V, "V", 2, "(n, 3)")?;
    let f = array::<i64>(F, "F", 2, "(m, 3)")?;
    check_mesh_shapes(v.shape(), f.shape())?;
    let s = array::<i64>(sources, "sources", 1, "(s,)")?;
    let t = array::<i64>(targets, "targets", 1, "(s,)")?;
    let (vs, fs, ss, tts) = (slice(&v), slice(&f), slice(&s), slice(&t));
    let d = py
        .detach(|| core::pair_geodesic(vs, fs, ss, tts, threads))
        .py()?;
    Ok(PyArray1::from_vec(py, d))
}

/// A mesh's edge graph, built once for many :meth:`distances` calls.
///
/// ``pair_geodesic(V, F, ...)`` builds the same graph on every call (0.3 s at 500k
/// vertices); a shape that measures distances many times keeps one of these.
///
/// Parameters
/// ----------
/// V : (n, 3) float64
/// F : (m, 3) int64
#[pyclass(module = "hkmatch._core", name = "EdgeGraph", frozen)]
struct EdgeGraph {
    inner: core::PairDistances,
}

#[pymethods]
impl EdgeGraph {
    #[new]
    #[allow(non_snake_case)]
    fn new(py: Python<'_>, V: &Bound<'_, PyAny>, F: &Bound<'_, PyAny>) -> PyResult<Self> {
        let v = array::<f64>(V, "V", 2, "(n, 3)")?;
        let f = array::<i64>(F, "F", 2, "(m, 3)")?;
        check_mesh_shapes(v.shape(), f.shape())?;
        let (vs, fs) = (slice(&v), slice(&f));
        let inner = py.detach(|| core::PairDistances::new(vs, fs)).py()?;
        Ok(EdgeGraph { inner })
    }

    /// Number of vertices.
    #[getter]
    fn n_vertices(&self) -> usize {
        self.inner.n_vertices()
    }

    /// Distance from ``sources[r]`` to ``targets[r]`` along the edges, for every ``r``.
    ///
    /// The same values as ``pair_geodesic(V, F, sources, targets)``, bit for bit.
    ///
    /// Parameters
    /// ----------
    /// sources : (s,) int64
    /// targets : (s,) int64
    /// threads : int, optional
    ///
    /// Returns
    /// -------
    /// (s,) float64
    ///     ``inf`` when unreachable.
    #[pyo3(signature = (sources, targets, threads=None))]
    fn distances<'py>(
        &self,
        py: Python<'py>,
        sources: &Bound<'py, PyAny>,
        targets: &Bound<'py, PyAny>,
        threads: Option<i64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let threads = core::check_threads(threads).py()?;
        let s = array::<i64>(sources, "sources", 1, "(s,)")?;
        let t = array::<i64>(targets, "targets", 1, "(s,)")?;
        let (ss, ts) = (slice(&s), slice(&t));
        let inner = &self.inner;
        let d = py.detach(|| inner.distances(ss, ts, threads)).py()?;
        Ok(PyArray1::from_vec(py, d))
    }
}

fn check_mesh_shapes(v: &[usize], f: &[usize]) -> PyResult<()> {
    if v[1] != 3 {
        return Err(PyValueError::new_err(format!(
            "`V` must have shape (n, 3), got {}",
            shape_str(v)
        )));
    }
    if f[1] != 3 {
        return Err(PyValueError::new_err(format!(
            "`F` must have shape (m, 3), got {}",
            shape_str(f)
        )));
    }
    Ok(())
}

/// The three arrays of a compressed sparse matrix (`indptr` (n + 1,) int64, `indices`
/// (nnz,) int64, `data` (nnz,) float64), borrowed; `indptr` must not be empty.
type Compressed<'py> = (
    PyReadonlyArrayDyn<'py, i64>,
    PyReadonlyArrayDyn<'py, i64>,
    PyReadonlyArrayDyn<'py, f64>,
);

fn compressed<'py>(
    indptr: &Bound<'py, PyAny>,
    indices: &Bound<'py, PyAny>,
    data: &Bound<'py, PyAny>,
) -> PyResult<Compressed<'py>> {
    let p = array::<i64>(indptr, "indptr", 1, "(n + 1,)")?;
    let i = array::<i64>(indices, "indices", 1, "(nnz,)")?;
    let d = array::<f64>(data, "data", 1, "(nnz,)")?;
    if p.shape()[0] == 0 {
        return Err(PyValueError::new_err(
            "`indptr` must have n + 1 >= 1 entries, got 0",
        ));
    }
    Ok((p, i, d))
}

/// Borrow `obj` as a writeable C-contiguous float64 array of shape `(r, n)`, else `ValueError`.
fn block_mut<'py>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    n: usize,
) -> PyResult<numpy::PyReadwriteArray2<'py, f64>> {
    let bad = || {
        PyValueError::new_err(format!(
            "`{name}` must be a writeable C-contiguous float64 numpy array of shape (r, {n}), got {}",
            describe(obj)
        ))
    };
    let a = obj.cast::<PyArray2<f64>>().map_err(|_| bad())?;
    if !a.is_c_contiguous() || a.shape()[1] != n {
        return Err(bad());
    }
    a.try_readwrite()
        .map_err(|e| PyValueError::new_err(format!("`{name}` cannot be written: {e}")))
}

/// Borrow `obj` as a C-contiguous float64 array of shape `(r, n)`, else `ValueError`.
fn block<'py>(
    obj: &Bound<'py, PyAny>,
    name: &str,
    n: usize,
    r: usize,
) -> PyResult<PyReadonlyArrayDyn<'py, f64>> {
    let a = array::<f64>(obj, name, 2, &format!("({r}, {n})"))?;
    if a.shape() != [r, n] {
        return Err(PyValueError::new_err(format!(
            "`{name}` must have shape ({r}, {n}), got {}",
            shape_str(a.shape())
        )));
    }
    Ok(a)
}

/// Sparse Cholesky factor of a symmetric positive definite matrix (supernodal), for
/// block solves.
///
/// Parameters
/// ----------
/// indptr : (n + 1,) int64
/// indices : (nnz,) int64
/// data : (nnz,) float64
///     The matrix in compressed sparse column form (scipy's ``csc_matrix`` after
///     ``sum_duplicates()`` and ``sort_indices()``). Only the lower triangle is read.
/// ordering : {"auto", "amd", "nested-dissection"}, optional
///     Fill-reducing order: approximate minimum degree, nested dissection by
///     breadth-first rings (faster to factor and solve on large meshes), or
///     "auto": nested dissection from 30,000 unknowns on.
///
/// Raises
/// ------
/// ValueError
///     Malformed arrays, non-finite values, or a matrix that is not positive definite.
#[pyclass(module = "hkmatch._core", name = "Cholesky", frozen)]
struct Cholesky {
    inner: core::SparseCholesky,
}

#[pymethods]
impl Cholesky {
    #[new]
    #[pyo3(signature = (indptr, indices, data, *, ordering="auto"))]
    fn new(
        py: Python<'_>,
        indptr: &Bound<'_, PyAny>,
        indices: &Bound<'_, PyAny>,
        data: &Bound<'_, PyAny>,
        ordering: &str,
    ) -> PyResult<Self> {
        let ordering = match ordering {
            "auto" => core::Ordering::Auto,
            "amd" => core::Ordering::Amd,
            "nested-dissection" => core::Ordering::NestedDissection,
            other => {
                return Err(PyValueError::new_err(format!(
                    "`ordering` must be \"auto\", \"amd\" or \"nested-dissection\", got {other:?}"
                )))
            }
        };
        let (p, i, d) = compressed(indptr, indices, data)?;
        let (ps, is, ds) = (slice(&p), slice(&i), slice(&d));
        let n = ps.len() - 1;
        let inner = py
            .detach(|| core::SparseCholesky::factor_ordered(n, ps, is, ds, ordering))
            .py()?;
        Ok(Cholesky { inner })
    }

    /// Order ``n`` of the matrix.
    #[getter]
    fn n(&self) -> usize {
        self.inner.n()
    }

    /// Stored values of the factor (its memory in float64 words).
    #[getter]
    fn factor_len(&self) -> usize {
        self.inner.factor_len()
    }

    /// Overwrite ``b`` with ``A⁻¹`` applied to each of its rows.
    ///
    /// Parameters
    /// ----------
    /// b : (r, n) float64, C-contiguous, writeable
    ///     One right-hand side per row (the transpose of a Fortran-ordered (n, r) block).
    /// threads : int, optional
    ///     Rows are solved in fixed chunks in parallel; the result does not depend on it.
    #[pyo3(signature = (b, threads=None))]
    fn solve_in_place(
        &self,
        py: Python<'_>,
        b: &Bound<'_, PyAny>,
        threads: Option<i64>,
    ) -> PyResult<()> {
        let threads = core::check_threads(threads).py()?;
        let n = self.inner.n();
        let mut w = block_mut(b, "b", n)?;
        let r = w.shape()[0];
        let buf = w
            .as_slice_mut()
            .map_err(|_| PyValueError::new_err("`b` is not contiguous"))?;
        let inner = &self.inner;
        py.detach(|| inner.solve_in_place(buf, r, threads)).py()
    }

    /// One fused step of a polynomial filter: ``out = a · A⁻¹ (mass · y1) + b · y1 + c · y0``.
    ///
    /// Parameters
    /// ----------
    /// mass : (n,) float64
    ///     The diagonal of the mass matrix.
    /// y1, y0 : (r, n) float64, C-contiguous
    ///     One vector per row (transposes of Fortran-ordered blocks); ``y0`` may be None.
    /// out : (r, n) float64, C-contiguous, writeable
    /// a, b, c : float
    /// threads : int, optional
    #[pyo3(signature = (mass, y1, y0, out, a, b, c, threads=None))]
    #[allow(clippy::too_many_arguments)]
    fn filter_step(
        &self,
        py: Python<'_>,
        mass: &Bound<'_, PyAny>,
        y1: &Bound<'_, PyAny>,
        y0: Option<&Bound<'_, PyAny>>,
        out: &Bound<'_, PyAny>,
        a: f64,
        b: f64,
        c: f64,
        threads: Option<i64>,
    ) -> PyResult<()> {
        let threads = core::check_threads(threads).py()?;
        let n = self.inner.n();
        let m = array::<f64>(mass, "mass", 1, "(n,)")?;
        let mut w = block_mut(out, "out", n)?;
        let r = w.shape()[0];
        let u = block(y1, "y1", n, r)?;
        let v = match y0 {
            Some(o) if !o.is_none() => Some(block(o, "y0", n, r)?),
            _ => None,
        };
        let (ms, us) = (slice(&m), slice(&u));
        let vs = v.as_ref().map(|v| slice(v));
        let buf = w
            .as_slice_mut()
            .map_err(|_| PyValueError::new_err("`out` is not contiguous"))?;
        let inner = &self.inner;
        py.detach(|| inner.filter_step(ms, us, vs, buf, r, [a, b, c], threads))
            .py()
    }
}

/// ``out = A y`` for a CSR matrix and blocks stored by rows (transposes of Fortran blocks).
///
/// Parameters
/// ----------
/// indptr : (nrows + 1,) int64
/// indices, data : (nnz,) int64, float64
/// ncols : int
///     Columns of ``A``.
/// y : (r, ncols) float64, C-contiguous
/// out : (r, nrows) float64, C-contiguous, writeable
/// threads : int, optional
#[pyfunction]
#[pyo3(signature = (indptr, indices, data, ncols, y, out, threads=None))]
#[allow(clippy::too_many_arguments)]
fn csr_matmul(
    py: Python<'_>,
    indptr: &Bound<'_, PyAny>,
    indices: &Bound<'_, PyAny>,
    data: &Bound<'_, PyAny>,
    ncols: usize,
    y: &Bound<'_, PyAny>,
    out: &Bound<'_, PyAny>,
    threads: Option<i64>,
) -> PyResult<()> {
    let threads = core::check_threads(threads).py()?;
    let (p, i, d) = compressed(indptr, indices, data)?;
    let (ps, is, ds) = (slice(&p), slice(&i), slice(&d));
    let nrows = ps.len() - 1;
    let mut w = block_mut(out, "out", nrows)?;
    let r = w.shape()[0];
    let yv = block(y, "y", ncols, r)?;
    let ys = slice(&yv);
    let buf = w
        .as_slice_mut()
        .map_err(|_| PyValueError::new_err("`out` is not contiguous"))?;
    py.detach(|| core::csr_matmul(nrows, ncols, ps, is, ds, ys, buf, r, threads))
        .py()
}

/// Reduced orientation operators ``Φᵀ M (g ↦ ⟨n × ∇f, ∇g⟩) Φ`` of descriptor columns.
///
/// With the lumped face mass the operator of ``f`` is
/// ``(1/6) Σ_faces u_f ⊗ Σ_c (f(v_{c−1}) − f(v_{c+1})) φ(v_c)``, ``u_f = Σ_c φ(v_c)``.
///
/// Parameters
/// ----------
/// faces : (m, 3) int64
///     Faces wound along their outward normals.
/// evecs : (n, k0) float64
///     Eigenvectors; the first ``k`` columns are the basis.
/// descriptors : (n, d) float64
/// k : int
/// threads : int, optional
///
/// Returns
/// -------
/// (d, k, k) float64
///     The same for any thread count.
#[pyfunction]
#[pyo3(signature = (faces, evecs, descriptors, k, threads=None))]
fn orientation_operators<'py>(
    py: Python<'py>,
    faces: &Bound<'py, PyAny>,
    evecs: &Bound<'py, PyAny>,
    descriptors: &Bound<'py, PyAny>,
    k: usize,
    threads: Option<i64>,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let threads = core::check_threads(threads).py()?;
    let f = array::<i64>(faces, "faces", 2, "(m, 3)")?;
    let ev = array::<f64>(evecs, "evecs", 2, "(n, k0)")?;
    let de = array::<f64>(descriptors, "descriptors", 2, "(n, d)")?;
    if f.shape()[1] != 3 {
        return Err(PyValueError::new_err(format!(
            "`faces` must have shape (m, 3), got {}",
            shape_str(f.shape())
        )));
    }
    let (n, k0) = (ev.shape()[0], ev.shape()[1]);
    if de.shape()[0] != n {
        return Err(PyValueError::new_err(format!(
            "`descriptors` must have one row per eigenvector row ({n}), got shape {}",
            shape_str(de.shape())
        )));
    }
    let d = de.shape()[1];
    let (fs, es, ds) = (slice(&f), slice(&ev), slice(&de));
    let out = py
        .detach(|| core::orientation_operators(fs, es, n, k0, k, ds, d, threads))
        .py()?;
    let arr = Array3::from_shape_vec((d, k, k), out)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(arr.into_pyarray(py))
}

/// Rust core of hkmatch (exact L∞ and L2 search, heat-kernel maps, landmark search, geodesics).
#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(linf_nearest, m)?)?;
    m.add_function(wrap_pyfunction!(l2_nearest, m)?)?;
    m.add_function(wrap_pyfunction!(l2_descend, m)?)?;
    m.add_function(wrap_pyfunction!(l2_groups, m)?)?;
    m.add_function(wrap_pyfunction!(l2_nearest_grouped, m)?)?;
    m.add_function(wrap_pyfunction!(heat_kernel_map, m)?)?;
    m.add_function(wrap_pyfunction!(landmark_energies, m)?)?;
    m.add_function(wrap_pyfunction!(propagate, m)?)?;
    m.add_function(wrap_pyfunction!(pair_geodesic, m)?)?;
    m.add_function(wrap_pyfunction!(csr_matmul, m)?)?;
    m.add_function(wrap_pyfunction!(orientation_operators, m)?)?;
    m.add_class::<Cholesky>()?;
    m.add_class::<EdgeGraph>()?;
    Ok(())
}
