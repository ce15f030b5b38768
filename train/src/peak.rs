//! This CPU's f32 peak from fused multiply-adds: the ceiling of every matrix product in the
//! encoder and the decoders, so a benchmark can say how near to it a kernel runs
//! (`depthgen bench --only encoder`, `cargo bench -p depthgen-train --bench encoder -- fma_peak`).
//! Twelve independent chains of FMAs a thread, in the widest vectors the CPU has (16 lanes with
//! AVX-512, else 8 with AVX2): more chains than FMA latency x FMA units on current x86 cores, so
//! the loop runs at the units' throughput. Reports name the ISA (`FmaIsa::name`): a kernel
//! compiled for 8 lanes on an AVX-512 machine is measured against the 16-lane ceiling. Written by hand: no crate
//! measures it.

use std::time::Instant;

/// Steps of one run of the loop.
const STEPS: u64 = 2_000_000;

/// Independent FMA chains a thread runs.
const CHAINS: u64 = 12;

/// The vector FMA a run uses: the widest this CPU has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FmaIsa {
    /// 16-lane f32 FMAs (`vfmadd` on zmm registers).
    Avx512,
    /// 8-lane f32 FMAs (`vfmadd` on ymm registers).
    Avx2Fma,
}

impl FmaIsa {
    /// The widest vector FMA this CPU runs; `None` without AVX2 + FMA (or off x86-64).
    pub fn widest() -> Option<Self> {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Some(Self::Avx512);
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Some(Self::Avx2Fma);
            }
        }
        None
    }

    /// Every ISA this CPU runs, widest first.
    pub fn available() -> Vec<Self> {
        match Self::widest() {
            Some(Self::Avx512) => vec![Self::Avx512, Self::Avx2Fma],
            Some(Self::Avx2Fma) => vec![Self::Avx2Fma],
            None => Vec::new(),
        }
    }

    /// f32 lanes of one FMA.
    pub fn lanes(self) -> u64 {
        match self {
            Self::Avx512 => 16,
            Self::Avx2Fma => 8,
        }
    }

    /// The name reports and benchmarks print.
    pub fn name(self) -> &'static str {
        match self {
            Self::Avx512 => "avx512f (16-lane fma)",
            Self::Avx2Fma => "avx2+fma (8-lane fma)",
        }
    }

    /// FLOPs of one [`fma_run`]: chains x lanes x 2 FLOPs a step.
    pub fn flops_per_run(self) -> u64 {
        STEPS * CHAINS * self.lanes() * 2
    }
}

/// Whether this CPU has a vector FMA the loop can run (AVX2 + FMA at least).
pub fn available() -> bool {
    FmaIsa::widest().is_some()
}

/// One run of the loop on this thread with `isa` ([`FmaIsa::flops_per_run`] FLOPs); the
/// chains' sum, so the work cannot be left out. `None` where this CPU lacks `isa`.
pub fn fma_run(isa: FmaIsa, seed: f32) -> Option<f32> {
    if !FmaIsa::available().contains(&isa) {
        return None;
    }
    #[cfg(target_arch = "x86_64")]
    #[allow(unsafe_code)]
    // SAFETY: `FmaIsa::available` found the features each loop is compiled for on this CPU.
    unsafe {
        Some(match isa {
            FmaIsa::Avx512 => fma_chains_512(seed),
            FmaIsa::Avx2Fma => fma_chains(seed),
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = seed;
        None
    }
}

/// One run of the loop on each of `threads` threads (at least 1) at once: `threads` x
/// [`FmaIsa::flops_per_run`] FLOPs; the runs' sum. `None` where this CPU lacks `isa`.
pub fn fma_runs(isa: FmaIsa, threads: usize) -> Option<f32> {
    std::thread::scope(|s| {
        let runs: Vec<_> = (0..threads.max(1))
            .map(|t| s.spawn(move || fma_run(isa, 1.0 + t as f32)))
            .collect();
        runs.into_iter()
            .map(|run| run.join().ok().flatten())
            .sum::<Option<f32>>()
    })
}

/// The FMA peak of this CPU: its widest vector FMA and the GFLOP/s it reaches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FmaPeak {
    pub isa: FmaIsa,
    pub gflops: f64,
}

/// GFLOP/s with `threads` threads running the loop of the widest FMA at once, the best of
/// `repeats` (at least 1); `None` without AVX2 + FMA.
pub fn fma_peak(threads: usize, repeats: usize) -> Option<FmaPeak> {
    let isa = FmaIsa::widest()?;
    let threads = threads.max(1);
    let best = (0..repeats.max(1))
        .map(|_| {
            let start = Instant::now();
            std::hint::black_box(fma_runs(isa, threads));
            start.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    let gflops = (isa.flops_per_run() * threads as u64) as f64 / best / 1e9;
    Some(FmaPeak { isa, gflops })
}

/// The 16-lane loop: as [`fma_chains`] on zmm registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn fma_chains_512(seed: f32) -> f32 {
    use std::arch::x86_64::*;
    let (a, b) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7 * seed));
    let s = _mm512_set1_ps(seed);
    let [mut c0, mut c1, mut c2, mut c3, mut c4, mut c5] = [s; 6];
    let [mut c6, mut c7, mut c8, mut c9, mut c10, mut c11] = [s; 6];
    for _ in 0..STEPS {
        c0 = _mm512_fmadd_ps(a, c0, b);
        c1 = _mm512_fmadd_ps(a, c1, b);
        c2 = _mm512_fmadd_ps(a, c2, b);
        c3 = _mm512_fmadd_ps(a, c3, b);
        c4 = _mm512_fmadd_ps(a, c4, b);
        c5 = _mm512_fmadd_ps(a, c5, b);
        c6 = _mm512_fmadd_ps(a, c6, b);
        c7 = _mm512_fmadd_ps(a, c7, b);
        c8 = _mm512_fmadd_ps(a, c8, b);
        c9 = _mm512_fmadd_ps(a, c9, b);
        c10 = _mm512_fmadd_ps(a, c10, b);
        c11 = _mm512_fmadd_ps(a, c11, b);
    }
    let v = [c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11]
        .into_iter()
        .fold(_mm512_setzero_ps(), |acc, c| _mm512_add_ps(acc, c));
    _mm512_reduce_add_ps(v)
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
    fn each_loop_computes_its_chains() {
        // c <- a c + b, 2e6 times from c = 1: a geometric series (in f64 from the f32
        // constants), chains x lanes of them; f32 rounding stays within a few percent.
        let (a, b) = (f64::from(0.999_999f32), f64::from(1e-7f32));
        let n = STEPS as i32;
        let lane = a.powi(n) + b * (1.0 - a.powi(n)) / (1.0 - a);
        for isa in FmaIsa::available() {
            let want = (CHAINS * isa.lanes()) as f64 * lane;
            let sum = fma_run(isa, 1.0).expect("available");
            assert!(
                (f64::from(sum) - want).abs() < 0.05 * want,
                "{isa:?}: {sum} vs {want}"
            );
            // Two threads at once: seeds 1 and 2, and the series is linear in the seed.
            let two = fma_runs(isa, 2).expect("available");
            let want = 3.0 * want;
            assert!(
                (f64::from(two) - want).abs() < 0.05 * want,
                "{isa:?}: {two}"
            );
        }
        let peak = fma_peak(1, 1);
        assert_eq!(peak.map(|p| p.isa), FmaIsa::widest());
        assert!(peak.is_none_or(|p| p.gflops > 0.0));
        assert_eq!(
            FmaIsa::Avx512.flops_per_run(),
            2 * FmaIsa::Avx2Fma.flops_per_run()
        );
    }
}
