//! Timing of the L∞ tree on vectors dumped by benchmarks/bench_linf.py
//! (`/tmp/q{d}.bin`, `/tmp/x{d}.bin`, raw little-endian f64): `bench D [THREADS]`.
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
    let threads: usize = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(1);
    let q = read(&format!("/tmp/q{d}.bin"));
    let x = read(&format!("/tmp/x{d}.bin"));
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    let (mut tb, mut tq) = (f64::INFINITY, f64::INFINITY);
    let mut s = 0.0;
    pool.install(|| {
        for _ in 0..5 {
            let t = Instant::now();
            let tree = hkmatch_core::LinfTree::new(&x, d).unwrap();
            tb = tb.min(t.elapsed().as_secs_f64());
            let t = Instant::now();
            let (_, dist) = tree.query(&q);
            tq = tq.min(t.elapsed().as_secs_f64());
            s = dist.iter().sum();
        }
    });
    println!("d={d} threads={threads} best of 5: build {tb:.3}s query {tq:.3}s sumdist {s:.6}");
}
