use std::time::Instant;

fn read(path: &str) -> Vec<f64> {
    let b = std::fs::read(path).unwrap();
    b.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let d: usize = args[1].parse().unwrap();
    let nq: usize = args
        .get(2)
        .map(|s| s.parse().unwrap())
        .unwrap_or(usize::MAX);
    let q = read(&format!("/tmp/q{d}.bin"));
    let x = read(&format!("/tmp/x{d}.bin"));
    let q = &q[..(nq * d).min(q.len())];
    let t = Instant::now();
    let tree = hkmatch_core::LinfTree::new(&x, d).unwrap();
    let tb = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let (idx, dist) = tree.query(q);
    let tq = t.elapsed().as_secs_f64();
    let s: f64 = dist.iter().sum();
    let mut out = Vec::new();
    for (i, dd) in idx.iter().zip(&dist) {
        out.extend_from_slice(&(*i as f64).to_le_bytes());
        out.extend_from_slice(&dd.to_le_bytes());
    }
    std::fs::write(format!("/tmp/res{d}.bin"), out).unwrap();
    println!(
        "d={d} n={} build {tb:.3}s query {tq:.3}s sumdist {s:.6} idx0 {}",
        q.len() / d,
        idx[0]
    );
}
