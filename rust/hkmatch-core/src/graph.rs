//! Compressed adjacency lists of undirected graphs.

/// Both-direction adjacency in compressed form (`start` n + 1, neighbour ids) of the
/// edges `(a, b)` that `for_each_edge` passes to its argument. It is called twice
/// (count, then fill) and must visit the same edges both times; an edge visited
/// twice appears twice.
pub(crate) fn undirected(
    n: usize,
    for_each_edge: impl Fn(&mut dyn FnMut(usize, usize)),
) -> (Vec<usize>, Vec<u32>) {
    let mut start = vec![0usize; n + 1];
    for_each_edge(&mut |a, b| {
        start[a + 1] += 1;
        start[b + 1] += 1;
    });
    for v in 0..n {
        start[v + 1] += start[v];
    }
    let mut fill = start.clone();
    let mut adj = vec![0u32; start[n]];
    for_each_edge(&mut |a, b| {
        adj[fill[a]] = b as u32;
        fill[a] += 1;
        adj[fill[b]] = a as u32;
        fill[b] += 1;
    });
    (start, adj)
}

#[cfg(test)]
mod tests {
    #[test]
    fn lists_every_edge_both_ways() {
        let edges = [(0usize, 1usize), (1, 2), (0, 2), (2, 3)];
        let (start, adj) = super::undirected(5, |f| {
            for &(a, b) in &edges {
                f(a, b)
            }
        });
        assert_eq!(start, vec![0, 2, 4, 7, 8, 8]);
        assert_eq!(adj, vec![1, 2, 0, 2, 1, 0, 3, 2]);
    }
}
