//! `y = W x + b` for a batch of rows, over a transposed weight matrix so that the inner loop
//! runs along contiguous outputs and vectorises without reassociating any sum: every output
//! is accumulated over its inputs in order, whatever the vector width or blocking, so results
//! are the same bits with SSE2 or AVX2 and at any batch size.

/// Outputs accumulated in registers at once.
const OB: usize = 32;
/// Rows that share one pass over the weights.
const RB: usize = 4;

/// `y[r] = wt^T x[r] + b` for the `x.len() / inp` rows of `x`; `wt` is `[inp][out]`.
pub fn affine(wt: &[f32], b: &[f32], inp: usize, out: usize, x: &[f32], y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { affine_avx2(wt, b, inp, out, x, y) };
        return;
    }
    affine_generic(wt, b, inp, out, x, y);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn affine_avx2(wt: &[f32], b: &[f32], inp: usize, out: usize, x: &[f32], y: &mut [f32]) {
    affine_generic(wt, b, inp, out, x, y);
}

#[inline(always)]
fn affine_generic(wt: &[f32], b: &[f32], inp: usize, out: usize, x: &[f32], y: &mut [f32]) {
    debug_assert_eq!(wt.len(), inp * out);
    debug_assert_eq!(b.len(), out);
    let mut xs = x.chunks_exact(inp * RB);
    let mut ys = y.chunks_exact_mut(out * RB);
    for (xb, yb) in (&mut xs).zip(&mut ys) {
        rows::<RB>(wt, b, inp, out, xb, yb);
    }
    for (xr, yr) in xs
        .remainder()
        .chunks_exact(inp)
        .zip(ys.into_remainder().chunks_exact_mut(out))
    {
        rows::<1>(wt, b, inp, out, xr, yr);
    }
}

/// `R` rows at once: each weight loaded is used `R` times.
#[inline(always)]
fn rows<const R: usize>(wt: &[f32], b: &[f32], inp: usize, out: usize, x: &[f32], y: &mut [f32]) {
    let mut o0 = 0;
    while o0 + OB <= out {
        let mut acc = [[0f32; OB]; R];
        for (j, w) in wt.chunks_exact(out).enumerate() {
            let w = &w[o0..o0 + OB];
            for (r, a) in acc.iter_mut().enumerate() {
                let xv = x[r * inp + j];
                for (a, &w) in a.iter_mut().zip(w) {
                    *a += xv * w;
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let yr = &mut y[r * out + o0..r * out + o0 + OB];
            for ((y, &a), &b) in yr.iter_mut().zip(a).zip(&b[o0..o0 + OB]) {
                *y = a + b;
            }
        }
        o0 += OB;
    }
    // The last outputs (all of them for a narrow output layer), one at a time.
    for o in o0..out {
        for r in 0..R {
            let xr = &x[r * inp..(r + 1) * inp];
            let mut a = 0f32;
            for (w, &xv) in wt[o..].iter().step_by(out).zip(xr) {
                a += xv * w;
            }
            y[r * out + o] = a + b[o];
        }
    }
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
                let mut y1 = vec![0f32; n * out];
                affine_generic(&wt, &b, inp, out, &x, &mut y1);
                assert_eq!(y, y1, "the dispatched kernel differs from the generic one");
            }
        }
    }
}
