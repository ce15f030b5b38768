//! The encoder's transformer blocks on the CPU as a few fused passes over reused f32 buffers:
//! gemm straight on strided views (q, k, v read in place from the qkv rows, no permute copies),
//! attention in query-row blocks whose scores stay in cache, and single passes for LayerNorm,
//! bias + exact GELU and bias + LayerScale + residual, compiled for AVX-512 or AVX2 + FMA and
//! picked at run time. candle's op-by-op path spends half its time outside the matrix products
//! here (zeroed outputs, copies, single-threaded elementwise ops); this path is what
//! [`crate::Encoder`] runs on the CPU. Written by hand because no crate fuses these for candle.

use std::cell::RefCell;

use rayon::prelude::*;

use crate::matmul::{Strided, gemm_strided};

/// LayerNorm epsilon of DINOv2.
pub(crate) const LN_EPS: f32 = 1e-6;

/// Query rows per attention task: 128 rows of scores (about 0.7 MB at 518 x 518) stay in L2.
const QUERY_BLOCK: usize = 128;

/// One pre-norm ViT block's weights, row-major, linear weights stored as (in, out); LayerNorms
/// as (weight, bias). Also what export writes into the ONNX graph.
#[derive(Debug, Clone)]
pub struct FusedBlock {
    pub norm1: (Vec<f32>, Vec<f32>),
    /// (dim, 3 dim): columns q, k, v, each split into heads.
    pub qkv_w: Vec<f32>,
    pub qkv_b: Vec<f32>,
    pub proj_w: Vec<f32>,
    pub proj_b: Vec<f32>,
    pub ls1: Vec<f32>,
    pub norm2: (Vec<f32>, Vec<f32>),
    pub fc1_w: Vec<f32>,
    pub fc1_b: Vec<f32>,
    pub fc2_w: Vec<f32>,
    pub fc2_b: Vec<f32>,
    pub ls2: Vec<f32>,
}

/// Token layout of one forward pass: `batch` sequences of `tokens` rows of width `dim`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Shape {
    pub batch: usize,
    pub tokens: usize,
    pub dim: usize,
    pub heads: usize,
}

impl Shape {
    fn rows(&self) -> usize {
        self.batch * self.tokens
    }

    fn head_dim(&self) -> usize {
        self.dim / self.heads
    }
}

/// Buffers reused across blocks.
#[derive(Debug, Default)]
pub(crate) struct Scratch {
    normed: Vec<f32>,
    qkv: Vec<f32>,
    heads_out: Vec<f32>,
    attn: Vec<f32>,
    branch: Vec<f32>,
    hidden: Vec<f32>,
}

fn sized(buf: &mut Vec<f32>, len: usize) -> &mut [f32] {
    buf.resize(len, 0.0);
    &mut buf[..len]
}

impl FusedBlock {
    /// x <- x + ls1 attn(norm1(x)); x <- x + ls2 mlp(norm2(x)) (DINOv2's block), in place.
    pub(crate) fn forward(&self, x: &mut [f32], shape: Shape, s: &mut Scratch) {
        let (rows, c) = (shape.rows(), shape.dim);
        assert_eq!(x.len(), rows * c, "token buffer does not match the shape");
        let normed = sized(&mut s.normed, rows * c);
        layer_norm(x, &self.norm1.0, &self.norm1.1, normed);
        let qkv = sized(&mut s.qkv, rows * 3 * c);
        linear(normed, &self.qkv_w, c, 3 * c, qkv);
        add_bias_rows(qkv, &self.qkv_b);
        let heads_out = sized(&mut s.heads_out, rows * c);
        attention(qkv, shape, heads_out);
        let attn = sized(&mut s.attn, rows * c);
        merge_heads(heads_out, shape, attn);
        let branch = sized(&mut s.branch, rows * c);
        linear(attn, &self.proj_w, c, c, branch);
        add_scaled_residual(x, branch, &self.proj_b, &self.ls1);

        let normed = sized(&mut s.normed, rows * c);
        layer_norm(x, &self.norm2.0, &self.norm2.1, normed);
        let hidden_dim = self.fc1_b.len();
        let hidden = sized(&mut s.hidden, rows * hidden_dim);
        linear(normed, &self.fc1_w, c, hidden_dim, hidden);
        bias_gelu_rows(hidden, &self.fc1_b);
        let branch = sized(&mut s.branch, rows * c);
        linear(hidden, &self.fc2_w, hidden_dim, c, branch);
        add_scaled_residual(x, branch, &self.fc2_b, &self.ls2);
    }
}

/// A read-only strided matrix: element (i, j) at `data[i * rs + j * cs]`.
#[derive(Debug, Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    fn new(data: &'a [f32], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        assert!(rows > 0 && cols > 0, "empty matrix");
        assert!(
            (rows - 1) * rs + (cols - 1) * cs < data.len(),
            "a {rows} x {cols} view with strides ({rs}, {cs}) overruns {} elements",
            data.len()
        );
        Self {
            data,
            rows,
            cols,
            rs,
            cs,
        }
    }
}

/// dst = beta lhs rhs, dst row-major with row stride `dst_rs`; gemm on `threads` threads.
fn matmul(dst: &mut [f32], dst_rs: usize, lhs: View, rhs: View, beta: f32, threads: usize) {
    let view = |v: View| Strided {
        offset: 0,
        rows: v.rows,
        cols: v.cols,
        rs: v.rs,
        cs: v.cs,
    };
    let dst_view = Strided {
        offset: 0,
        rows: lhs.rows,
        cols: rhs.cols,
        rs: dst_rs,
        cs: 1,
    };
    let operands = ((lhs.data, view(lhs)), (rhs.data, view(rhs)));
    gemm_strided(dst, dst_view, false, operands.0, operands.1, beta, threads);
}

/// out = x W for row-major x (rows, k) and W (k, n), on all threads.
fn linear(x: &[f32], w: &[f32], k: usize, n: usize, out: &mut [f32]) {
    let rows = x.len() / k;
    matmul(
        out,
        n,
        View::new(x, rows, k, k, 1),
        View::new(w, k, n, n, 1),
        1.0,
        rayon::current_num_threads(),
    );
}

thread_local! {
    static SCORES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Multi-head self-attention from the qkv rows (q scaled by 1/sqrt(d) through the product) into
/// `out` laid out (batch, heads, tokens, head_dim); tasks are (sequence, head, query block).
fn attention(qkv: &[f32], shape: Shape, out: &mut [f32]) {
    let (n, c, hd) = (shape.tokens, shape.dim, shape.head_dim());
    let scale = 1.0 / (hd as f32).sqrt();
    out.par_chunks_mut(n * hd)
        .enumerate()
        .for_each(|(bh, head_out)| {
            let (b, h) = (bh / shape.heads, bh % shape.heads);
            let seq = &qkv[b * n * 3 * c..(b + 1) * n * 3 * c];
            let keys = View::new(&seq[c + h * hd..], hd, n, 1, 3 * c);
            let values = View::new(&seq[2 * c + h * hd..], n, hd, 3 * c, 1);
            head_out
                .par_chunks_mut(QUERY_BLOCK * hd)
                .enumerate()
                .for_each(|(qb, block_out)| {
                    let q0 = qb * QUERY_BLOCK;
                    let rows = block_out.len() / hd;
                    let queries = View::new(&seq[q0 * 3 * c + h * hd..], rows, hd, 3 * c, 1);
                    SCORES.with_borrow_mut(|scores| {
                        let scores = sized(scores, rows * n);
                        matmul(scores, n, queries, keys, scale, 1);
                        softmax_rows(scores, n);
                        matmul(
                            block_out,
                            hd,
                            View::new(scores, rows, n, n, 1),
                            values,
                            1.0,
                            1,
                        );
                    });
                });
        });
}

/// (batch, heads, tokens, head_dim) -> (batch, tokens, heads head_dim).
fn merge_heads(heads_out: &[f32], shape: Shape, out: &mut [f32]) {
    let (n, c, hd) = (shape.tokens, shape.dim, shape.head_dim());
    out.par_chunks_mut(c).enumerate().for_each(|(row, dst)| {
        let (b, t) = (row / n, row % n);
        for (h, d) in dst.chunks_exact_mut(hd).enumerate() {
            let src = ((b * shape.heads + h) * n + t) * hd;
            d.copy_from_slice(&heads_out[src..src + hd]);
        }
    });
}

/// The patch tokens (all but the cls token) of (batch, tokens, dim) rows as (batch, dim, h w).
pub(crate) fn patch_tokens_to_chw(rows: &[f32], shape: Shape) -> Vec<f32> {
    let (n, c) = (shape.tokens, shape.dim);
    let patches = n - 1;
    let mut out = vec![0.0f32; shape.batch * c * patches];
    out.par_chunks_mut(patches)
        .enumerate()
        .for_each(|(bc, dst)| {
            let (b, ch) = (bc / c, bc % c);
            for (t, d) in dst.iter_mut().enumerate() {
                *d = rows[(b * n + 1 + t) * c + ch];
            }
        });
    out
}

/// Rows per parallel task of the elementwise passes.
const ROWS_PER_TASK: usize = 32;

/// LayerNorm (eps 1e-6) of each row of `x` into `out`.
pub(crate) fn layer_norm(x: &[f32], weight: &[f32], bias: &[f32], out: &mut [f32]) {
    let c = weight.len();
    out.par_chunks_mut(c * ROWS_PER_TASK)
        .zip(x.par_chunks(c * ROWS_PER_TASK))
        .for_each(|(o, x)| layer_norm_rows(x, weight, bias, o));
}

/// x += ls * (branch + bias) per row (LayerScale after the projection's bias, then the residual).
fn add_scaled_residual(x: &mut [f32], branch: &[f32], bias: &[f32], ls: &[f32]) {
    let c = bias.len();
    x.par_chunks_mut(c * ROWS_PER_TASK)
        .zip(branch.par_chunks(c * ROWS_PER_TASK))
        .for_each(|(x, p)| scaled_residual_rows(x, p, bias, ls));
}

fn add_bias_rows(x: &mut [f32], bias: &[f32]) {
    let c = bias.len();
    x.par_chunks_mut(c * ROWS_PER_TASK).for_each(|rows| {
        for row in rows.chunks_exact_mut(c) {
            for (a, b) in row.iter_mut().zip(bias) {
                *a += b;
            }
        }
    });
}

fn bias_gelu_rows(x: &mut [f32], bias: &[f32]) {
    let c = bias.len();
    x.par_chunks_mut(c * ROWS_PER_TASK)
        .for_each(|rows| bias_gelu(rows, bias));
}

/// Softmax of each `n`-long row of `scores`, in place.
pub(crate) fn softmax_rows(scores: &mut [f32], n: usize) {
    for row in scores.chunks_exact_mut(n) {
        softmax(row);
    }
}

/// Defines `fn $name(args)` running `$body` compiled for AVX-512F or AVX2 + FMA where the CPU has
/// them (picked at run time), portable otherwise: the default x86-64 target (SSE2) cannot
/// vectorise `floor`, float-to-int conversions or FMAs.
macro_rules! simd_kernel {
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$doc])*
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn kernel($($arg: $ty),*) $body

            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn avx512($($arg: $ty),*) {
                    kernel($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn avx2($($arg: $ty),*) {
                    kernel($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    #[allow(unsafe_code)]
                    // SAFETY: the CPU has AVX-512F (checked above); the kernel is safe code.
                    unsafe {
                        return avx512($($arg),*);
                    }
                }
                if std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                {
                    #[allow(unsafe_code)]
                    // SAFETY: the CPU has AVX2 and FMA (checked above); the kernel is safe code.
                    unsafe {
                        return avx2($($arg),*);
                    }
                }
            }
            kernel($($arg),*)
        }
    };
}

/// Lanes of the vectorised reductions (one AVX-512 register).
const LANES: usize = 16;

/// Sum of `f(v)` over `v` in `LANES` partial sums, so the loop vectorises.
#[inline(always)]
fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let mut chunks = v.chunks_exact(LANES);
    for chunk in &mut chunks {
        for (a, &x) in acc.iter_mut().zip(chunk) {
            *a += f(x);
        }
    }
    let tail: f32 = chunks.remainder().iter().map(|&x| f(x)).sum();
    acc.iter().sum::<f32>() + tail
}

simd_kernel! {
    /// LayerNorm of whole rows (width = `weight.len()`): two-pass mean and variance.
    fn layer_norm_rows(x: &[f32], weight: &[f32], bias: &[f32], out: &mut [f32]) {
        let c = weight.len();
        for (x, out) in x.chunks_exact(c).zip(out.chunks_exact_mut(c)) {
            let mean = lane_sum(x, |v| v) / c as f32;
            let var = lane_sum(x, |v| (v - mean) * (v - mean)) / c as f32;
            let rstd = 1.0 / (var + LN_EPS).sqrt();
            for (((o, &v), &w), &b) in out.iter_mut().zip(x).zip(weight).zip(bias) {
                *o = (v - mean) * rstd * w + b;
            }
        }
    }
}

simd_kernel! {
    /// x += ls * (p + bias), whole rows.
    fn scaled_residual_rows(x: &mut [f32], p: &[f32], bias: &[f32], ls: &[f32]) {
        let c = bias.len();
        for (x, p) in x.chunks_exact_mut(c).zip(p.chunks_exact(c)) {
            for (((x, &p), &b), &l) in x.iter_mut().zip(p).zip(bias).zip(ls) {
                *x += l * (p + b);
            }
        }
    }
}

simd_kernel! {
    /// x <- GELU(x + bias), exact (erf) GELU, whole rows.
    fn bias_gelu(x: &mut [f32], bias: &[f32]) {
        let c = bias.len();
        for row in x.chunks_exact_mut(c) {
            for (a, &b) in row.iter_mut().zip(bias) {
                *a = gelu(*a + b);
            }
        }
    }
}

simd_kernel! {
    /// Softmax of one row in place: max, exponentials and their sum, scaling.
    fn softmax(row: &mut [f32]) {
        let mut lanes = [f32::NEG_INFINITY; LANES];
        let mut chunks = row.chunks_exact(LANES);
        for chunk in &mut chunks {
            for (m, &x) in lanes.iter_mut().zip(chunk) {
                *m = if x > *m { x } else { *m };
            }
        }
        let max = chunks
            .remainder()
            .iter()
            .chain(&lanes)
            .fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m });
        let mut sums = [0.0f32; LANES];
        let mut chunks = row.chunks_exact_mut(LANES);
        for chunk in &mut chunks {
            for (s, a) in sums.iter_mut().zip(chunk) {
                *a = exp_f32(*a - max);
                *s += *a;
            }
        }
        let mut sum: f32 = sums.iter().sum();
        for a in chunks.into_remainder() {
            *a = exp_f32(*a - max);
            sum += *a;
        }
        let inv = 1.0 / sum;
        for a in row.iter_mut() {
            *a *= inv;
        }
    }
}

/// Exact GELU, x Phi(x) = x (1 + erf(x / sqrt 2)) / 2.
#[inline(always)]
fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2))
}

/// erf to 1.5e-7 (Abramowitz and Stegun 7.1.26), branch-free.
#[inline(always)]
fn erf(x: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = ((((1.061_405_4 * t - 1.453_152) * t + 1.421_413_8) * t - 0.284_496_74) * t
        + 0.254_829_6)
        * t;
    let y = 1.0 - poly * exp_f32(-x * x);
    if x >= 0.0 { y } else { -y }
}

/// e^x in f32 as Cephes' `expf` (reduction by ln 2 in two parts, degree-6 polynomial; within
/// 2 ulp of libm on [-87, 88]), branch-free so loops over it vectorise. Inputs are clamped to
/// [-87, 88] (e^-87 = 1.6e-38 stands in for smaller results).
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r * r + r + 1.0;
    // 2^n from the bits of n + 127 + 2^23, whose mantissa holds n + 127 as an integer: a
    // float-to-int cast would be scalarised (Rust's casts saturate and map NaN to 0).
    let biased = (n + (127.0 + 8_388_608.0)).to_bits();
    y * f32::from_bits(biased << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_f32_matches_libm_within_two_ulp() {
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (exp_f32(x), x.exp());
            let ulp = (i64::from(b.to_bits()) - i64::from(a.to_bits())).abs();
            assert!(ulp <= 2, "x = {x}: {a} vs {b} ({ulp} ulp)");
            x += 0.0137;
        }
    }

    #[test]
    fn dispatched_kernels_match_scalar_formulas() {
        // Odd widths exercise the remainders of the 16-lane loops.
        let c = 37;
        let x: Vec<f32> = (0..5 * c)
            .map(|i| ((i * 7919) % 113) as f32 / 14.0 - 4.0)
            .collect();
        let w: Vec<f32> = (0..c).map(|i| 0.5 + i as f32 / 50.0).collect();
        let b: Vec<f32> = (0..c).map(|i| i as f32 / 100.0 - 0.2).collect();

        let mut out = vec![0.0; x.len()];
        layer_norm(&x, &w, &b, &mut out);
        for (row, o) in x.chunks(c).zip(out.chunks(c)) {
            let mean = row.iter().map(|&v| f64::from(v)).sum::<f64>() / c as f64;
            let var = row
                .iter()
                .map(|&v| (f64::from(v) - mean).powi(2))
                .sum::<f64>()
                / c as f64;
            for i in 0..c {
                let want = (f64::from(row[i]) - mean) / (var + 1e-6).sqrt() * f64::from(w[i])
                    + f64::from(b[i]);
                assert!((f64::from(o[i]) - want).abs() < 1e-5, "{} vs {want}", o[i]);
            }
        }

        let mut s = x.clone();
        softmax_rows(&mut s, c);
        for (row, p) in x.chunks(c).zip(s.chunks(c)) {
            let max = row.iter().copied().fold(f32::MIN, f32::max);
            let sum: f64 = row.iter().map(|&v| f64::from(v - max).exp()).sum();
            for (&v, &q) in row.iter().zip(p) {
                let want = f64::from(v - max).exp() / sum;
                assert!((f64::from(q) - want).abs() < 1e-6, "{q} vs {want}");
            }
        }

        let mut g = x.clone();
        bias_gelu_rows(&mut g, &b);
        for (i, (&v, &y)) in x.iter().zip(&g).enumerate() {
            let z = f64::from(v + b[i % c]);
            let want = 0.5 * z * (1.0 + libm_erf(z / std::f64::consts::SQRT_2));
            assert!(
                (f64::from(y) - want).abs() < 2e-6 * (1.0 + z.abs()),
                "{y} vs {want}"
            );
        }
    }

    /// erf by its Taylor series, to about 1e-12 for |x| < 3.
    fn libm_erf(x: f64) -> f64 {
        assert!(x.abs() < 3.0, "{x}");
        let (mut term, mut sum, mut k) = (x, x, 0.0f64);
        while term.abs() > 1e-17 {
            k += 1.0;
            term *= -x * x / k;
            sum += term / (2.0 * k + 1.0);
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }
}
