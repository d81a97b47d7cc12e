//! The LCP solver against the Siconos Lemke oracle (`tests/data/lcp_cases.json`), on degenerate
//! input, on random SPD problems, with warm starts, and under a counting allocator.
//! `cargo test -p manikin-engine --test lcp_oracle -- --nocapture` prints the tables.

#![allow(clippy::unwrap_used)] // a failed unwrap in a test is a failed test

use engine::contact::lcp::{LcpReport, LcpSettings, LcpSolver, LcpStatus};
use proptest::prelude::*;
use testkit::figure;

// The counting allocator (per thread, so the tests running in parallel do not disturb a count).
use testkit as alloc;

#[global_allocator]
static GLOBAL: testkit::Counting = testkit::Counting;

// ---------------------------------------------------------------------------------------------

struct Case {
    kind: String,
    n: usize,
    m: Vec<f64>,
    q: Vec<f64>,
    z: Vec<f64>,
    w: Vec<f64>,
}

fn load_cases() -> Vec<Case> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data/lcp_cases.json");
    let text = std::fs::read_to_string(path).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let floats = |v: &serde_json::Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    json["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let n = c["n"].as_u64().unwrap() as usize;
            let m: Vec<f64> = c["M"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(&floats)
                .collect();
            assert_eq!(m.len(), n * n);
            Case {
                kind: c["kind"].as_str().unwrap().to_string(),
                n,
                m,
                q: floats(&c["q"]),
                z: floats(&c["z"]),
                w: floats(&c["w"]),
            }
        })
        .collect()
}

fn settings(tolerance: f64) -> LcpSettings {
    LcpSettings {
        max_iterations: 1000,
        tolerance,
        warm_start: true,
        active_set_shortcut: true,
    }
}

fn cold(tolerance: f64) -> LcpSettings {
    LcpSettings {
        warm_start: false,
        ..settings(tolerance)
    }
}

/// max_i |(M z + q)_i - w_i|, in plain f64.
fn equation_residual(m: &[f64], q: &[f64], z: &[f64], w: &[f64]) -> f64 {
    let n = q.len();
    (0..n)
        .map(|i| {
            let mz: f64 = (0..n).map(|j| m[i * n + j] * z[j]).sum();
            (mz + q[i] - w[i]).abs()
        })
        .fold(0.0, f64::max)
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn all_finite(z: &[f64], w: &[f64], r: &LcpReport) -> bool {
    z.iter().chain(w).all(|v| v.is_finite())
        && r.complementarity.is_finite()
        && r.min_w.is_finite()
        && r.min_z.is_finite()
}

/// Checks the LCP conditions of (z, w) to `tol` and that the report agrees with them.
fn assert_lcp(m: &[f64], q: &[f64], z: &[f64], w: &[f64], r: &LcpReport, tol: f64) {
    assert_eq!(r.status, LcpStatus::Solved, "{r:?}");
    assert!(
        equation_residual(m, q, z, w) <= tol,
        "w != Mz+q: {}",
        equation_residual(m, q, z, w)
    );
    let comp = z
        .iter()
        .zip(w)
        .map(|(a, b)| (a * b).abs())
        .fold(0.0, f64::max);
    let min_z = z.iter().copied().fold(f64::INFINITY, f64::min);
    let min_w = w.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(
        comp <= tol && min_z >= -tol && min_w >= -tol,
        "comp {comp} min_z {min_z} min_w {min_w}"
    );
    assert_eq!(r.complementarity, comp);
    assert_eq!(r.min_w, min_w);
    assert_eq!(r.min_z, min_z);
}

#[test]
fn reproduces_the_siconos_oracle() {
    let cases = load_cases();
    let mut solver = LcpSolver::new(64);
    println!();
    println!(
        "kind     n  status   iters  warm-iters  |Mz+q-w|   max|z_i w_i|  min w      \
         error vs oracle"
    );
    // The figures the docs quote: the worst z error (spd cases), the worst complementarity
    // (contact cases).
    let (mut worst_spd_z, mut worst_contact_comp) = (0.0f64, 0.0f64);
    for c in &cases {
        let (mut z, mut w) = (vec![0.0; c.n], vec![0.0; c.n]);
        let r = solver.solve(&c.m, &c.q, &mut z, &mut w, &cold(1e-10));
        assert!(all_finite(&z, &w, &r));
        let res = equation_residual(&c.m, &c.q, &z, &w);
        let comp = z
            .iter()
            .zip(&w)
            .map(|(a, b)| (a * b).abs())
            .fold(0.0, f64::max);
        let err = match c.kind.as_str() {
            "spd" => max_diff(&z, &c.z),
            "contact" => max_diff(&w, &c.w),
            k => panic!("unknown case kind {k}"),
        };
        // Solving again from its own answer: the active set is right, so no Lemke pivot is needed.
        let (mut z2, mut w2) = (z.clone(), vec![0.0; c.n]);
        let r2 = solver.solve(&c.m, &c.q, &mut z2, &mut w2, &settings(1e-10));
        println!(
            "{:<7} {:>3}  {:<7?} {:>5}  {:>10}  {:>9.2e}  {:>12.2e}  {:>9.2e}  {:>15.2e}",
            c.kind, c.n, r.status, r.iterations, r2.iterations, res, comp, r.min_w, err
        );
        assert_eq!(r.status, LcpStatus::Solved, "{} n={}: {r:?}", c.kind, c.n);
        assert!(res <= 1e-9, "{} n={}: residual {res}", c.kind, c.n);
        match c.kind.as_str() {
            "spd" => {
                assert!(err <= 1e-8, "spd n={}: |z - z_oracle| = {err}", c.n);
                worst_spd_z = worst_spd_z.max(err);
            }
            _ => {
                worst_contact_comp = worst_contact_comp.max(comp);
                assert!(err <= 1e-8, "contact n={}: |w - w_oracle| = {err}", c.n);
                assert!(comp < 1e-10, "contact n={}: complementarity {comp}", c.n);
            }
        }
        assert_eq!(r2.status, LcpStatus::Solved);
        assert!(r2.warm_started);
        assert!(r2.iterations <= r.iterations);
        assert!(max_diff(&w2, &w) <= 1e-8);
    }
    println!("worst z error (spd) {worst_spd_z:.1e}, worst complementarity (contact) {worst_contact_comp:.1e}");
    figure!("oracle.lcp_z_err", format!("{worst_spd_z:.1e}"));
    figure!(
        "oracle.lcp_complementarity",
        format!("{worst_contact_comp:.1e}")
    );
}

/// Deterministic pseudo-random numbers in [-1, 1) (a 64-bit LCG), so runs are repeatable.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }
}

fn random_spd(n: usize, eps: f64, rng: &mut Lcg) -> (Vec<f64>, Vec<f64>) {
    let a: Vec<f64> = (0..n * n).map(|_| rng.next()).collect();
    let mut m = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            m[i * n + j] = (0..n).map(|k| a[i * n + k] * a[j * n + k]).sum::<f64>();
        }
        m[i * n + i] += eps;
    }
    let q = (0..n).map(|_| rng.next()).collect();
    (m, q)
}

/// A small perturbation of q that keeps the problem solvable: random where M is nonsingular; for
/// the rank-deficient contact matrices, `q - M δ + p` with `z* + δ >= 0` and `p >= 0` (then
/// `z* + δ` is feasible). A random perturbation of a contact q leaves range(M) and often makes the
/// problem infeasible (a nonnegative null vector y of M with yᵀq < 0), which is checked separately.
fn perturb(kind: &str, m: &[f64], q: &[f64], z: &[f64], rng: &mut Lcg) -> Vec<f64> {
    let n = q.len();
    if kind != "contact" {
        return q.iter().map(|v| v + 1e-6 * rng.next()).collect();
    }
    let delta: Vec<f64> = z
        .iter()
        .map(|&zi| {
            if zi > 1e-3 {
                1e-6 * rng.next()
            } else {
                1e-6 * rng.next().abs()
            }
        })
        .collect();
    (0..n)
        .map(|i| {
            let md: f64 = (0..n).map(|j| m[i * n + j] * delta[j]).sum();
            q[i] - md + 1e-6 * rng.next().abs()
        })
        .collect()
}

#[test]
fn warm_start_on_a_perturbed_problem_takes_no_more_pivots_than_cold() {
    let mut problems: Vec<(String, String, Vec<f64>, Vec<f64>)> = load_cases()
        .into_iter()
        .map(|c| (c.kind.clone(), format!("{} {}", c.kind, c.n), c.m, c.q))
        .collect();
    let mut rng = Lcg(7);
    for &n in &[4usize, 16, 32, 64] {
        let (m, q) = random_spd(n, 1e-2, &mut rng);
        problems.push(("spd".into(), format!("rand {n}"), m, q));
    }
    let mut solver = LcpSolver::new(64);
    println!();
    println!("problem     cold  warm   (pivots on a 1e-6 perturbation of q)");
    for (kind, name, m, q) in &problems {
        let n = q.len();
        let (mut z, mut w) = (vec![0.0; n], vec![0.0; n]);
        let r = solver.solve(m, q, &mut z, &mut w, &cold(1e-10));
        assert_eq!(r.status, LcpStatus::Solved, "{name}");
        let q2 = perturb(kind, m, q, &z, &mut rng);

        let (mut zc, mut wc) = (vec![0.0; n], vec![0.0; n]);
        let rc = solver.solve(m, &q2, &mut zc, &mut wc, &cold(1e-10));
        let (mut zw, mut ww) = (z.clone(), vec![0.0; n]);
        let rw = solver.solve(m, &q2, &mut zw, &mut ww, &settings(1e-10));
        println!("{name:<10} {:>5} {:>5}", rc.iterations, rw.iterations);
        assert_lcp(m, &q2, &zc, &wc, &rc, 1e-9);
        assert_lcp(m, &q2, &zw, &ww, &rw, 1e-9);
        assert!(rw.warm_started || q2.iter().all(|&v| v >= 0.0), "{name}");
        assert!(
            rw.iterations <= rc.iterations,
            "{name}: warm {} > cold {}",
            rw.iterations,
            rc.iterations
        );
        assert!(max_diff(&ww, &wc) <= 1e-8, "{name}");
    }
}

#[test]
fn cold_and_warm_agree_on_infeasible_contact_perturbations() {
    let mut rng = Lcg(11);
    let mut solver = LcpSolver::new(64);
    let mut infeasible = 0;
    for c in load_cases().iter().filter(|c| c.kind == "contact") {
        let (mut z, mut w) = (vec![0.0; c.n], vec![0.0; c.n]);
        assert_eq!(
            solver
                .solve(&c.m, &c.q, &mut z, &mut w, &cold(1e-10))
                .status,
            LcpStatus::Solved
        );
        for _ in 0..4 {
            let q2: Vec<f64> = c.q.iter().map(|v| v + 1e-6 * rng.next()).collect();
            let (mut zc, mut wc) = (vec![0.0; c.n], vec![0.0; c.n]);
            let rc = solver.solve(&c.m, &q2, &mut zc, &mut wc, &cold(1e-10));
            let (mut zw, mut ww) = (z.clone(), vec![0.0; c.n]);
            let rw = solver.solve(&c.m, &q2, &mut zw, &mut ww, &settings(1e-10));
            assert!(all_finite(&zc, &wc, &rc) && all_finite(&zw, &ww, &rw));
            assert_eq!(rc.status, rw.status, "contact {}", c.n);
            match rc.status {
                LcpStatus::Solved => {
                    assert_lcp(&c.m, &q2, &zc, &wc, &rc, 1e-9);
                    assert_lcp(&c.m, &q2, &zw, &ww, &rw, 1e-9);
                }
                LcpStatus::NoSolution => infeasible += 1,
                s => panic!("contact {}: {s:?}", c.n),
            }
        }
    }
    println!("\n{infeasible} of 12 randomly perturbed contact problems have no solution");
}

#[test]
fn degenerate_input_returns_a_status_and_finite_values() {
    let mut solver = LcpSolver::new(8);
    let s = settings(1e-10);
    let mut run = |m: &[f64], q: &[f64], z0: &[f64]| {
        let mut z = z0.to_vec();
        let mut w = vec![7.0; z0.len()];
        let r = solver.solve(m, q, &mut z, &mut w, &s);
        assert!(all_finite(&z, &w, &r), "{r:?} {z:?} {w:?}");
        (r, z, w)
    };

    // A zero row and column with q_i >= 0: solvable; with q_i < 0: no solution.
    let m = [2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 2.0];
    let (r, z, w) = run(&m, &[-1.0, 0.5, -1.0], &[0.0; 3]);
    assert_lcp(&m, &[-1.0, 0.5, -1.0], &z, &w, &r, 1e-12);
    let (r, ..) = run(&m, &[-1.0, -0.5, -1.0], &[0.0; 3]);
    assert_eq!(r.status, LcpStatus::NoSolution);
    let (r, ..) = run(&m, &[-1.0, -0.5, -1.0], &[1.0, 1.0, 1.0]);
    assert_eq!(r.status, LcpStatus::NoSolution);

    // Redundant contacts: the same row three times (PSD, rank 1), cold and warm.
    let m = [1.0; 9];
    let q = [-1.0, -1.0, -1.0];
    for z0 in [[0.0; 3], [1.0; 3], [0.0, 0.0, 5.0]] {
        let (r, z, w) = run(&m, &q, &z0);
        assert_lcp(&m, &q, &z, &w, &r, 1e-12);
        assert!((z.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }
    // Two duplicated contacts plus an independent one.
    let m = [2.0, 2.0, 1.0, 2.0, 2.0, 1.0, 1.0, 1.0, 3.0];
    let q = [-1.0, -1.0, 0.5];
    let (r, z, w) = run(&m, &q, &[0.0; 3]);
    assert_lcp(&m, &q, &z, &w, &r, 1e-12);

    // M = 0, q < 0: no solution; z = 0, w = q.
    let (r, z, w) = run(&[0.0; 4], &[-1.0, -2.0], &[0.0; 2]);
    assert_eq!(r.status, LcpStatus::NoSolution);
    assert_eq!(z, vec![0.0, 0.0]);
    assert_eq!(w, vec![-1.0, -2.0]);
    // M = 0, q >= 0: z = 0 solves it.
    let (r, ..) = run(&[0.0; 4], &[0.0, 2.0], &[3.0; 2]);
    assert_eq!(r.status, LcpStatus::Solved);
    // All zero, n = 0.
    let (r, ..) = run(&[], &[], &[]);
    assert_eq!(r.status, LcpStatus::Solved);

    // Non-finite input.
    let (r, z, w) = run(&[1.0, f64::NAN, 0.0, 1.0], &[-1.0, -1.0], &[0.0; 2]);
    assert_eq!(r.status, LcpStatus::NonFinite);
    assert!(z.iter().chain(&w).all(|v| *v == 0.0));
    let (r, ..) = run(&[1.0, 0.0, 0.0, 1.0], &[-1.0, f64::INFINITY], &[0.0; 2]);
    assert_eq!(r.status, LcpStatus::NonFinite);
    // A non-finite warm start is ignored.
    let (r, ..) = run(
        &[1.0, 0.0, 0.0, 1.0],
        &[-1.0, -1.0],
        &[f64::NAN, f64::INFINITY],
    );
    assert_eq!(r.status, LcpStatus::Solved);

    // Too large for the capacity, or slices that disagree.
    let (r, ..) = run(&[1.0; 81], &[-1.0; 9], &[0.0; 9]);
    assert_eq!(r.status, LcpStatus::TooLarge);
    let (r, ..) = run(&[1.0; 3], &[-1.0; 2], &[0.0; 2]);
    assert_eq!(r.status, LcpStatus::DimensionMismatch);
    let (r, ..) = run(&[1.0; 4], &[-1.0; 2], &[0.0; 3]);
    assert_eq!(r.status, LcpStatus::DimensionMismatch);

    // A non-P matrix on which Lemke ends on a ray (M = -I, q < 0 has no solution either).
    let (r, ..) = run(&[-1.0, 0.0, 0.0, -1.0], &[-1.0, -1.0], &[0.0; 2]);
    assert_eq!(r.status, LcpStatus::NoSolution);
    // Huge and tiny scales stay finite.
    let (r, ..) = run(&[1e300, 1e300, 1e300, 1e300], &[-1e300, 1e-300], &[0.0; 2]);
    assert!(matches!(
        r.status,
        LcpStatus::Solved | LcpStatus::Inaccurate
    ));
    let (r, z, w) = run(&[1e-300, 0.0, 0.0, 1e-300], &[-1e-300, -1e-300], &[0.0; 2]);
    assert_lcp(
        &[1e-300, 0.0, 0.0, 1e-300],
        &[-1e-300, -1e-300],
        &z,
        &w,
        &r,
        1e-12,
    );

    // The pivot budget is a hard ceiling.
    let mut rng = Lcg(3);
    let (m, q) = random_spd(8, 1e-2, &mut rng);
    for max_iterations in 0..3 {
        let s = LcpSettings {
            max_iterations,
            ..cold(1e-10)
        };
        let (mut z, mut w) = (vec![0.0; 8], vec![0.0; 8]);
        let r = solver.solve(&m, &q, &mut z, &mut w, &s);
        assert!(all_finite(&z, &w, &r));
        assert!(r.iterations <= max_iterations);
        assert_eq!(r.status, LcpStatus::MaxIterations);
        assert!(r.min_z >= 0.0);
    }
}

#[test]
fn solve_does_not_allocate() {
    let cases = load_cases();
    let mut solver = LcpSolver::new(64);
    let mut z = vec![0.0; 64];
    let mut w = vec![0.0; 64];
    let warm = settings(1e-10);
    let cold = cold(1e-10);
    let too_big_q = vec![-1.0; 65];
    let too_big_m = vec![1.0; 65 * 65];
    let mut z65 = vec![0.0; 65];
    let mut w65 = vec![0.0; 65];

    let before = alloc::allocations();
    let mut solved = 0usize;
    for _ in 0..50 {
        for c in &cases {
            let (z, w) = (&mut z[..c.n], &mut w[..c.n]);
            z.fill(0.0);
            solved += (solver.solve(&c.m, &c.q, z, w, &cold).status == LcpStatus::Solved) as usize;
            solved += (solver.solve(&c.m, &c.q, z, w, &warm).status == LcpStatus::Solved) as usize;
        }
        let _ = solver.solve(&too_big_m, &too_big_q, &mut z65, &mut w65, &warm);
    }
    let allocations = alloc::allocations() - before;
    assert_eq!(solved, 100 * cases.len());
    assert_eq!(allocations, 0, "solve allocated {allocations} times");
}

struct ContactProblem {
    m: Vec<f64>,
    q: Vec<f64>,
    w_star: Vec<f64>,
    /// z* perturbed: a warm start near the answer.
    warm: Vec<f64>,
}

/// M = N D Nᵀ with N n×k random, k = ceil(rank_fraction n) <= n, D = diag(1..k): PSD and singular
/// when k < n, as with redundant contacts. q = w* - M z* for a complementary pair (z*, w*) with
/// many double zeros, so a solution exists and w* is the unique w.
fn contact_problem(n: usize, rank_fraction: f64, seed: u64) -> ContactProblem {
    let mut rng = Lcg(seed);
    let k = ((n as f64 * rank_fraction).ceil() as usize).clamp(1, n);
    let mut nn: Vec<f64> = (0..n * k).map(|_| rng.next()).collect();
    // Some contacts are exact duplicates of earlier ones (redundant rows of M).
    for i in 1..n {
        if rng.next() > 0.6 {
            let j = ((rng.next().abs() * i as f64) as usize).min(i - 1);
            for c in 0..k {
                nn[i * k + c] = nn[j * k + c];
            }
        }
    }
    let mut m = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            m[i * n + j] = (0..k)
                .map(|c| nn[i * k + c] * nn[j * k + c] * (1.0 + c as f64))
                .sum::<f64>();
        }
    }
    let mut z_star = vec![0.0; n];
    let mut w_star = vec![0.0; n];
    for i in 0..n {
        let u = rng.next();
        if u > 0.3 {
            z_star[i] = 10.0 * rng.next().abs();
        } else if u > -0.3 {
            w_star[i] = rng.next().abs();
        }
    }
    let q = (0..n)
        .map(|i| w_star[i] - (0..n).map(|j| m[i * n + j] * z_star[j]).sum::<f64>())
        .collect();
    let warm = z_star
        .iter()
        .map(|v| (v + 0.1 * rng.next()).max(0.0))
        .collect();
    ContactProblem { m, q, w_star, warm }
}

/// Warm starts from a poor guess (z* plus noise, so about half of the inactive contacts look
/// active) on random redundant contact problems: always solved, and a summary of the pivots.
#[test]
fn warm_start_statistics_on_contact_problems() {
    let mut solver = LcpSolver::new(40);
    let (mut cold_total, mut warm_total, mut kept, mut count) = (0usize, 0usize, 0usize, 0usize);
    let mut worst = 0.0f64;
    for seed in 0..2000u64 {
        let n = 1 + (seed as usize % 40);
        let p = contact_problem(n, 0.1 + 0.9 * ((seed * 7919) % 1000) as f64 / 1000.0, seed);
        let (mut z, mut w) = (vec![0.0; n], vec![0.0; n]);
        let rc = solver.solve(&p.m, &p.q, &mut z, &mut w, &cold(1e-9));
        assert_lcp(&p.m, &p.q, &z, &w, &rc, 1e-9);
        let (mut z2, mut w2) = (p.warm.clone(), vec![0.0; n]);
        let rw = solver.solve(&p.m, &p.q, &mut z2, &mut w2, &settings(1e-9));
        assert_lcp(&p.m, &p.q, &z2, &w2, &rw, 1e-9);
        assert!(max_diff(&w, &w2) <= 1e-8, "seed {seed}");
        worst = worst.max(rc.complementarity).max(rw.complementarity);
        if p.q.iter().any(|&v| v < 0.0) {
            count += 1;
            cold_total += rc.iterations;
            warm_total += rw.iterations;
            kept += rw.warm_started as usize;
        }
    }
    println!(
        "\nrandom contact problems: {count} needing pivots; mean pivots cold {:.1}, warm from a \
         noisy guess {:.1}; warm basis kept in {kept}; worst max|z_i w_i| {worst:.1e}",
        cold_total as f64 / count as f64,
        warm_total as f64 / count as f64
    );
    assert!(worst < 1e-10);
}

proptest! {
    #![proptest_config(ProptestConfig { failure_persistence: None, ..ProptestConfig::with_cases(2000) })]

    /// M = A Aᵀ + εI with random A and q: the LCP conditions hold to 1e-9, cold and warm.
    #[test]
    fn random_spd_problems_are_solved(
        n in 1usize..=24,
        eps in 1e-3f64..1.0,
        seed in any::<u64>(),
        scale in prop_oneof![Just(1.0f64), Just(1e-3), Just(10.0)],
    ) {
        let mut rng = Lcg(seed);
        let (m, q) = random_spd(n, eps, &mut rng);
        let q: Vec<f64> = q.iter().map(|v| v * scale).collect();
        let mut solver = LcpSolver::new(24);
        let (mut z, mut w) = (vec![0.0; n], vec![0.0; n]);
        let r = solver.solve(&m, &q, &mut z, &mut w, &cold(1e-9));
        assert_lcp(&m, &q, &z, &w, &r, 1e-9);
        // Warm start from a random nonnegative guess reaches the same answer (z is unique).
        let mut z2: Vec<f64> = (0..n).map(|_| rng.next().max(0.0)).collect();
        let mut w2 = vec![0.0; n];
        let r2 = solver.solve(&m, &q, &mut z2, &mut w2, &settings(1e-9));
        assert_lcp(&m, &q, &z2, &w2, &r2, 1e-9);
        prop_assert!(max_diff(&z, &z2) <= 1e-8 * (1.0 + z.iter().fold(0.0f64, |a, v| a.max(v.abs()))));
    }

    /// Contact-like problems (see `contact_problem`): cold and warm (from a perturbed z*) both find
    /// the unique w.
    #[test]
    fn degenerate_psd_contact_problems_are_solved(
        n in 1usize..=40,
        rank_fraction in 0.1f64..1.0,
        seed in any::<u64>(),
    ) {
        let p = contact_problem(n, rank_fraction, seed);
        let mut solver = LcpSolver::new(40);
        let (mut z, mut w) = (vec![0.0; n], vec![0.0; n]);
        let r = solver.solve(&p.m, &p.q, &mut z, &mut w, &cold(1e-9));
        assert_lcp(&p.m, &p.q, &z, &w, &r, 1e-9);
        prop_assert!(max_diff(&w, &p.w_star) <= 1e-8, "w {:?} w* {:?}", w, p.w_star);
        let (mut z2, mut w2) = (p.warm.clone(), vec![0.0; n]);
        let r2 = solver.solve(&p.m, &p.q, &mut z2, &mut w2, &settings(1e-9));
        assert_lcp(&p.m, &p.q, &z2, &w2, &r2, 1e-9);
        prop_assert!(max_diff(&w2, &p.w_star) <= 1e-8);
    }
}
