//! Branch-free f32 `exp` that the compiler vectorizes (std's `f32::exp` is a libm call per
//! element and crawls on underflow); used by GELU's gradient, softmax and sigmoid.

/// e^x in f32 (Cephes range reduction + degree-6 polynomial), relative error ≲ 2e-7 for
/// x ∈ [−87, 88]; inputs below −87 give ≈ 0 (not denormals), above 88 saturate near f32::MAX.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // n = round(x / ln 2) by the magic-number trick: adding 1.5·2²³ leaves the rounded
    // integer in the low mantissa bits. No float→int conversion: Rust's saturating `as i32`
    // is scalarized lane by lane (it was ~40% of the GELU-gradient loop), and `f32::floor`
    // is a libm call on baseline x86-64. r = x − n·ln 2 in two parts for accuracy.
    const MAGIC: f32 = 12_582_912.0;
    let shifted = x * std::f32::consts::LOG2_E + MAGIC;
    let n = shifted - MAGIC;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let z = r * r;
    let mut y = 1.987_569_1e-4f32;
    y = y * r + 1.398_199_9e-3;
    y = y * r + 8.333_452e-3;
    y = y * r + 4.166_579_6e-2;
    y = y * r + 1.666_666_5e-1;
    y = y * r + 5e-1;
    let y = y * z + r + 1.0;
    // 2^n through the exponent bits (n ∈ [−126, 127] after the clamp; NaN stays NaN via y).
    let ni = shifted.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    y * f32::from_bits(((ni + 127) as u32) << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_f64_reference() {
        let mut worst = 0.0f64;
        for i in -870_000..=880_000 {
            let x = i as f32 * 1e-4;
            let want = (x as f64).exp();
            let got = exp_f32(x) as f64;
            let rel = (got - want).abs() / want;
            worst = worst.max(rel);
        }
        assert!(worst < 5e-7, "exp_f32 worst relative error {worst}");
        assert!(exp_f32(-1000.0) < 1e-37 && exp_f32(-1000.0) >= 0.0);
        assert!(exp_f32(0.0) == 1.0);
        assert!(exp_f32(f32::NAN).is_nan());
        assert!(exp_f32(88.0).is_finite() && exp_f32(1000.0) > 1e38);
    }
}
