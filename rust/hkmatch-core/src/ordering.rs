//! Nested-dissection fill-reducing order of a sparse symmetric matrix's graph.
//!
//! A mesh Laplacian's graph is a surface: it has separators of about `√n` vertices.
//! The order splits the graph in two at one level of a breadth-first search from a
//! pseudo-peripheral vertex (a "ring" around the surface: the thinnest of those that
//! leave 30–70 % of the piece on either side), orders both halves the same way, and
//! puts the separator last; pieces of at most [`LEAF`] vertices are
//! ordered by approximate minimum degree. Against approximate minimum degree alone,
//! on the generated 500k-vertex figure's `L + 1e-3 M`, the factor holds 22 % fewer
//! values (35.8 M against 46.2 M) in larger dense blocks: the factorisation takes a
//! third less time and a block solve an eighth less; the fast eigensolver's whole
//! 500k spectrum went 34.1 → 30.0 s (medians of 3). On small meshes the order is
//! not worth its cost (see [`crate::cholesky::ND_MIN`]).
//!
//! The order depends only on the graph and the vertex numbering (no randomness, no
//! threads).

/// Pieces of the dissection with at most this many vertices are not split further.
pub const LEAF: usize = 256;

/// Level of a vertex that the current search has not reached.
const UNSEEN: u32 = u32::MAX;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::amd;
use faer::sparse::SymbolicSparseColMatRef;

/// The symmetric adjacency (both directions, no diagonal) of the lower triangle of a
/// compressed sparse column pattern (`indptr` n + 1, `indices` row ids; validated by
/// the caller). Returns (`start` n + 1, `adj`).
fn adjacency(n: usize, indptr: &[i64], indices: &[i64]) -> (Vec<usize>, Vec<u32>) {
    crate::graph::undirected(n, |edge| {
        for j in 0..n {
            for &i in &indices[indptr[j] as usize..indptr[j + 1] as usize] {
                if i as usize > j {
                    edge(i as usize, j);
                }
            }
        }
    })
}

/// Work space of the dissection: the graph, per-vertex marks and BFS levels.
struct Dissection<'a> {
    start: &'a [usize],
    adj: &'a [u32],
    /// id of the piece a vertex belongs to (vertices outside the current piece differ)
    piece: Vec<u32>,
    /// BFS level within the current piece
    level: Vec<u32>,
    next_id: u32,
}

impl Dissection<'_> {
    fn neighbours(&self, v: usize) -> &[u32] {
        &self.adj[self.start[v]..self.start[v + 1]]
    }

    /// Mark `nodes` as a new piece.
    fn enter(&mut self, nodes: &[u32]) -> u32 {
        self.next_id += 1;
        let id = self.next_id;
        for &v in nodes {
            self.piece[v as usize] = id;
        }
        id
    }

    /// Breadth-first order of the vertices of piece `id` reachable from `root`,
    /// writing their levels; `order` is cleared first.
    fn bfs(&mut self, id: u32, root: u32, order: &mut Vec<u32>) {
        order.clear();
        order.push(root);
        self.level[root as usize] = 0;
        let mut head = 0;
        while head < order.len() {
            let v = order[head] as usize;
            head += 1;
            let lv = self.level[v];
            for k in self.start[v]..self.start[v + 1] {
                let w = self.adj[k] as usize;
                if self.piece[w] == id && self.level[w] == UNSEEN {
                    self.level[w] = lv + 1;
                    order.push(w as u32);
                }
            }
        }
    }

    fn reset_levels(&mut self, nodes: &[u32]) {
        for &v in nodes {
            self.level[v as usize] = UNSEEN;
        }
    }

    /// Approximate-minimum-degree order (faer's) of a small piece's own graph,
    /// appended to `out`.
    fn leaf(&mut self, nodes: &[u32], out: &mut Vec<u32>) {
        let m = nodes.len();
        if m <= 2 {
            out.extend_from_slice(nodes);
            return;
        }
        let id = self.enter(nodes);
        // local numbering through the level array (free outside a search)
        for (l, &v) in nodes.iter().enumerate() {
            self.level[v as usize] = l as u32;
        }
        let mut col_ptr = Vec::with_capacity(m + 1);
        let mut row_idx = Vec::new();
        col_ptr.push(0usize);
        for &v in nodes {
            let start = row_idx.len();
            for &w in self.neighbours(v as usize) {
                if self.piece[w as usize] == id {
                    row_idx.push(self.level[w as usize] as usize);
                }
            }
            row_idx[start..].sort_unstable();
            col_ptr.push(row_idx.len());
        }
        self.reset_levels(nodes);
        let (mut perm, mut inv) = (vec![0usize; m], vec![0usize; m]);
        let sym = SymbolicSparseColMatRef::new_checked(m, m, &col_ptr, None, &row_idx);
        let mut buf = MemBuffer::new(amd::order_scratch::<usize>(m, row_idx.len()));
        let ok = amd::order(
            &mut perm,
            &mut inv,
            sym,
            Default::default(),
            MemStack::new(&mut buf),
        );
        if ok.is_ok() {
            out.extend(perm.iter().map(|&l| nodes[l]));
        } else {
            out.extend_from_slice(nodes);
        }
    }
}

/// Nested-dissection order of the graph of the lower triangle of a compressed
/// sparse column matrix (validated by the caller): `order[i]` is the original index
/// of the `i`-th unknown eliminated.
pub fn nested_dissection(n: usize, indptr: &[i64], indices: &[i64]) -> Vec<usize> {
    let (start, adj) = adjacency(n, indptr, indices);
    let mut d = Dissection {
        start: &start,
        adj: &adj,
        piece: vec![0; n],
        level: vec![UNSEEN; n],
        next_id: 0,
    };
    enum Task {
        Split(Vec<u32>),
        Emit(Vec<u32>),
    }
    let mut out: Vec<u32> = Vec::with_capacity(n);
    let mut stack = vec![Task::Split((0..n as u32).collect())];
    let mut order = Vec::new();
    while let Some(task) = stack.pop() {
        let nodes = match task {
            Task::Emit(sep) => {
                out.extend_from_slice(&sep);
                continue;
            }
            Task::Split(nodes) => nodes,
        };
        if nodes.len() <= LEAF {
            d.leaf(&nodes, &mut out);
            continue;
        }
        let id = d.enter(&nodes);
        d.reset_levels(&nodes);
        d.bfs(id, nodes[0], &mut order);
        if order.len() < nodes.len() {
            // not connected: the component of nodes[0], then the rest
            let reached = order.clone();
            let rest: Vec<u32> = nodes
                .iter()
                .copied()
                .filter(|&v| d.level[v as usize] == UNSEEN)
                .collect();
            stack.push(Task::Split(rest));
            stack.push(Task::Split(reached));
            continue;
        }
        let far = *order.last().unwrap_or(&nodes[0]);
        d.reset_levels(&nodes);
        d.bfs(id, far, &mut order);
        // the level where half of the piece has been reached
        let depth = d.level[*order.last().unwrap_or(&far) as usize] as usize;
        let mut count = vec![0usize; depth + 2];
        for &v in &order {
            count[d.level[v as usize] as usize] += 1;
        }
        // the thinnest ring among those leaving between 30 % and 70 % of the piece
        // before them (the middle one when none is thinner)
        let (mut seen, mut cut, mut best) = (0usize, usize::MAX, usize::MAX);
        let total = nodes.len();
        for (lv, &c) in count.iter().enumerate().take(depth) {
            if 10 * seen >= 3 * total && 10 * (seen + c) <= 7 * total && c < best {
                (cut, best) = (lv, c);
            }
            seen += c;
        }
        if cut == usize::MAX {
            // no ring in the window: the one where half of the piece is reached
            seen = 0;
            cut = 0;
            while cut < depth && 2 * (seen + count[cut]) < total {
                seen += count[cut];
                cut += 1;
            }
        }
        if cut >= depth {
            // a clique-like piece: no ring separates it
            d.leaf(&nodes, &mut out);
            continue;
        }
        let cut = cut as u32;
        // separator: the ring's vertices that touch the next level
        let (mut a, mut b, mut sep) = (Vec::new(), Vec::new(), Vec::new());
        for &v in &nodes {
            let lv = d.level[v as usize];
            if lv < cut {
                a.push(v);
            } else if lv > cut {
                b.push(v);
            } else if d
                .neighbours(v as usize)
                .iter()
                .any(|&w| d.piece[w as usize] == id && d.level[w as usize] == cut + 1)
            {
                sep.push(v);
            } else {
                a.push(v);
            }
        }
        if a.is_empty() || b.is_empty() {
            d.leaf(&nodes, &mut out);
            continue;
        }
        stack.push(Task::Emit(sep));
        stack.push(Task::Split(b));
        stack.push(Task::Split(a));
    }
    out.into_iter().map(|v| v as usize).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lower-triangle CSC pattern of an `r × c` grid graph (4-neighbours, diagonal kept).
    fn grid(r: usize, c: usize) -> (usize, Vec<i64>, Vec<i64>) {
        let n = r * c;
        let (mut indptr, mut indices) = (vec![0i64], Vec::new());
        for j in 0..n {
            indices.push(j as i64);
            if (j % c) + 1 < c {
                indices.push(j as i64 + 1);
            }
            if j + c < n {
                indices.push((j + c) as i64);
            }
            indptr.push(indices.len() as i64);
        }
        (n, indptr, indices)
    }

    #[test]
    fn is_a_permutation_with_the_separator_last() {
        let (n, p, i) = grid(40, 30);
        let order = nested_dissection(n, &p, &i);
        let mut seen = vec![false; n];
        for &v in &order {
            assert!(!seen[v], "vertex {v} twice");
            seen[v] = true;
        }
        assert!(seen.iter().all(|&s| s));
        // the last vertices eliminated are the top separator: one ring of the BFS from
        // a corner, an anti-diagonal of the grid (about min(r, c) vertices)
        let tail = &order[n - 25..];
        let diag: Vec<usize> = tail.iter().map(|&v| v / 30 + v % 30).collect();
        assert!(diag.iter().all(|&d| d == diag[0]), "{diag:?}");
    }

    #[test]
    fn components_and_tiny_graphs() {
        // two disjoint grids, and an isolated vertex
        let (n1, p1, i1) = grid(20, 20);
        let (mut p, mut i) = (p1.clone(), i1.clone());
        let nnz = *p.last().unwrap();
        for j in 0..n1 {
            let (a, b) = (p1[j] as usize, p1[j + 1] as usize);
            i.extend(i1[a..b].iter().map(|&x| x + n1 as i64));
            p.push(nnz + p1[j + 1]);
        }
        i.push(2 * n1 as i64);
        p.push(*p.last().unwrap() + 1);
        let n = 2 * n1 + 1;
        let order = nested_dissection(n, &p, &i);
        let mut sorted = order.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..n).collect::<Vec<_>>());
        assert_eq!(nested_dissection(0, &[0], &[]), Vec::<usize>::new());
        assert_eq!(nested_dissection(1, &[0, 1], &[0]), vec![0]);
    }
}
