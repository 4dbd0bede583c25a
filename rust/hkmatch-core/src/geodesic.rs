//! Shortest paths along mesh edges between vertex pairs (early-stopping Dijkstra).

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

    /// The same graph with its vertices numbered in breadth-first order, and the new id
    /// of every old one (`rank[old] = new`).
    ///
    /// Each component is searched from its lowest old id, neighbours in ascending old
    /// id, components in the order of their lowest ids. Vertices close along the
    /// surface get close ids, so a Dijkstra reads its distances and rows from nearby
    /// memory whatever order the mesh came in: on a 500k-vertex mesh stored in random
    /// order 64 runs took 5.0 s, 1.9 s in its own local order. Every edge keeps its
    /// length (the same f64), so the distances are the same bits.
    pub fn in_breadth_first_order(&self) -> (EdgeGraph, Vec<u32>) {
        let n = self.n_vertices();
        let mut rank = vec![u32::MAX; n];
        let mut order: Vec<u32> = Vec::with_capacity(n);
        for root in 0..n {
            if rank[root] != u32::MAX {
                continue;
            }
            rank[root] = order.len() as u32;
            order.push(root as u32);
            let mut head = order.len() - 1;
            while head < order.len() {
                let u = order[head] as usize;
                head += 1;
                for &w in &self.targets[self.offsets[u]..self.offsets[u + 1]] {
                    if rank[w as usize] == u32::MAX {
                        rank[w as usize] = order.len() as u32;
                        order.push(w);
                    }
                }
            }
        }
        let mut offsets = Vec::with_capacity(n + 1);
        offsets.push(0usize);
        let mut targets = Vec::with_capacity(self.targets.len());
        let mut lengths = Vec::with_capacity(self.lengths.len());
        let mut row: Vec<(u32, f64)> = Vec::new();
        for &old in &order {
            let old = old as usize;
            row.clear();
            row.extend(
                (self.offsets[old]..self.offsets[old + 1])
                    .map(|e| (rank[self.targets[e] as usize], self.lengths[e])),
            );
            row.sort_unstable_by_key(|&(t, _)| t);
            for &(t, l) in &row {
                targets.push(t);
                lengths.push(l);
            }
            offsets.push(targets.len());
        }
        (
            EdgeGraph {
                offsets,
                targets,
                lengths,
            },
            rank,
        )
    }

    /// Hint the cache to fetch `dist` of the neighbours of `w`.
    #[inline]
    fn prefetch_dist_of_neighbours(&self, w: usize, dist: &[f64]) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            for &t in &self.targets[self.offsets[w]..self.offsets[w + 1]] {
                // SAFETY: prefetching is a hint that never faults.
                #[allow(unused_unsafe)]
                unsafe {
                    _mm_prefetch(
                        dist.as_ptr().wrapping_add(t as usize) as *const i8,
                        _MM_HINT_T0,
                    );
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = (w, dist);
    }

    /// Hint the cache to fetch the adjacency row of `v` (targets and lengths).
    #[inline]
    fn prefetch_row(&self, v: usize) {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let (a, b) = (self.offsets[v], self.offsets[v + 1]);
            if a < b {
                let t = self.targets.as_ptr().wrapping_add(a) as *const i8;
                let l = self.lengths.as_ptr().wrapping_add(a) as *const i8;
                let l_end = self.lengths.as_ptr().wrapping_add(b - 1) as *const i8;
                // SAFETY: prefetching is a hint that never faults; all pointers are in bounds.
                #[allow(unused_unsafe)]
                unsafe {
                    _mm_prefetch(t, _MM_HINT_T0);
                    _mm_prefetch(l, _MM_HINT_T0);
                    _mm_prefetch(l_end, _MM_HINT_T0);
                }
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = v;
    }
}

/// Heap slot of a vertex that is not in the heap.
const NOT_IN_HEAP: u32 = u32::MAX;
/// Arity of the indexed heap (measured on a 500k-vertex mesh: 8 is ~8% faster than 4,
/// 2 is ~40% slower).
const ARITY: usize = 8;

/// Indexed `ARITY`-ary min-heap on `(distance, vertex)` with decrease-key: one slot per
/// vertex at most, so no stale duplicates as in a lazy-deletion heap.
struct IndexedHeap {
    items: Vec<(f64, u32)>,
    /// `pos[v]` = slot of `v` in `items`, or `NOT_IN_HEAP`.
    pos: Vec<u32>,
}

impl IndexedHeap {
    fn new(n: usize) -> Self {
        IndexedHeap {
            items: Vec::new(),
            pos: vec![NOT_IN_HEAP; n],
        }
    }

    /// Empty the heap (leaving every `pos` at `NOT_IN_HEAP`).
    fn clear(&mut self) {
        for &(_, v) in &self.items {
            self.pos[v as usize] = NOT_IN_HEAP;
        }
        self.items.clear();
    }

    /// Insert `v` with key `d`, or lower its key to `d` (`d` must not exceed its key).
    #[inline]
    fn push_or_decrease(&mut self, v: u32, d: f64) {
        let i = match self.pos[v as usize] {
            NOT_IN_HEAP => {
                self.items.push((d, v));
                self.items.len() - 1
            }
            i => i as usize,
        };
        self.sift_up(i, (d, v));
    }

    /// Remove and return the item of least key.
    #[inline]
    fn pop(&mut self) -> Option<(f64, u32)> {
        let last = self.items.pop()?;
        let top = if self.items.is_empty() {
            last
        } else {
            let top = self.items[0];
            self.sift_down(last);
            top
        };
        self.pos[top.1 as usize] = NOT_IN_HEAP;
        Some(top)
    }

    #[inline]
    fn sift_up(&mut self, mut i: usize, it: (f64, u32)) {
        while i > 0 {
            let p = (i - 1) / ARITY;
            let q = self.items[p];
            if it.0 < q.0 {
                self.place(i, q);
                i = p;
            } else {
                break;
            }
        }
        self.place(i, it);
    }

    /// Put `it` in slot `i` and record where it is.
    #[inline(always)]
    fn place(&mut self, i: usize, it: (f64, u32)) {
        self.items[i] = it;
        self.pos[it.1 as usize] = i as u32;
    }

    /// Place `it` at the root and sift it down.
    #[inline]
    fn sift_down(&mut self, it: (f64, u32)) {
        let len = self.items.len();
        let mut i = 0;
        loop {
            let c = ARITY * i + 1;
            if c >= len {
                break;
            }
            let end = (c + ARITY).min(len);
            let mut m = c;
            let mut mk = self.items[c].0;
            for k in c + 1..end {
                let kk = self.items[k].0;
                if kk < mk {
                    m = k;
                    mk = kk;
                }
            }
            if mk < it.0 {
                self.place(i, self.items[m]);
                i = m;
            } else {
                break;
            }
        }
        self.place(i, it);
    }
}

/// Reusable per-thread Dijkstra state.
struct Scratch {
    dist: Vec<f64>,
    touched: Vec<u32>,
    heap: IndexedHeap,
    /// `wanted[v]`: `v` is a target not settled yet (all `false` between runs).
    wanted: Vec<bool>,
}

impl Scratch {
    fn new(n: usize) -> Self {
        Scratch {
            dist: vec![f64::INFINITY; n],
            touched: Vec::new(),
            heap: IndexedHeap::new(n),
            wanted: vec![false; n],
        }
    }
}

/// Dijkstra from `src` until every vertex of `wanted` is settled; distances in `out`
/// (parallel to `wanted`; `inf` if unreachable).
///
/// A vertex's distance is the least `dist[u] + len(u, v)` over the vertices `u` settled
/// before it, the same f64 sums whatever the heap or the order among equal keys, so
/// the distances do not depend on them (see the test against the lazy-deletion oracle).
fn dijkstra_until(g: &EdgeGraph, src: usize, wanted: &[usize], out: &mut [f64], s: &mut Scratch) {
    for &t in &s.touched {
        s.dist[t as usize] = f64::INFINITY;
    }
    s.touched.clear();
    s.heap.clear();
    // Number of distinct wanted vertices not yet settled.
    let mut remaining = 0usize;
    for &t in wanted {
        if !s.wanted[t] {
            s.wanted[t] = true;
            remaining += 1;
        }
    }
    s.dist[src] = 0.0;
    s.touched.push(src as u32);
    s.heap.push_or_decrease(src as u32, 0.0);
    while let Some((du, u)) = s.heap.pop() {
        let u = u as usize;
        if s.wanted[u] {
            s.wanted[u] = false;
            remaining -= 1;
            if remaining == 0 {
                break;
            }
        }
        // The next vertex to settle is most likely the new top: fetch the distances
        // its relaxations will read while `u`'s are done.
        if let Some(&(_, w)) = s.heap.items.first() {
            g.prefetch_dist_of_neighbours(w as usize, &s.dist);
        }
        for e in g.offsets[u]..g.offsets[u + 1] {
            let v = g.targets[e] as usize;
            let nd = du + g.lengths[e];
            // Never true for a settled `v` (its distance is <= du <= nd).
            if nd < s.dist[v] {
                if s.dist[v] == f64::INFINITY {
                    s.touched.push(v as u32);
                    // `v` is settled some front-width of pops from now: fetch its
                    // adjacency row meanwhile (each row is read once per run, and the
                    // graph is larger than the cache, so these reads would all miss).
                    g.prefetch_row(v);
                }
                s.dist[v] = nd;
                s.heap.push_or_decrease(v as u32, nd);
            }
        }
    }
    for &t in wanted {
        s.wanted[t] = false;
    }
    for (o, &t) in out.iter_mut().zip(wanted) {
        *o = s.dist[t];
    }
}

/// A mesh's edge graph in breadth-first order, kept for many [`PairDistances::distances`]
/// calls: building it is a fixed cost per mesh (0.3 s at 500k vertices, a fifth of
/// 64 early-stopping Dijkstra runs there), paid once instead of once per call.
#[derive(Clone, Debug)]
pub struct PairDistances {
    graph: EdgeGraph,
    /// `rank[old] = new` vertex id in the breadth-first order.
    rank: Vec<u32>,
}

impl PairDistances {
    /// The graph of `V` (`n × 3` row-major, finite) and `F` (`m × 3` row-major ids).
    pub fn new(v: &[f64], f: &[i64]) -> Result<Self> {
        let (graph, rank) = EdgeGraph::new(v, f)?.in_breadth_first_order();
        Ok(PairDistances { graph, rank })
    }

    /// Number of vertices.
    pub fn n_vertices(&self) -> usize {
        self.graph.n_vertices()
    }

    /// Edge-graph shortest-path distance from `sources[r]` to `targets[r]` for every
    /// `r`: one Dijkstra per distinct source, stopped once all its targets are
    /// settled; parallel over distinct sources. `inf` where unreachable. The same bits
    /// as [`pair_geodesic`] on the same mesh, for any `threads`.
    pub fn distances(
        &self,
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
        let (g, rank) = (&self.graph, &self.rank);
        let n = g.n_vertices();
        let renumber =
            |ids: Vec<usize>| -> Vec<usize> { ids.into_iter().map(|i| rank[i] as usize).collect() };
        let s = renumber(check_ids("sources", sources, n, "the mesh")?);
        let t = renumber(check_ids("targets", targets, n, "the mesh")?);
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
                        dijkstra_until(g, *src, &wanted, &mut out, scratch);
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
}

/// Edge-graph shortest-path distance from `sources[r]` to `targets[r]` for every `r`.
///
/// One Dijkstra per distinct source, stopped once all its targets are settled;
/// parallel over distinct sources. `inf` where unreachable. Builds the graph for
/// this call ([`PairDistances`] keeps it for many).
pub fn pair_geodesic(
    v: &[f64],
    f: &[i64],
    sources: &[i64],
    targets: &[i64],
    threads: Option<usize>,
) -> Result<Vec<f64>> {
    PairDistances::new(v, f)?.distances(sources, targets, threads)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cmp::Ordering;
    use std::collections::BinaryHeap;

    /// The former implementation (lazy-deletion binary heap, `binary_search` per pop),
    /// kept as the oracle.
    #[derive(Clone, Copy, PartialEq)]
    struct Item(f64, u32);
    impl Eq for Item {}
    impl Ord for Item {
        fn cmp(&self, o: &Self) -> Ordering {
            o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
        }
    }
    impl PartialOrd for Item {
        fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
            Some(self.cmp(o))
        }
    }

    fn reference_until(g: &EdgeGraph, src: usize, wanted: &[usize]) -> Vec<f64> {
        let mut dist = vec![f64::INFINITY; g.n_vertices()];
        let mut heap = BinaryHeap::new();
        let mut pending: Vec<usize> = wanted.to_vec();
        pending.sort_unstable();
        pending.dedup();
        let mut remaining = pending.len();
        dist[src] = 0.0;
        heap.push(Item(0.0, src as u32));
        while let Some(Item(du, u)) = heap.pop() {
            let u = u as usize;
            if du > dist[u] {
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
                if nd < dist[v] {
                    dist[v] = nd;
                    heap.push(Item(nd, v as u32));
                }
            }
        }
        wanted.iter().map(|&t| dist[t]).collect()
    }

    /// Oracle of `pair_geodesic`: one reference run per pair.
    fn reference_pairs(v: &[f64], f: &[i64], s: &[i64], t: &[i64]) -> Vec<f64> {
        let g = EdgeGraph::new(v, f).unwrap();
        s.iter()
            .zip(t)
            .map(|(&a, &b)| reference_until(&g, a as usize, &[b as usize])[0])
            .collect()
    }

    /// xorshift64*: deterministic test randomness without a dependency.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next() % n as u64) as usize
        }
        fn unit(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// Append a `w × h` grid (unit spacing, so many equal edge lengths and tied
    /// distances unless `jitter > 0`) at offset `x0`, with diagonals in random directions.
    fn add_grid(
        v: &mut Vec<f64>,
        f: &mut Vec<i64>,
        w: usize,
        h: usize,
        x0: f64,
        jitter: f64,
        rng: &mut Rng,
    ) {
        let base = (v.len() / 3) as i64;
        for y in 0..h {
            for x in 0..w {
                v.push(x0 + x as f64 + jitter * (rng.unit() - 0.5));
                v.push(y as f64 + jitter * (rng.unit() - 0.5));
                v.push(jitter * (rng.unit() - 0.5));
            }
        }
        let id = |x: usize, y: usize| base + (y * w + x) as i64;
        for y in 0..h - 1 {
            for x in 0..w - 1 {
                let (a, b, c, d) = (id(x, y), id(x + 1, y), id(x + 1, y + 1), id(x, y + 1));
                if rng.below(2) == 0 {
                    f.extend_from_slice(&[a, b, c, a, c, d]);
                } else {
                    f.extend_from_slice(&[a, b, d, b, c, d]);
                }
            }
        }
    }

    /// Random pairs (duplicate sources, duplicate targets, source = target) over `n` vertices.
    fn random_pairs(n: usize, m: usize, rng: &mut Rng) -> (Vec<i64>, Vec<i64>) {
        let pool: Vec<i64> = (0..(m / 3).max(2)).map(|_| rng.below(n) as i64).collect();
        let mut s = Vec::new();
        let mut t = Vec::new();
        for _ in 0..m {
            let a = pool[rng.below(pool.len())];
            let b = match rng.below(4) {
                0 => a,
                1 => pool[rng.below(pool.len())],
                _ => rng.below(n) as i64,
            };
            s.push(a);
            t.push(b);
        }
        (s, t)
    }

    fn check(v: &[f64], f: &[i64], s: &[i64], t: &[i64]) {
        let want = reference_pairs(v, f, s, t);
        for threads in [None, Some(1), Some(2), Some(3), Some(5)] {
            let got = pair_geodesic(v, f, s, t, threads).unwrap();
            assert_eq!(got.len(), want.len());
            for (r, (a, b)) in got.iter().zip(&want).enumerate() {
                assert_eq!(
                    a.to_bits(),
                    b.to_bits(),
                    "pair {r} ({}, {}), threads {threads:?}",
                    s[r],
                    t[r]
                );
            }
        }
    }

    #[test]
    fn indexed_heap_matches_lazy_oracle_on_grids_with_ties_and_components() {
        let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
        for (case, jitter) in [0.0, 0.0, 0.3, 1e-9].into_iter().enumerate() {
            let mut v = Vec::new();
            let mut f = Vec::new();
            add_grid(&mut v, &mut f, 23 + case, 17, 0.0, jitter, &mut rng);
            add_grid(&mut v, &mut f, 9, 11, 100.0, jitter, &mut rng);
            // Isolated vertices (unreachable from everything else).
            v.extend_from_slice(&[-5.0, -5.0, 0.0, 7.0, -3.0, 1.0]);
            let n = v.len() / 3;
            let (s, t) = random_pairs(n, 200, &mut rng);
            check(&v, &f, &s, &t);
            let got = pair_geodesic(
                &v,
                &f,
                &[0, 0, (n - 1) as i64],
                &[(n - 1) as i64, 0, (n - 1) as i64],
                Some(2),
            )
            .unwrap();
            assert_eq!(got, vec![f64::INFINITY, 0.0, 0.0]);
        }
    }

    #[test]
    fn indexed_heap_matches_lazy_oracle_on_random_meshes() {
        let mut rng = Rng(12345);
        for case in 0..6 {
            let n = 50 + 40 * case;
            let v: Vec<f64> = (0..3 * n)
                .map(|_| (rng.below(4) as f64) * 0.5 + if case % 2 == 0 { 0.0 } else { rng.unit() })
                .collect();
            // Random triangles (degenerate ones included) among a few clusters of ids.
            let clusters = 1 + case % 3;
            let mut f = Vec::new();
            for _ in 0..n {
                let c = rng.below(clusters);
                let lo = c * n / clusters;
                let hi = (c + 1) * n / clusters;
                for _ in 0..3 {
                    f.push((lo + rng.below(hi - lo)) as i64);
                }
            }
            let (s, t) = random_pairs(n, 150, &mut rng);
            check(&v, &f, &s, &t);
        }
    }

    #[test]
    fn breadth_first_numbering_keeps_every_distance_bit_for_bit() {
        // A grid with tied distances and a second component, its vertices shuffled:
        // the renumbered graph is the same graph, and the distances are the same bits
        // whatever order the mesh came in.
        let mut rng = Rng(2024);
        let mut v = Vec::new();
        let mut f = Vec::new();
        add_grid(&mut v, &mut f, 31, 19, 0.0, 0.0, &mut rng);
        add_grid(&mut v, &mut f, 7, 6, 80.0, 0.2, &mut rng);
        v.extend_from_slice(&[-9.0, 4.0, 1.0]);
        let n = v.len() / 3;
        let g = EdgeGraph::new(&v, &f).unwrap();
        let (h, rank) = g.in_breadth_first_order();
        let mut seen = vec![false; n];
        for &r in &rank {
            assert!(!seen[r as usize], "rank is not a permutation");
            seen[r as usize] = true;
        }
        for old in 0..n {
            let new = rank[old] as usize;
            let mut a: Vec<(u32, u64)> = (g.offsets[old]..g.offsets[old + 1])
                .map(|e| (rank[g.targets[e] as usize], g.lengths[e].to_bits()))
                .collect();
            a.sort_unstable();
            let b: Vec<(u32, u64)> = (h.offsets[new]..h.offsets[new + 1])
                .map(|e| (h.targets[e], h.lengths[e].to_bits()))
                .collect();
            assert_eq!(a, b, "row of vertex {old}");
        }
        // shuffle the mesh: vertex `old` becomes `perm[old]`
        let mut perm: Vec<usize> = (0..n).collect();
        for i in (1..n).rev() {
            perm.swap(i, rng.below(i + 1));
        }
        let mut pv = vec![0.0; v.len()];
        for old in 0..n {
            pv[3 * perm[old]..3 * perm[old] + 3].copy_from_slice(&v[3 * old..3 * old + 3]);
        }
        let pf: Vec<i64> = f.iter().map(|&i| perm[i as usize] as i64).collect();
        let (s, t) = random_pairs(n, 300, &mut rng);
        let ps: Vec<i64> = s.iter().map(|&i| perm[i as usize] as i64).collect();
        let pt: Vec<i64> = t.iter().map(|&i| perm[i as usize] as i64).collect();
        let want = reference_pairs(&v, &f, &s, &t);
        for threads in [Some(1), Some(3)] {
            let a = pair_geodesic(&v, &f, &s, &t, threads).unwrap();
            let b = pair_geodesic(&pv, &pf, &ps, &pt, threads).unwrap();
            let bits = |x: &[f64]| x.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a), bits(&want));
            assert_eq!(bits(&b), bits(&want));
        }
        assert!(want.iter().any(|d| d.is_infinite()) && want.iter().any(|d| *d > 10.0));
    }

    #[test]
    fn one_run_many_targets_matches_oracle() {
        // Several targets per run (one `dijkstra_until` per source), reusing the scratch.
        let mut rng = Rng(77);
        let mut v = Vec::new();
        let mut f = Vec::new();
        add_grid(&mut v, &mut f, 30, 30, 0.0, 0.0, &mut rng);
        add_grid(&mut v, &mut f, 5, 5, 50.0, 0.0, &mut rng);
        let g = EdgeGraph::new(&v, &f).unwrap();
        let n = g.n_vertices();
        let mut scratch = Scratch::new(n);
        for _ in 0..40 {
            let src = rng.below(n);
            let k = 1 + rng.below(12);
            let wanted: Vec<usize> = (0..k)
                .map(|_| if rng.below(5) == 0 { src } else { rng.below(n) })
                .collect();
            let mut out = vec![0.0; k];
            dijkstra_until(&g, src, &wanted, &mut out, &mut scratch);
            let want = reference_until(&g, src, &wanted);
            assert_eq!(
                out.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                want.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            );
            assert!(scratch.wanted.iter().all(|&w| !w));
            // Left-over heap items are dropped by the next run; then no slot is stale.
            let mut h = std::mem::replace(&mut scratch.heap, IndexedHeap::new(0));
            for (i, &(_, v)) in h.items.iter().enumerate() {
                assert_eq!(h.pos[v as usize], i as u32);
            }
            h.clear();
            assert!(h.pos.iter().all(|&p| p == NOT_IN_HEAP));
            scratch.heap = h;
        }
    }
}
