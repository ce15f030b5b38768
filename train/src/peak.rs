//! This CPU's f32 peak from fused multiply-adds: the ceiling of every matrix product in the
//! encoder and the decoders, so a benchmark can say how near to it a kernel runs
//! (`depthgen bench --only encoder`, `cargo bench -p depthgen-train --bench encoder -- fma_peak`).
//! Twelve independent chains of 8-lane FMAs a thread: more than FMA latency x FMA units on
//! current x86 cores, so the loop runs at the units' throughput. Written by hand: no crate
//! measures it.

use std::time::Instant;

/// Steps of one run of the loop.
const STEPS: u64 = 2_000_000;

/// FLOPs of one [`fma_run`]: 12 chains x 8 lanes x 2 FLOPs a step.
pub const FLOPS_PER_RUN: u64 = STEPS * 12 * 8 * 2;

/// Whether the AVX2 + FMA loop runs on this CPU.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One run of the loop on this thread ([`FLOPS_PER_RUN`] FLOPs); the chains' sum, so the work
/// cannot be left out. `None` without AVX2 + FMA.
pub fn fma_run(seed: f32) -> Option<f32> {
    if !available() {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    // SAFETY: `available` found AVX2 and FMA on this CPU, all `fma_chains` needs.
    unsafe {
        Some(fma_chains(seed))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = seed;
        None
    }
}

/// One run of the loop on each of `threads` threads (at least 1) at once: `threads` x
/// [`FLOPS_PER_RUN`] FLOPs; the runs' sum. `None` without AVX2 + FMA.
pub fn fma_runs(threads: usize) -> Option<f32> {
    std::thread::scope(|s| {
        let runs: Vec<_> = (0..threads.max(1))
            .map(|t| s.spawn(move || fma_run(1.0 + t as f32)))
            .collect();
        runs.into_iter()
            .map(|run| run.join().ok().flatten())
            .sum::<Option<f32>>()
    })
}

/// GFLOP/s with `threads` threads running the loop at once, the best of `repeats` (at least 1);
/// `None` without AVX2 + FMA.
pub fn fma_peak_gflops(threads: usize, repeats: usize) -> Option<f64> {
    if !available() {
        return None;
    }
    let threads = threads.max(1);
    let best = (0..repeats.max(1))
        .map(|_| {
            let start = Instant::now();
            std::hint::black_box(fma_runs(threads));
            start.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    Some((FLOPS_PER_RUN * threads as u64) as f64 / best / 1e9)
}

/// The loop: 12 named accumulators (an array of them is kept in memory, at 0.65x the rate).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fma_chains(seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7 * seed));
    let s = _mm256_set1_ps(seed);
    let [mut c0, mut c1, mut c2, mut c3, mut c4, mut c5] = [s; 6];
    let [mut c6, mut c7, mut c8, mut c9, mut c10, mut c11] = [s; 6];
    for _ in 0..STEPS {
        c0 = _mm256_fmadd_ps(a, c0, b);
        c1 = _mm256_fmadd_ps(a, c1, b);
        c2 = _mm256_fmadd_ps(a, c2, b);
        c3 = _mm256_fmadd_ps(a, c3, b);
        c4 = _mm256_fmadd_ps(a, c4, b);
        c5 = _mm256_fmadd_ps(a, c5, b);
        c6 = _mm256_fmadd_ps(a, c6, b);
        c7 = _mm256_fmadd_ps(a, c7, b);
        c8 = _mm256_fmadd_ps(a, c8, b);
        c9 = _mm256_fmadd_ps(a, c9, b);
        c10 = _mm256_fmadd_ps(a, c10, b);
        c11 = _mm256_fmadd_ps(a, c11, b);
    }
    let v = [c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11]
        .into_iter()
        .fold(_mm256_setzero_ps(), |acc, c| _mm256_add_ps(acc, c));
    // Every lane into the sum: halves, then pairs, then the last two.
    let v = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let v = _mm_hadd_ps(v, v);
    _mm_cvtss_f32(_mm_hadd_ps(v, v))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_loop_computes_its_chains() {
        // c <- a c + b, 2e6 times from c = 1: a geometric series (in f64 from the f32
        // constants), 96 lanes; f32 rounding of a contraction stays within a few percent.
        let Some(sum) = fma_run(1.0) else { return };
        let (a, b) = (f64::from(0.999_999f32), f64::from(1e-7f32));
        let n = STEPS as i32;
        let lane = a.powi(n) + b * (1.0 - a.powi(n)) / (1.0 - a);
        let want = 96.0 * lane;
        assert!(
            (f64::from(sum) - want).abs() < 0.05 * want,
            "{sum} vs {want}"
        );
        // Two threads at once: seeds 1 and 2, and the series is linear in the seed.
        let two = fma_runs(2).expect("AVX2 + FMA found above");
        assert!(
            (f64::from(two) - 3.0 * want).abs() < 0.05 * 3.0 * want,
            "{two}"
        );
        assert!(fma_peak_gflops(1, 1).is_some_and(|g| g > 0.0));
    }
}
