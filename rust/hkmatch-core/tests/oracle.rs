//! Oracle tests: every fast path against a slow, obviously-correct version.

use hkmatch_core::*;

/// splitmix64: a tiny deterministic generator (no dependency).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn unif(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.unif().max(1e-300), self.unif());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

fn brute(q: &[f64], x: &[f64], d: usize) -> (Vec<i64>, Vec<f64>) {
    let m = x.len() / d;
    q.chunks(d)
        .map(|qr| {
            let mut best = (f64::INFINITY, 0usize);
            for i in 0..m {
                let dist = qr
                    .iter()
                    .zip(&x[i * d..(i + 1) * d])
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                if dist < best.0 {
                    best = (dist, i);
                }
            }
            (best.1 as i64, best.0)
        })
        .unzip()
}

fn random_points(rng: &mut Rng, n: usize, d: usize, integer: bool) -> Vec<f64> {
    (0..n * d)
        .map(|_| {
            if integer {
                rng.below(4) as f64
            } else {
                rng.normal()
            }
        })
        .collect()
}

#[test]
fn linf_matches_brute_force() {
    let mut rng = Rng(1);
    for &d in &[1usize, 2, 3, 7, 8, 9, 16, 17, 32, 33] {
        for &(m, n) in &[(1usize, 5usize), (5, 40), (31, 50), (200, 300), (2000, 150)] {
            for &integer in &[false, true] {
                let mut x = random_points(&mut rng, m, d, integer);
                // Duplicated rows.
                for _ in 0..m / 10 {
                    let (a, b) = (rng.below(m), rng.below(m));
                    let row: Vec<f64> = x[a * d..(a + 1) * d].to_vec();
                    x[b * d..(b + 1) * d].copy_from_slice(&row);
                }
                let mut q = random_points(&mut rng, n, d, integer);
                // Some queries equal to data points.
                for i in 0..n / 5 {
                    let a = rng.below(m);
                    let row: Vec<f64> = x[a * d..(a + 1) * d].to_vec();
                    q[i * d..(i + 1) * d].copy_from_slice(&row);
                }
                let want = brute(&q, &x, d);
                let got = linf_nearest(&q, &x, d, None, None).unwrap();
                assert_eq!(got, want, "d={d} m={m} n={n} integer={integer}");
            }
        }
    }
}

#[test]
fn linf_all_points_identical() {
    let d = 4;
    let x = vec![1.5; 500 * d];
    let q = vec![0.0, 1.0, 2.0, 3.0, 1.5, 1.5, 1.5, 1.5];
    let (idx, dist) = linf_nearest(&q, &x, d, None, Some(1)).unwrap();
    assert_eq!(idx, vec![0, 0]);
    assert_eq!(dist, vec![1.5, 0.0]);
}

#[test]
fn linf_thread_count_does_not_matter() {
    let mut rng = Rng(7);
    let d = 16;
    let x = random_points(&mut rng, 6_000, d, false);
    let q = random_points(&mut rng, 1_500, d, false);
    let a = linf_nearest(&q, &x, d, None, Some(1)).unwrap();
    let b = linf_nearest(&q, &x, d, None, Some(4)).unwrap();
    let c = linf_nearest(&q, &x, d, None, None).unwrap();
    assert_eq!(a, b);
    assert_eq!(a, c);
}

#[test]
fn linf_weighted() {
    let mut rng = Rng(3);
    let d = 5;
    let x = random_points(&mut rng, 700, d, false);
    let q = random_points(&mut rng, 100, d, false);
    let w: Vec<f64> = (0..d).map(|j| 0.5 + j as f64).collect();
    let scale = |p: &[f64]| -> Vec<f64> {
        p.chunks(d)
            .flat_map(|r| r.iter().zip(&w).map(|(a, b)| a * b))
            .collect()
    };
    let want = brute(&scale(&q), &scale(&x), d);
    let got = linf_nearest(&q, &x, d, Some(&w), None).unwrap();
    assert_eq!(got, want);
}

#[test]
fn linf_errors() {
    let x = vec![0.0; 6];
    let e = linf_nearest(&[], &x, 3, None, None).unwrap_err();
    assert!(e.to_string().contains("`query`"), "{e}");
    let e = linf_nearest(&x, &[], 3, None, None).unwrap_err();
    assert!(e.to_string().contains("`data` is empty"), "{e}");
    let e = linf_nearest(&[0.0, f64::NAN, 0.0], &x, 3, None, None).unwrap_err();
    assert!(e.to_string().contains("`query` must be finite"), "{e}");
    let e = linf_nearest(&x, &x, 3, Some(&[1.0, 0.0, 1.0]), None).unwrap_err();
    assert!(e.to_string().contains("weights[1] = 0"), "{e}");
    let e = linf_nearest(&x, &x, 3, Some(&[1.0]), None).unwrap_err();
    assert!(e.to_string().contains("`weights`"), "{e}");
    let e = linf_nearest(&x, &x, 3, None, Some(0)).unwrap_err();
    assert!(matches!(e, CoreError::Threads(0)));
    assert!(check_threads(Some(-2)).is_err());
    assert_eq!(check_threads(Some(3)), Ok(Some(3)));
}

/// A random "spectrum": n × k normal values, increasing eigenvalues.
fn spectrum(rng: &mut Rng, n: usize, k: usize) -> (Vec<f64>, Vec<f64>) {
    let evecs = (0..n * k)
        .map(|_| rng.normal() / (n as f64).sqrt())
        .collect();
    let evals = (0..k).map(|i| i as f64 * 3.0 + rng.unif()).collect();
    (evecs, evals)
}

#[allow(clippy::too_many_arguments)]
fn naive_hkm(
    evecs: &[f64],
    k: usize,
    kk: usize,
    evals: &[f64],
    times: &[f64],
    lm: &[usize],
    hks: bool,
    rows: &[usize],
) -> Vec<f64> {
    let mut out = Vec::new();
    for &x in rows {
        for &p in lm {
            for &t in times {
                let mut s = 0.0;
                for i in 0..kk {
                    s += (-t * evals[i]).exp() * evecs[p * k + i] * evecs[x * k + i];
                }
                out.push(t * s);
            }
        }
        if hks {
            for &t in times {
                let mut s = 0.0;
                for i in 0..kk {
                    s += (-t * evals[i]).exp() * evecs[x * k + i] * evecs[x * k + i];
                }
                out.push(t * s);
            }
        }
    }
    out
}

fn assert_close(a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs())).max(1e-300);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * scale, "element {i}: {x} vs {y}");
    }
}

#[test]
fn heat_kernel_map_matches_naive() {
    let mut rng = Rng(11);
    let (n, k) = (1300, 9);
    let (evecs, evals) = spectrum(&mut rng, n, k);
    let times = [0.01, 0.1, 0.5];
    let s = Spectrum::new(&evecs, n, k, &evals, ("evecs", "evals")).unwrap();
    for hks in [false, true] {
        let lm = [3i64, 1000, 3];
        let got = heat_kernel_map(&s, &times, &lm, hks, Some(2)).unwrap();
        let rows: Vec<usize> = (0..n).collect();
        let want = naive_hkm(&evecs, k, k, &evals, &times, &[3, 1000, 3], hks, &rows);
        assert_close(&got, &want, 1e-12);
        let one = heat_kernel_map(&s, &times, &lm, hks, Some(1)).unwrap();
        assert_eq!(one, got);
    }
    let hks_only = heat_kernel_map(&s, &times, &[], true, None).unwrap();
    assert_eq!(hks_only.len(), n * times.len());
    let e = heat_kernel_map(&s, &times, &[1300], false, None).unwrap_err();
    assert_eq!(
        e.to_string(),
        "`landmarks` contains vertex id 1300 but the shape has 1300 vertices"
    );
    assert!(heat_kernel_map(&s, &[0.1, -1.0], &[0], false, None).is_err());
    assert!(heat_kernel_map(&s, &times, &[], false, None).is_err());
}

fn naive_energy(
    src: (&[f64], usize, &[f64]),
    tgt: (&[f64], usize, &[f64]),
    times: &[f64],
    pairs: &[(usize, usize)],
    sample: &[usize],
    hks: bool,
) -> f64 {
    let kk = src.1.min(tgt.1);
    let (sl, tl): (Vec<usize>, Vec<usize>) = pairs.iter().copied().unzip();
    let nt = tgt.0.len() / tgt.1;
    let all: Vec<usize> = (0..nt).collect();
    let ps = naive_hkm(src.0, src.1, kk, src.2, times, &sl, hks, sample);
    let pt = naive_hkm(tgt.0, tgt.1, kk, tgt.2, times, &tl, hks, &all);
    let w = ps.len() / sample.len();
    let (_, dist) = brute(&ps, &pt, w);
    dist.iter().map(|d| d * d).sum()
}

/// Flattened `(c, 2, 2)` candidate ids, as `landmark_energies` takes them.
fn flat_pairs(cands: &[[(usize, usize); 2]]) -> Vec<i64> {
    cands
        .iter()
        .flat_map(|c| c.iter().flat_map(|&(p, q)| [p as i64, q as i64]))
        .collect()
}

/// `landmark_energies` of `cands` on `sample`: the same for 1 thread and the default
/// pool, and each within 1e-9 of the naive energy.
fn energies_checked(
    src: (&[f64], usize, &[f64]),
    tgt: (&[f64], usize, &[f64]),
    times: &[f64],
    cands: &[[(usize, usize); 2]],
    sample: &[i64],
    hks: bool,
) -> Vec<f64> {
    let s = Spectrum::new(
        src.0,
        src.0.len() / src.1,
        src.1,
        src.2,
        ("src_evecs", "src_evals"),
    )
    .unwrap();
    let t = Spectrum::new(
        tgt.0,
        tgt.0.len() / tgt.1,
        tgt.1,
        tgt.2,
        ("tgt_evecs", "tgt_evals"),
    )
    .unwrap();
    let flat = flat_pairs(cands);
    let got = landmark_energies(&s, &t, times, &flat, 2, Some(sample), hks, None).unwrap();
    let one = landmark_energies(&s, &t, times, &flat, 2, Some(sample), hks, Some(1)).unwrap();
    assert_eq!(got, one);
    let sample_u: Vec<usize> = sample.iter().map(|&x| x as usize).collect();
    for (r, c) in cands.iter().enumerate() {
        let want = naive_energy(src, tgt, times, c, &sample_u, hks);
        assert!(
            (got[r] - want).abs() <= 1e-9 * want.abs().max(1e-300),
            "{r}: {} {want}",
            got[r]
        );
    }
    got
}

#[test]
fn landmark_energies_and_propagate_match_naive() {
    let mut rng = Rng(5);
    let (ns, k) = (400, 8);
    let (nt, k2) = (350, 10);
    let (es, ls) = spectrum(&mut rng, ns, k);
    let (et, lt) = spectrum(&mut rng, nt, k2);
    let src = Spectrum::new(&es, ns, k, &ls, ("src_evecs", "src_evals")).unwrap();
    let tgt = Spectrum::new(&et, nt, k2, &lt, ("tgt_evecs", "tgt_evals")).unwrap();
    let times = [0.05, 0.2, 1.0, 4.0];
    let sample: Vec<i64> = (0..ns as i64).step_by(7).collect();
    // 6 candidates with 2 landmark pairs; targets repeat so groups are shared.
    let cands: Vec<[(usize, usize); 2]> = vec![
        [(0, 1), (5, 9)],
        [(3, 1), (5, 9)],
        [(7, 2), (8, 9)],
        [(0, 2), (8, 9)],
        [(100, 1), (5, 9)],
        [(399, 349), (0, 0)],
    ];
    let flat = flat_pairs(&cands);
    for hks in [false, true] {
        energies_checked((&es, k, &ls), (&et, k2, &lt), &times, &cands, &sample, hks);
        // All source vertices when sample is None.
        let full = landmark_energies(&src, &tgt, &times, &flat[..4], 2, None, hks, None).unwrap();
        let all: Vec<usize> = (0..ns).collect();
        let want = naive_energy((&es, k, &ls), (&et, k2, &lt), &times, &cands[0], &all, hks);
        assert!((full[0] - want).abs() <= 1e-9 * want);

        let lm = [0i64, 1, 5, 9];
        let (idx, dist) = propagate(&src, &tgt, &times, &lm, hks, None, Some(2)).unwrap();
        let kk = k.min(k2);
        let rows: Vec<usize> = (0..ns).collect();
        let ps = naive_hkm(&es, k, kk, &ls, &times, &[0, 5], hks, &rows);
        let pt = naive_hkm(
            &et,
            k2,
            kk,
            &lt,
            &times,
            &[1, 9],
            hks,
            &(0..nt).collect::<Vec<_>>(),
        );
        let w = ps.len() / ns;
        let (bi, bd) = brute(&ps, &pt, w);
        assert_close(&dist, &bd, 1e-10);
        let agree = idx.iter().zip(&bi).filter(|(a, b)| a == b).count();
        assert!(agree as f64 >= 0.99 * ns as f64);
        let q = [3i64, 0, 399, 3];
        let (qi, qd) = propagate(&src, &tgt, &times, &lm, hks, Some(&q), None).unwrap();
        for (j, &x) in q.iter().enumerate() {
            assert!((qd[j] - dist[x as usize]).abs() <= 1e-12 * dist[x as usize].max(1e-300));
            assert_eq!(qi[j], idx[x as usize]);
        }
    }
    let e = landmark_energies(&src, &tgt, &times, &[0, 350], 1, None, false, None).unwrap_err();
    assert_eq!(
        e.to_string(),
        "`candidates` contains vertex id 350 but the target shape has 350 vertices"
    );
    let e = propagate(&src, &tgt, &times, &[0, 0], false, Some(&[400]), None).unwrap_err();
    assert!(
        e.to_string().contains("`query` contains vertex id 400"),
        "{e}"
    );
    let none = landmark_energies(&src, &tgt, &times, &[], 1, None, false, None).unwrap();
    assert!(none.is_empty());
}

/// A jittered grid of `w × h` vertices, two triangles per cell, plus a separate triangle.
fn grid_mesh(rng: &mut Rng, w: usize, h: usize) -> (Vec<f64>, Vec<i64>) {
    let mut v = Vec::new();
    for y in 0..h {
        for x in 0..w {
            v.extend_from_slice(&[
                x as f64 + 0.3 * rng.unif(),
                y as f64 + 0.3 * rng.unif(),
                0.2 * rng.normal(),
            ]);
        }
    }
    let mut f = Vec::new();
    for y in 0..h - 1 {
        for x in 0..w - 1 {
            let a = (y * w + x) as i64;
            let (b, c, d) = (a + 1, a + w as i64, a + w as i64 + 1);
            f.extend_from_slice(&[a, b, d, a, d, c]);
        }
    }
    let base = (w * h) as i64;
    v.extend_from_slice(&[100.0, 0.0, 0.0, 101.0, 0.0, 0.0, 100.0, 1.0, 0.0]);
    f.extend_from_slice(&[base, base + 1, base + 2]);
    (v, f)
}

fn full_dijkstra(v: &[f64], f: &[i64], src: usize) -> Vec<f64> {
    let n = v.len() / 3;
    let mut adj = vec![Vec::new(); n];
    for t in f.chunks(3) {
        for (a, b) in [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])] {
            let (a, b) = (a as usize, b as usize);
            let l = ((0..3)
                .map(|c| (v[3 * a + c] - v[3 * b + c]).powi(2))
                .sum::<f64>())
            .sqrt();
            adj[a].push((b, l));
            adj[b].push((a, l));
        }
    }
    let mut dist = vec![f64::INFINITY; n];
    let mut done = vec![false; n];
    dist[src] = 0.0;
    for _ in 0..n {
        let Some(u) = (0..n)
            .filter(|&i| !done[i] && dist[i].is_finite())
            .min_by(|&a, &b| dist[a].total_cmp(&dist[b]))
        else {
            break;
        };
        done[u] = true;
        for &(w, l) in &adj[u] {
            dist[w] = dist[w].min(dist[u] + l);
        }
    }
    dist
}

#[test]
fn pair_geodesic_matches_full_dijkstra() {
    let mut rng = Rng(9);
    let (v, f) = grid_mesh(&mut rng, 20, 15);
    let n = v.len() / 3;
    let sources: Vec<i64> = (0..200)
        .map(|i| if i % 3 == 0 { 17 } else { rng.below(n) as i64 })
        .collect();
    let targets: Vec<i64> = (0..200).map(|_| rng.below(n) as i64).collect();
    let got = pair_geodesic(&v, &f, &sources, &targets, Some(2)).unwrap();
    let one = pair_geodesic(&v, &f, &sources, &targets, Some(1)).unwrap();
    assert_eq!(got, one);
    // the kept graph: the same bits for every call and thread count
    let kept = PairDistances::new(&v, &f).unwrap();
    assert_eq!(kept.n_vertices(), n);
    assert_eq!(kept.distances(&sources, &targets, Some(2)).unwrap(), got);
    assert_eq!(kept.distances(&sources, &targets, Some(1)).unwrap(), got);
    assert!(kept.distances(&[0, 1], &[0], None).is_err());
    for r in 0..sources.len() {
        let want = full_dijkstra(&v, &f, sources[r] as usize)[targets[r] as usize];
        if want.is_infinite() {
            assert!(got[r].is_infinite());
        } else {
            assert!(
                (got[r] - want).abs() <= 1e-12 * want.max(1.0),
                "{r}: {} {want}",
                got[r]
            );
        }
    }
    assert!(got.iter().any(|x| x.is_infinite()));
    let e = pair_geodesic(&v, &f, &[0], &[n as i64], None).unwrap_err();
    assert!(
        e.to_string().contains("`targets` contains vertex id"),
        "{e}"
    );
    let e = pair_geodesic(&v, &[0, 1, n as i64], &[0], &[0], None).unwrap_err();
    assert!(e.to_string().contains("`F` contains vertex id"), "{e}");
    assert!(pair_geodesic(&v, &f, &[0, 1], &[0], None).is_err());
}

#[test]
fn landmark_energies_on_a_large_target_match_naive_and_single_trees() {
    // Above 2,000 target vertices the trees share one locality order and the
    // landmark columns are embedded once: the energies must not change.
    let mut rng = Rng(23);
    let (ns, k) = (300, 7);
    let (nt, k2) = (24_000, 6);
    let (es, ls) = spectrum(&mut rng, ns, k);
    let (et, lt) = spectrum(&mut rng, nt, k2);
    let src = Spectrum::new(&es, ns, k, &ls, ("src_evecs", "src_evals")).unwrap();
    let tgt = Spectrum::new(&et, nt, k2, &lt, ("tgt_evecs", "tgt_evals")).unwrap();
    let times = [0.05, 0.3, 2.0];
    let sample: Vec<i64> = (0..ns as i64).step_by(11).collect();
    let cands: Vec<[(usize, usize); 2]> = vec![
        [(0, 1), (5, 23_999)],
        [(3, 1), (5, 23_999)],
        [(7, 2), (8, 9)],
        [(0, 9), (8, 2)],
        [(100, 17_000), (299, 1)],
    ];
    for hks in [false, true] {
        let got = energies_checked((&es, k, &ls), (&et, k2, &lt), &times, &cands, &sample, hks);
        for (r, c) in cands.iter().enumerate() {
            // alone, a candidate is one group: its tree is the plain kd-tree
            let one = flat_pairs(std::slice::from_ref(c));
            let alone =
                landmark_energies(&src, &tgt, &times, &one, 2, Some(&sample), hks, None).unwrap();
            assert_eq!(alone[0], got[r], "candidate {r}, hks {hks}");
        }
    }
}
