//! Shortest paths along mesh edges between vertex pairs (early-stopping Dijkstra).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rayon::prelude::*;

use crate::error::{check_finite, check_ids, invalid, Result};

/// Undirected edge graph of a triangle mesh in CSR form, edge weight = Euclidean length.
#[derive(Clone, Debug)]
pub struct EdgeGraph {
    offsets: Vec<usize>,
    targets: Vec<u32>,
    lengths: Vec<f64>,
}

impl EdgeGraph {
    /// Build from `V` (`n × 3` row-major, finite) and `F` (`m × 3` row-major vertex ids).
    pub fn new(v: &[f64], f: &[i64]) -> Result<Self> {
        if !v.len().is_multiple_of(3) || v.is_empty() {
            return Err(invalid("V", "must have shape (n, 3) with n >= 1"));
        }
        if !f.len().is_multiple_of(3) {
            return Err(invalid("F", "must have shape (m, 3)"));
        }
        check_finite("V", v)?;
        let n = v.len() / 3;
        if n >= u32::MAX as usize {
            return Err(invalid("V", "has more than 2^32 - 1 vertices"));
        }
        let f = check_ids("F", f, n, "`V`")?;
        let edges = |t: &[usize]| [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])];
        let (offsets, mut adj) = crate::graph::undirected(n, |edge| {
            for t in f.chunks_exact(3) {
                for (a, b) in edges(t) {
                    if a != b {
                        edge(a, b);
                    }
                }
            }
        });
        // Sort and deduplicate each neighbour list (shared edges appear twice).
        let mut new_off = vec![0usize; n + 1];
        let mut targets = Vec::with_capacity(adj.len() / 2 + 1);
        for i in 0..n {
            let row = &mut adj[offsets[i]..offsets[i + 1]];
            row.sort_unstable();
            let mut last = u32::MAX;
            for &j in row.iter() {
                if j != last {
                    targets.push(j);
                    last = j;
                }
            }
            new_off[i + 1] = targets.len();
        }
        let mut lengths = vec![0.0f64; targets.len()];
        for i in 0..n {
            for e in new_off[i]..new_off[i + 1] {
                let j = targets[e] as usize;
                let dx = v[3 * i] - v[3 * j];
                let dy = v[3 * i + 1] - v[3 * j + 1];
                let dz = v[3 * i + 2] - v[3 * j + 2];
                lengths[e] = (dx * dx + dy * dy + dz * dz).sqrt();
            }
        }
        Ok(EdgeGraph {
            offsets: new_off,
            targets,
            lengths,
        })
    }

    /// Number of vertices.
    pub fn n_vertices(&self) -> usize {
        self.offsets.len() - 1
    }
}

#[derive(Clone, Copy, PartialEq)]
struct Item(f64, u32);
impl Eq for Item {}
impl Ord for Item {
    fn cmp(&self, o: &Self) -> Ordering {
        // Min-heap on distance, then vertex id.
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}
impl PartialOrd for Item {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

/// Reusable per-thread Dijkstra state.
struct Scratch {
    dist: Vec<f64>,
    touched: Vec<u32>,
    heap: BinaryHeap<Item>,
}

impl Scratch {
    fn new(n: usize) -> Self {
        Scratch {
            dist: vec![f64::INFINITY; n],
            touched: Vec::new(),
            heap: BinaryHeap::new(),
        }
    }
}

/// Dijkstra from `src` until every vertex of `wanted` is settled; distances in `out`
/// (parallel to `wanted`; `inf` if unreachable).
fn dijkstra_until(g: &EdgeGraph, src: usize, wanted: &[usize], out: &mut [f64], s: &mut Scratch) {
    for &t in &s.touched {
        s.dist[t as usize] = f64::INFINITY;
    }
    s.touched.clear();
    s.heap.clear();
    // Number of wanted vertices not yet settled (duplicates counted once by `pending`).
    let mut pending: Vec<usize> = wanted.to_vec();
    pending.sort_unstable();
    pending.dedup();
    let mut remaining = pending.len();
    s.dist[src] = 0.0;
    s.touched.push(src as u32);
    s.heap.push(Item(0.0, src as u32));
    while let Some(Item(du, u)) = s.heap.pop() {
        let u = u as usize;
        if du > s.dist[u] {
            continue;
        }
        if pending.binary_search(&u).is_ok() {
            remaining -= 1;
            if remaining == 0 {
                break;
            }
        }
        for e in g.offsets[u]..g.offsets[u + 1] {
            let v = g.targets[e] as usize;
            let nd = du + g.lengths[e];
            if nd < s.dist[v] {
                if s.dist[v] == f64::INFINITY {
                    s.touched.push(v as u32);
                }
                s.dist[v] = nd;
                s.heap.push(Item(nd, v as u32));
            }
        }
    }
    for (o, &t) in out.iter_mut().zip(wanted) {
        *o = s.dist[t];
    }
}

/// Edge-graph shortest-path distance from `sources[r]` to `targets[r]` for every `r`.
///
/// One Dijkstra per distinct source, stopped once all its targets are settled;
/// parallel over distinct sources. `inf` where unreachable.
pub fn pair_geodesic(
    v: &[f64],
    f: &[i64],
    sources: &[i64],
    targets: &[i64],
    threads: Option<usize>,
) -> Result<Vec<f64>> {
    if sources.len() != targets.len() {
        return Err(invalid(
            "targets",
            format!(
                "must have the same length as `sources` ({}), got {}",
                sources.len(),
                targets.len()
            ),
        ));
    }
    let g = EdgeGraph::new(v, f)?;
    let n = g.n_vertices();
    let s = check_ids("sources", sources, n, "the mesh")?;
    let t = check_ids("targets", targets, n, "the mesh")?;
    // Group pairs by source, in source order.
    let mut order: Vec<usize> = (0..s.len()).collect();
    order.sort_by_key(|&r| (s[r], r));
    let mut groups: Vec<(usize, Vec<usize>)> = Vec::new();
    for &r in &order {
        match groups.last_mut() {
            Some((src, members)) if *src == s[r] => members.push(r),
            _ => groups.push((s[r], vec![r])),
        }
    }
    crate::pool::run_in_pool(threads, || {
        let per: Vec<Vec<f64>> = groups
            .par_iter()
            .map_init(
                || Scratch::new(n),
                |scratch, (src, members)| {
                    let wanted: Vec<usize> = members.iter().map(|&r| t[r]).collect();
                    let mut out = vec![0.0; wanted.len()];
                    dijkstra_until(&g, *src, &wanted, &mut out, scratch);
                    out
                },
            )
            .collect();
        let mut res = vec![0.0; s.len()];
        for ((_, members), d) in groups.iter().zip(per) {
            for (&r, x) in members.iter().zip(d) {
                res[r] = x;
            }
        }
        Ok(res)
    })
}
