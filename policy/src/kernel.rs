//! The loops of the forward pass. `y = W x + b` runs over a transposed weight matrix so that
//! the inner loop runs along contiguous outputs and vectorises without reassociating any sum:
//! every output is accumulated over its inputs in order, whatever the vector width or
//! blocking, so results are the same bits with SSE2 or AVX2 and at any batch size. `exp`,
//! `tanh` and the sigmoid are polynomials in plain f32 arithmetic (no libm call, which would
//! stop vectorisation and differs between C libraries), within a few ulp of the exact values.

/// Defines `pub fn $name` twice, compiled for AVX2 and for the baseline target, and calls the
/// AVX2 one when the CPU has it. The arithmetic is the same either way (no fused
/// multiply-add): only the vector width changes.
macro_rules! multiversion {
    ($(#[$m:meta])* pub fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        pub fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn generic($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            fn avx2($($arg: $ty),*) {
                generic($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU supports AVX2, checked just above.
                return unsafe { avx2($($arg),*) };
            }
            generic($($arg),*)
        }
    };
}

multiversion! {
    /// `y[r] = wt^T x[r] + b` for the `x.len() / inp` rows of `x`; `wt` is `[inp][out]`.
    pub fn affine(wt: &[f32], b: &[f32], inp: usize, out: usize, x: &[f32], y: &mut [f32]) {
        debug_assert_eq!((wt.len(), b.len()), (inp * out, out));
        // Four rows share each weight loaded; a lone row keeps more outputs in registers.
        let mut xs = x.chunks_exact(inp * 4);
        let mut ys = y.chunks_exact_mut(out * 4);
        for (xb, yb) in (&mut xs).zip(&mut ys) {
            rows::<4, 16>(wt, b, inp, out, xb, yb);
        }
        for (xr, yr) in xs
            .remainder()
            .chunks_exact(inp)
            .zip(ys.into_remainder().chunks_exact_mut(out))
        {
            rows::<1, 64>(wt, b, inp, out, xr, yr);
        }
    }
}

multiversion! {
    /// `tanh` of every entry, in place.
    pub fn tanh_in_place(x: &mut [f32]) {
        x.iter_mut().for_each(|v| *v = tanh(*v));
    }
}

multiversion! {
    /// One LSTM cell update for the rows of `gates` (`[n][4 * hidden]`, gates i, f, g, o, the
    /// sums of both products and biases): `c = f * c + i * g`, `h = o * tanh(c)`.
    pub fn lstm_cell(gates: &[f32], c: &mut [f32], h: &mut [f32], hidden: usize) {
        for ((g, c), h) in gates
            .chunks_exact(4 * hidden)
            .zip(c.chunks_exact_mut(hidden))
            .zip(h.chunks_exact_mut(hidden))
        {
            let (gi, rest) = g.split_at(hidden);
            let (gf, rest) = rest.split_at(hidden);
            let (gg, go) = rest.split_at(hidden);
            for j in 0..hidden {
                let (i, f) = (sigmoid(gi[j]), sigmoid(gf[j]));
                let (g, o) = (tanh(gg[j]), sigmoid(go[j]));
                let cy = f * c[j] + i * g;
                c[j] = cy;
                h[j] = o * tanh(cy);
            }
        }
    }
}

/// All outputs of `R` rows, `W` outputs at a time (then 8, then 1 for the last ones).
#[inline(always)]
fn rows<const R: usize, const W: usize>(
    wt: &[f32],
    b: &[f32],
    inp: usize,
    out: usize,
    x: &[f32],
    y: &mut [f32],
) {
    let mut o0 = 0;
    while o0 + W <= out {
        block::<R, W>(wt, b, inp, out, x, y, o0);
        o0 += W;
    }
    while o0 + 8 <= out {
        block::<R, 8>(wt, b, inp, out, x, y, o0);
        o0 += 8;
    }
    while o0 < out {
        block::<R, 1>(wt, b, inp, out, x, y, o0);
        o0 += 1;
    }
}

/// Outputs `o0..o0 + W` of `R` rows, accumulated in registers over the inputs in order.
#[inline(always)]
fn block<const R: usize, const W: usize>(
    wt: &[f32],
    b: &[f32],
    inp: usize,
    out: usize,
    x: &[f32],
    y: &mut [f32],
    o0: usize,
) {
    let xr: [&[f32]; R] = std::array::from_fn(|r| &x[r * inp..(r + 1) * inp]);
    let mut acc = [[0f32; W]; R];
    for (j, w) in wt.chunks_exact(out).take(inp).enumerate() {
        let w = &w[o0..o0 + W];
        for (a, xr) in acc.iter_mut().zip(&xr) {
            let xv = xr[j];
            for (a, &w) in a.iter_mut().zip(w) {
                *a += xv * w;
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        let yr = &mut y[r * out + o0..r * out + o0 + W];
        for ((y, &a), &b) in yr.iter_mut().zip(a).zip(&b[o0..o0 + W]) {
            *y = a + b;
        }
    }
}

/// `e^x` (Cephes' `expf`): `x = n ln 2 + r`, a degree-6 polynomial in `r`, then `2^n` by
/// exponent bits. Saturates to `e^88` and `e^-87` outside that range.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let t = x * std::f32::consts::LOG2_E + 0.5;
    // floor(t) by truncation (vectorises without SSE4.1's round).
    let mut n = t as i32;
    if (n as f32) > t {
        n -= 1;
    }
    let nf = n as f32;
    let r = x - nf * 0.693_359_4 - nf * -2.121_944_4e-4;
    let z = r * r;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 5.000_000_1e-1;
    let y = p * z + r + 1.0;
    y * f32::from_bits(((n + 127) as u32) << 23)
}

/// `tanh` (Cephes' `tanhf`): an odd polynomial below 0.625, `1 - 2 / (e^2|x| + 1)` above.
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let a = x.abs();
    let z = x * x;
    let small =
        ((((-5.704_988_7e-3 * z + 2.063_908_9e-2) * z - 5.373_971_6e-2) * z + 1.333_144_2e-1) * z
            - 3.333_328_2e-1)
            * z
            * x
            + x;
    let large = (1.0 - 2.0 / (exp(2.0 * a) + 1.0)).copysign(x);
    if a < 0.625 {
        small
    } else {
        large
    }
}

#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(w: &[f32], b: &[f32], inp: usize, out: usize, x: &[f32]) -> Vec<f32> {
        // `w` is `[out][inp]`, as stored; each sum in input order, then the bias.
        x.chunks_exact(inp)
            .flat_map(|xr| {
                (0..out).map(move |o| {
                    let mut a = 0f32;
                    for j in 0..inp {
                        a += xr[j] * w[o * inp + j];
                    }
                    a + b[o]
                })
            })
            .collect()
    }

    /// Largest error of `f` against `exact` over `[lo, hi]`, relative above 1e-3 in
    /// magnitude and absolute below.
    fn worst(f: impl Fn(f32) -> f32, exact: impl Fn(f64) -> f64, lo: f32, hi: f32) -> f64 {
        let steps = 200_000;
        (0..=steps)
            .map(|k| {
                let x = lo + (hi - lo) * k as f32 / steps as f32;
                let (got, want) = (f(x) as f64, exact(x as f64));
                (got - want).abs() / want.abs().max(1e-3)
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn the_polynomials_are_within_a_few_ulp() {
        // f32's ulp is 6e-8 relative at most.
        assert!(worst(exp, f64::exp, -80.0, 80.0) < 3e-7);
        assert!(worst(tanh, f64::tanh, -12.0, 12.0) < 3e-7);
        assert!(worst(sigmoid, |x| 1.0 / (1.0 + (-x).exp()), -30.0, 30.0) < 3e-7);
        assert_eq!((tanh(0.0), tanh(50.0), tanh(-50.0)), (0.0, 1.0, -1.0));
        // Saturated, not overflowed: e^88 at most.
        assert!(sigmoid(-200.0) < 1e-38 && sigmoid(200.0) == 1.0);
        assert!(exp(1000.0).is_finite() && exp(-1000.0) >= 0.0);
        let mut v: Vec<f32> = (0..37).map(|k| k as f32 / 3.0 - 6.0).collect();
        let want: Vec<f32> = v.iter().map(|&x| tanh(x)).collect();
        tanh_in_place(&mut v);
        assert_eq!(
            v, want,
            "the dispatched loop differs from the scalar function"
        );
    }

    #[test]
    fn every_blocking_gives_the_bits_of_the_plain_sum() {
        // Widths around the block sizes, batches around the row blocking.
        for &(inp, out) in &[(7, 70), (64, 256), (3, 6), (64, 7), (33, 32)] {
            let w: Vec<f32> = (0..inp * out)
                .map(|k| ((k * 37 % 101) as f32 - 50.0) / 37.0)
                .collect();
            let b: Vec<f32> = (0..out).map(|k| (k as f32 - 3.0) / 7.0).collect();
            let mut wt = vec![0f32; inp * out];
            for o in 0..out {
                for j in 0..inp {
                    wt[j * out + o] = w[o * inp + j];
                }
            }
            for n in [1, 3, 4, 5, 9] {
                let x: Vec<f32> = (0..n * inp)
                    .map(|k| ((k * 13 % 29) as f32 - 14.0) / 9.0)
                    .collect();
                let mut y = vec![f32::NAN; n * out];
                affine(&wt, &b, inp, out, &x, &mut y);
                let want = reference(&w, &b, inp, out, &x);
                assert!(
                    y.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{inp}x{out} at batch {n}"
                );
            }
        }
    }
}
