//! `f32` `gemm` against the AMX `bf16` kernel (`policies::amx`) on the fused trunk's shapes,
//! one thread. `cargo bench -p ucnc-policies --bench matmul_bf16`; prints GFLOP/s (2 FLOP per
//! multiply-add) and the ratio, median of 7 timings of enough repetitions for 50 ms each; the
//! bf16 figures include rounding the operands (the last two columns: the right operand
//! rounded once beforehand, as the fused kernels do with their weights).

use std::time::Instant;

use ucnc_policies::{amx, fused};

fn time(mut f: impl FnMut()) -> f64 {
    let t0 = Instant::now();
    f();
    let once = t0.elapsed().as_secs_f64().max(1e-7);
    let reps = ((0.05 / once) as usize).max(1);
    let mut v: Vec<f64> = (0..7)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..reps {
                f();
            }
            t.elapsed().as_secs_f64() / reps as f64
        })
        .collect();
    v.sort_by(f64::total_cmp);
    v[3]
}

fn main() {
    if !amx::available() {
        println!("AMX-BF16 is not available on this machine: nothing to compare");
        return;
    }
    println!(
        "| product (m, n, k), layout | f32 gemm GFLOP/s | bf16 AMX GFLOP/s | ratio | bf16, rhs packed once | ratio |"
    );
    println!("|---|---|---|---|---|---|");
    // (name, (m, n, k), lhs transposed, rhs transposed)
    type Case = (&'static str, (usize, usize, usize), bool, bool);
    let cases: [Case; 8] = [
        ("forward x W1, 46 -> 128", (512, 128, 46), false, false),
        ("forward m W2, 128 -> 128", (512, 128, 128), false, false),
        ("forward, 256 -> 256", (512, 256, 256), false, false),
        ("forward, 2048 -> 2048", (512, 2048, 2048), false, false),
        ("backward dW2 = m^T d2, 128", (128, 128, 512), true, false),
        ("backward d1 = d2 W2^T, 128", (512, 128, 128), false, true),
        ("backward dW2, 256", (256, 256, 512), true, false),
        ("backward d1, 256", (512, 256, 256), false, true),
    ];
    for (name, (m, n, k), lt, rt) in cases {
        let lhs: Vec<f32> = (0..m * k)
            .map(|i| ((i % 97) as f32 - 48.0) / 50.0)
            .collect();
        let rhs: Vec<f32> = (0..k * n)
            .map(|i| ((i % 89) as f32 - 44.0) / 45.0)
            .collect();
        let ls = if lt { (1, m) } else { (k, 1) };
        let rs = if rt { (1, k) } else { (n, 1) };
        let mut dst = vec![0f32; m * n];
        let t32 = time(|| {
            fused::matmul_f32(m, n, k, &mut dst, false, &lhs, ls.0, ls.1, &rhs, rs.0, rs.1)
        });
        let t16 =
            time(|| amx::matmul_bf16(m, n, k, &mut dst, false, &lhs, ls.0, ls.1, &rhs, rs.0, rs.1));
        let mut packed = amx::PackedRhs::default();
        packed.pack(k, n, &rhs, rs.0, rs.1);
        let tp = time(|| amx::matmul_packed(m, &mut dst, false, &lhs, ls.0, ls.1, &packed));
        let flop = 2.0 * (m * n * k) as f64;
        println!(
            "| {name} ({m}, {n}, {k}){} | {:.1} | {:.1} | {:.2}x | {:.1} | {:.2}x |",
            match (lt, rt) {
                (true, _) => ", lhs transposed",
                (_, true) => ", rhs transposed",
                _ => "",
            },
            flop / t32 / 1e9,
            flop / t16 / 1e9,
            t32 / t16,
            flop / tp / 1e9,
            t32 / tp
        );
    }
}
