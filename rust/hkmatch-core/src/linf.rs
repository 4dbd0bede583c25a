//! Exact nearest neighbour under the L∞ norm, `dist(q, x) = max_j |q_j - x_j|`.
//!
//! A kd-tree over the data with
//! * points copied into leaf order (contiguous rows) and coordinates permuted so
//!   the dimensions of largest spread come first (early exits happen sooner;
//!   the max over coordinates does not depend on their order, so distances are
//!   bitwise those of the original order);
//! * a tight bounding box per node: the L∞ lower bound is the largest gap
//!   between the query and the box over all dimensions;
//! * splits at the median of the dimension of largest spread;
//! * queries processed in a locality order (their own kd order), in chunks,
//!   each query's search seeded with the distance to the previous query's answer;
//! * leaf scans that stop as soon as a block of coordinates exceeds the current best.
//!
//! Pruning is conservative (a node is skipped only when its bound is strictly
//! larger than the best distance) and ties go to the lowest data index, so the
//! answer is the exact lexicographic minimum of (distance, index): it does not
//! depend on the seed, the chunking or the number of threads.

use rayon::prelude::*;

use crate::error::{check_finite, invalid, Result};

/// Maximum number of points per leaf.
const LEAF_SIZE: usize = 32;
/// Queries per parallel task; each task carries its seed from query to query.
const CHUNK: usize = 128;
const NONE: u32 = u32::MAX;
/// Points sampled to pick the split dimension of large ranges.
const SPREAD_SAMPLE: usize = 1024;

#[derive(Clone, Copy, Debug)]
struct Node {
    start: u32,
    end: u32,
    /// Children ids; `NONE` for a leaf.
    left: u32,
    right: u32,
}

/// A kd-tree for exact L∞ nearest-neighbour queries over `m` points of dimension `d`.
#[derive(Clone, Debug)]
pub struct LinfTree {
    d: usize,
    /// `dims[s]` is the original coordinate stored in slot `s`.
    dims: Vec<usize>,
    /// `m × d`, leaf order, coordinates permuted by `dims`.
    points: Vec<f64>,
    /// Original index of each stored point.
    index: Vec<u32>,
    nodes: Vec<Node>,
    /// Per node `2d` values: `lo[0..d]` then `hi[0..d]` (permuted coordinates).
    boxes: Vec<f64>,
}

#[inline(always)]
fn fmax(a: f64, b: f64) -> f64 {
    if a > b {
        a
    } else {
        b
    }
}

/// `max_j |q_j - x_j|` if it is `<= bound`, else `None` (possibly after an early exit).
#[inline(always)]
fn dist_within(q: &[f64], x: &[f64], bound: f64) -> Option<f64> {
    let mut m = 0.0f64;
    let mut qc = q.chunks_exact(8);
    let mut xc = x.chunks_exact(8);
    for (a, b) in (&mut qc).zip(&mut xc) {
        let mut v = [0.0f64; 8];
        for i in 0..8 {
            v[i] = (a[i] - b[i]).abs();
        }
        let v4 = [
            fmax(v[0], v[4]),
            fmax(v[1], v[5]),
            fmax(v[2], v[6]),
            fmax(v[3], v[7]),
        ];
        let mm = fmax(fmax(v4[0], v4[2]), fmax(v4[1], v4[3]));
        if mm > bound {
            return None;
        }
        m = fmax(m, mm);
    }
    let mut mm = 0.0f64;
    for (a, b) in qc.remainder().iter().zip(xc.remainder()) {
        mm = fmax(mm, (a - b).abs());
    }
    if mm > bound {
        return None;
    }
    Some(fmax(m, mm))
}

/// Full distance (no early exit).
#[inline(always)]
fn dist_full(q: &[f64], x: &[f64]) -> f64 {
    let mut m = 0.0f64;
    for (a, b) in q.iter().zip(x) {
        m = fmax(m, (a - b).abs());
    }
    m
}

/// Lower bound `max_j max(lo_j - q_j, q_j - hi_j, 0)` of the distance from `q`
/// to the box; may stop early (returning a value `> bound`) once it exceeds `bound`.
#[inline(always)]
fn box_lower_bound(q: &[f64], lo: &[f64], hi: &[f64], bound: f64) -> f64 {
    let mut m = 0.0f64;
    let mut qc = q.chunks_exact(8);
    let mut lc = lo.chunks_exact(8);
    let mut hc = hi.chunks_exact(8);
    for ((a, l), h) in (&mut qc).zip(&mut lc).zip(&mut hc) {
        let mut v = [0.0f64; 8];
        for i in 0..8 {
            v[i] = fmax(l[i] - a[i], a[i] - h[i]);
        }
        let v4 = [
            fmax(v[0], v[4]),
            fmax(v[1], v[5]),
            fmax(v[2], v[6]),
            fmax(v[3], v[7]),
        ];
        let mm = fmax(fmax(v4[0], v4[2]), fmax(v4[1], v4[3]));
        m = fmax(m, mm);
        if m > bound {
            return m;
        }
    }
    for ((a, l), h) in qc
        .remainder()
        .iter()
        .zip(lc.remainder())
        .zip(hc.remainder())
    {
        m = fmax(m, fmax(l - a, a - h));
    }
    m
}

/// Reorder `idx` (ids of rows of `rows`, `d` columns) by recursive median splits
/// along the dimension of largest spread: consecutive ids are close in space.
fn kd_order(rows: &[f64], d: usize, idx: &mut [u32], leaf: usize) {
    if idx.len() <= leaf {
        return;
    }
    // For large ranges the split dimension is chosen from a strided sample: it
    // only affects efficiency, never correctness (boxes are computed exactly).
    let (s, spread) = if idx.len() > 4 * SPREAD_SAMPLE {
        let step = idx.len() / SPREAD_SAMPLE;
        let sample: Vec<u32> = idx.iter().step_by(step).copied().collect();
        let (s, spread) = widest_dim(rows, d, &sample);
        if spread > 0.0 {
            (s, spread)
        } else {
            widest_dim(rows, d, idx)
        }
    } else {
        widest_dim(rows, d, idx)
    };
    if spread <= 0.0 {
        return;
    }
    let mid = idx.len() / 2;
    idx.select_nth_unstable_by(mid, |&a, &b| {
        rows[a as usize * d + s]
            .total_cmp(&rows[b as usize * d + s])
            .then(a.cmp(&b))
    });
    let (l, r) = idx.split_at_mut(mid);
    if l.len() > 4096 {
        rayon::join(|| kd_order(rows, d, l, leaf), || kd_order(rows, d, r, leaf));
    } else {
        kd_order(rows, d, l, leaf);
        kd_order(rows, d, r, leaf);
    }
}

/// A locality order of the `m` rows of `rows` (`m × d`): the leaf order of a kd-tree
/// with median splits of the widest dimension, leaves of at most `LEAF_SIZE` rows.
pub(crate) fn locality_order(rows: &[f64], d: usize, m: usize) -> Vec<u32> {
    let mut idx: Vec<u32> = (0..m as u32).collect();
    kd_order(rows, d, &mut idx, LEAF_SIZE);
    idx
}

/// Dimension of largest spread among the rows `idx` (lowest dimension on ties) and the spread.
fn widest_dim(rows: &[f64], d: usize, idx: &[u32]) -> (usize, f64) {
    let (lo, hi) = bbox(rows, d, idx);
    let mut best = (0usize, f64::NEG_INFINITY);
    for j in 0..d {
        let s = hi[j] - lo[j];
        if s > best.1 {
            best = (j, s);
        }
    }
    best
}

/// Coordinates sorted by decreasing spread over the rows `idx` (stable: lowest dim
/// first on ties).
fn spread_order(rows: &[f64], d: usize, idx: &[u32]) -> Vec<usize> {
    let (lo, hi) = bbox(rows, d, idx);
    let mut dims: Vec<usize> = (0..d).collect();
    dims.sort_by(|&a, &b| (hi[b] - lo[b]).total_cmp(&(hi[a] - lo[a])).then(a.cmp(&b)));
    dims
}

fn bbox(rows: &[f64], d: usize, idx: &[u32]) -> (Vec<f64>, Vec<f64>) {
    let mut lo = vec![f64::INFINITY; d];
    let mut hi = vec![f64::NEG_INFINITY; d];
    for &i in idx {
        let r = &rows[i as usize * d..(i as usize + 1) * d];
        for j in 0..d {
            lo[j] = lo[j].min(r[j]);
            hi[j] = hi[j].max(r[j]);
        }
    }
    (lo, hi)
}

/// Check a row-major `rows` array of dimension `d`: non-empty, whole rows, finite.
pub(crate) fn check_points(name: &'static str, rows: &[f64], d: usize) -> Result<usize> {
    if d == 0 {
        return Err(invalid(name, "must have at least one column, got d = 0"));
    }
    if !rows.len().is_multiple_of(d) {
        return Err(invalid(
            name,
            format!(
                "has {} values, not a whole number of rows of length {d}",
                rows.len()
            ),
        ));
    }
    let n = rows.len() / d;
    if n == 0 {
        return Err(invalid(name, "is empty (0 rows)"));
    }
    if n >= NONE as usize {
        return Err(invalid(name, format!("has {n} rows, more than 2^32 - 1")));
    }
    check_finite(name, rows)?;
    Ok(n)
}

impl LinfTree {
    /// Build a tree over the `m × d` row-major `data` (must be non-empty and finite;
    /// use [`linf_nearest`] for a validated entry point).
    pub fn new(data: &[f64], d: usize) -> Result<Self> {
        let m = check_points("data", data, d)?;
        Ok(Self::new_unchecked(data, d, m))
    }

    /// No nodes or points yet: room for a tree of `m` points, coordinates in `dims` order.
    fn empty(d: usize, dims: Vec<usize>, m: usize) -> Self {
        LinfTree {
            d,
            dims,
            points: Vec::new(),
            index: Vec::new(),
            nodes: Vec::with_capacity(2 * m / LEAF_SIZE + 2),
            boxes: Vec::with_capacity((2 * m / LEAF_SIZE + 2) * 2 * d),
        }
    }

    /// A tree over points given in leaf order: row `r` of the `m × d` row-major `rows`
    /// is point `index[r]`, and nearby rows are nearby points (e.g. rows gathered in
    /// [`locality_order`] of other coordinates of the same points).  No median
    /// selection and no copy: the rows become the tree's storage (their coordinates
    /// permuted in place), nodes halve the row range.  Queries are exact for any
    /// order (every box is the tight box of its points); the order only decides how
    /// well they prune.  [`LinfTree::into_storage`] gives the buffer back.
    pub(crate) fn from_leaf_rows(mut rows: Vec<f64>, d: usize, index: Vec<u32>) -> Self {
        let m = index.len();
        debug_assert_eq!(rows.len(), m * d);
        let pos: Vec<u32> = (0..m as u32).collect();
        let dims = spread_order(&rows, d, &pos);
        rows.par_chunks_mut(d).for_each_init(
            || vec![0.0f64; d],
            |tmp, r| {
                tmp.copy_from_slice(r);
                for (o, &j) in r.iter_mut().zip(&dims) {
                    *o = tmp[j];
                }
            },
        );
        let mut tree = Self::empty(d, dims, m);
        tree.build_nodes(&rows, &pos, 0);
        tree.points = rows;
        tree.index = index;
        tree
    }

    /// The tree's point storage (`m × d`), for reuse as a buffer.
    pub(crate) fn into_storage(self) -> Vec<f64> {
        self.points
    }

    pub(crate) fn new_unchecked(data: &[f64], d: usize, m: usize) -> Self {
        let mut idx: Vec<u32> = (0..m as u32).collect();
        let dims = spread_order(data, d, &idx);
        let permuted: Vec<f64> = data
            .par_chunks(d)
            .flat_map_iter(|r| dims.iter().map(move |&j| r[j]))
            .collect();
        let mut tree = Self::empty(d, dims, m);
        kd_order(&permuted, d, &mut idx, LEAF_SIZE);
        // `kd_order` and the node structure below use the same rule (median split of
        // the widest dimension until <= LEAF_SIZE), so nodes are contiguous ranges.
        tree.build_nodes(&permuted, &idx, 0);
        tree.points = idx
            .iter()
            .flat_map(|&i| {
                permuted[i as usize * d..(i as usize + 1) * d]
                    .iter()
                    .copied()
            })
            .collect();
        tree.index = idx;
        tree
    }

    /// Create nodes for the already-ordered range `idx` starting at `offset`
    /// (pre-order, root = 0). Any split gives correct bounds (each box is the
    /// tight box of its own points); splitting at the middle of the `kd_order`
    /// sequence reproduces its median splits, which is what makes them tight.
    /// Leaf boxes come from the points, inner boxes are unions of their children.
    fn build_nodes(&mut self, rows: &[f64], idx: &[u32], offset: usize) -> u32 {
        let d = self.d;
        let id = self.nodes.len() as u32;
        self.nodes.push(Node {
            start: offset as u32,
            end: (offset + idx.len()) as u32,
            left: NONE,
            right: NONE,
        });
        let b0 = self.boxes.len();
        if idx.len() <= LEAF_SIZE {
            let (lo, hi) = bbox(rows, d, idx);
            self.boxes.extend_from_slice(&lo);
            self.boxes.extend_from_slice(&hi);
            return id;
        }
        self.boxes.resize(b0 + 2 * d, 0.0);
        let mid = idx.len() / 2;
        let left = self.build_nodes(rows, &idx[..mid], offset);
        let right = self.build_nodes(rows, &idx[mid..], offset + mid);
        self.nodes[id as usize].left = left;
        self.nodes[id as usize].right = right;
        let (l0, r0) = (left as usize * 2 * d, right as usize * 2 * d);
        for j in 0..d {
            self.boxes[b0 + j] = self.boxes[l0 + j].min(self.boxes[r0 + j]);
            self.boxes[b0 + d + j] = self.boxes[l0 + d + j].max(self.boxes[r0 + d + j]);
        }
        id
    }

    /// Dimension of the points.
    pub fn dim(&self) -> usize {
        self.d
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether the tree holds no points (never true for a built tree).
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    #[inline(always)]
    fn node_lb(&self, n: u32, q: &[f64], bound: f64) -> f64 {
        let d = self.d;
        let b = &self.boxes[n as usize * 2 * d..(n as usize + 1) * 2 * d];
        box_lower_bound(q, &b[..d], &b[d..], bound)
    }

    /// Nearest stored position to `q` (permuted coordinates), starting from the
    /// candidate stored position `seed` (or none).
    fn search(&self, q: &[f64], seed: u32, stack: &mut Vec<(u32, f64)>) -> (u32, f64) {
        let d = self.d;
        let (mut best_pos, mut best) = if seed == NONE {
            (NONE, f64::INFINITY)
        } else {
            let s = seed as usize;
            (seed, dist_full(q, &self.points[s * d..(s + 1) * d]))
        };
        stack.clear();
        let root_lb = self.node_lb(0, q, best);
        if root_lb <= best {
            stack.push((0, root_lb));
        }
        while let Some((n, lb)) = stack.pop() {
            if lb > best {
                continue;
            }
            let node = self.nodes[n as usize];
            if node.left == NONE {
                for p in node.start as usize..node.end as usize {
                    if let Some(dist) = dist_within(q, &self.points[p * d..(p + 1) * d], best) {
                        if dist < best || self.index[p] < self.index[best_pos as usize] {
                            best = dist;
                            best_pos = p as u32;
                        }
                    }
                }
            } else {
                let lbl = self.node_lb(node.left, q, best);
                let lbr = self.node_lb(node.right, q, best);
                let (near, lbn, far, lbf) = if lbl <= lbr {
                    (node.left, lbl, node.right, lbr)
                } else {
                    (node.right, lbr, node.left, lbl)
                };
                if lbf <= best {
                    stack.push((far, lbf));
                }
                if lbn <= best {
                    stack.push((near, lbn));
                }
            }
        }
        (best_pos, best)
    }

    /// Nearest neighbour of every row of the `n × d` row-major `queries`
    /// (finite, validated by the caller): original data indices and distances.
    /// Runs in the current rayon pool.
    pub fn query(&self, queries: &[f64]) -> (Vec<i64>, Vec<f64>) {
        let d = self.d;
        let nq = queries.len() / d;
        let qp: Vec<f64> = queries
            .par_chunks(d)
            .flat_map_iter(|r| self.dims.iter().map(move |&j| r[j]))
            .collect();
        let mut order: Vec<u32> = (0..nq as u32).collect();
        kd_order(&qp, d, &mut order, 8);
        let found: Vec<(u32, f64)> = order
            .par_chunks(CHUNK)
            .flat_map_iter(|chunk| {
                let mut stack = Vec::with_capacity(64);
                let mut prev = NONE;
                chunk
                    .iter()
                    .map(|&qi| {
                        let q = &qp[qi as usize * d..(qi as usize + 1) * d];
                        let (pos, dist) = self.search(q, prev, &mut stack);
                        prev = pos;
                        (pos, dist)
                    })
                    .collect::<Vec<_>>()
            })
            .collect();
        let mut idx = vec![0i64; nq];
        let mut dist = vec![0f64; nq];
        for (&qi, &(pos, dd)) in order.iter().zip(&found) {
            idx[qi as usize] = self.index[pos as usize] as i64;
            dist[qi as usize] = dd;
        }
        (idx, dist)
    }
}

/// Exact L∞ nearest neighbour of each row of `query` (`n × d`) among the rows of
/// `data` (`m × d`), both row-major.
///
/// With `weights` (`d` positive finite values) the distance is
/// `max_j |w_j q_j - w_j x_j|` (coordinates are pre-scaled by `w`).
/// Ties go to the lowest data index. `threads`: `None` = rayon's global pool.
pub fn linf_nearest(
    query: &[f64],
    data: &[f64],
    d: usize,
    weights: Option<&[f64]>,
    threads: Option<usize>,
) -> Result<(Vec<i64>, Vec<f64>)> {
    check_points("query", query, d)?;
    let m = check_points("data", data, d)?;
    if let Some(w) = weights {
        if w.len() != d {
            return Err(invalid(
                "weights",
                format!("must have one value per column (d = {d}), got {}", w.len()),
            ));
        }
        if let Some(j) = w.iter().position(|&x| !(x.is_finite() && x > 0.0)) {
            return Err(invalid(
                "weights",
                format!("must be positive and finite, but weights[{j}] = {}", w[j]),
            ));
        }
    }
    crate::pool::run_in_pool(threads, || {
        let scale = |x: &[f64], w: &[f64]| -> Vec<f64> {
            x.par_chunks(d)
                .flat_map_iter(|r| r.iter().zip(w).map(|(a, b)| a * b))
                .collect()
        };
        let (q, x);
        let (qs, xs): (&[f64], &[f64]) = match weights {
            Some(w) => {
                q = scale(query, w);
                x = scale(data, w);
                check_finite("query", &q)?;
                check_finite("data", &x)?;
                (&q, &x)
            }
            None => (query, data),
        };
        let tree = LinfTree::new_unchecked(xs, d, m);
        Ok(tree.query(qs))
    })
}
