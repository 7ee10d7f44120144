//! Seeded pseudo-random numbers (xoshiro256**, seeded through splitmix64) and the tensor
//! initializers built on them (uniform, normal, PyTorch's default `Linear`/`Conv` init).

use crate::Tensor;

/// A seeded xoshiro256** generator; [`Rng::fork`] splits off independent streams.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rng {
    s: [u64; 4],
    /// The second Box–Muller value, kept for the next [`Rng::normal`] call (stored as bits).
    spare: Option<u32>,
}

/// One splitmix64 step (used to expand a seed into the 256-bit state).
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Rng {
    /// A generator whose whole stream is determined by `seed`.
    pub fn new(seed: u64) -> Rng {
        let mut sm = seed;
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Rng { s, spare: None }
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// A uniform f32 in [0, 1) with 24 random bits.
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// A uniform f64 in [0, 1) with 53 random bits.
    pub fn uniform_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// A uniform f32 in [lo, hi) (returns `lo` when rounding would land on `hi`).
    pub fn uniform_range(&mut self, lo: f32, hi: f32) -> f32 {
        let r = (lo as f64 + (hi as f64 - lo as f64) * self.uniform_f64()) as f32;
        if r < hi {
            r
        } else {
            lo
        }
    }

    /// A standard normal f32 (Box–Muller; the second value of each pair is cached).
    pub fn normal(&mut self) -> f32 {
        if let Some(bits) = self.spare.take() {
            return f32::from_bits(bits);
        }
        // u1 in (0, 1] so that ln(u1) is finite.
        let u1 = 1.0 - self.uniform_f64();
        let u2 = self.uniform_f64();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(((r * th.sin()) as f32).to_bits());
        (r * th.cos()) as f32
    }

    /// A uniform integer in `0..n` without modulo bias (Lemire's method); panics if `n == 0`.
    pub fn below(&mut self, n: usize) -> usize {
        assert!(n > 0, "Rng::below: n must be positive");
        let n = n as u64;
        let mut m = (self.next_u64() as u128) * (n as u128);
        if (m as u64) < n {
            // Reject the few low products that would bias the result.
            let threshold = n.wrapping_neg() % n;
            while (m as u64) < threshold {
                m = (self.next_u64() as u128) * (n as u128);
            }
        }
        (m >> 64) as usize
    }

    /// Shuffles `xs` in place (Fisher–Yates), every permutation equally likely.
    pub fn shuffle<T>(&mut self, xs: &mut [T]) {
        for i in (1..xs.len()).rev() {
            let j = self.below(i + 1);
            xs.swap(i, j);
        }
    }

    /// Splits off an independent stream: the child continues from the current state and
    /// `self` jumps 2^128 steps ahead, so the two never overlap in practice.
    pub fn fork(&mut self) -> Rng {
        let child = Rng {
            s: self.s,
            spare: None,
        };
        self.jump();
        child
    }

    /// Advances the state by 2^128 steps (the xoshiro256 jump polynomial).
    fn jump(&mut self) {
        const JUMP: [u64; 4] = [
            0x180e_c6d3_3cfd_0aba,
            0xd5a6_1266_f0c9_392c,
            0xa958_2618_e03f_c9aa,
            0x39ab_dc45_29b1_661c,
        ];
        let mut acc = [0u64; 4];
        for &j in &JUMP {
            for b in 0..64 {
                if j & (1u64 << b) != 0 {
                    for (a, s) in acc.iter_mut().zip(&self.s) {
                        *a ^= *s;
                    }
                }
                self.next_u64();
            }
        }
        self.s = acc;
        self.spare = None;
    }
}

/// A tensor of independent U[lo, hi) values.
pub fn uniform_tensor(rng: &mut Rng, shape: &[usize], lo: f32, hi: f32) -> Tensor {
    Tensor::from_fn(shape, |_| rng.uniform_range(lo, hi))
}

/// A tensor of independent N(mean, std²) values.
pub fn normal_tensor(rng: &mut Rng, shape: &[usize], mean: f32, std: f32) -> Tensor {
    Tensor::from_fn(shape, |_| mean + std * rng.normal())
}

/// PyTorch's default init for a layer with `fan_in` inputs: weight and bias U(−b, b), b = 1/√fan_in
/// (kaiming_uniform with a = √5 gives exactly this bound for the weight).
fn fan_in_init(rng: &mut Rng, w_shape: &[usize], out: usize, fan_in: usize) -> (Tensor, Tensor) {
    let bound = if fan_in > 0 {
        1.0 / (fan_in as f32).sqrt()
    } else {
        0.0
    };
    let w = uniform_tensor(rng, w_shape, -bound, bound);
    let b = uniform_tensor(rng, &[out], -bound, bound);
    (w, b)
}

/// PyTorch `nn.Linear` default init: weight `[out_f, in_f]` and bias `[out_f]`, both
/// U(−1/√in_f, 1/√in_f). The weight is drawn first, then the bias.
pub fn linear_init(rng: &mut Rng, out_f: usize, in_f: usize) -> (Tensor, Tensor) {
    fan_in_init(rng, &[out_f, in_f], out_f, in_f)
}

/// PyTorch `nn.Conv*d` default init with fan_in = `in_c · kernel_elems`: weight returned flat as
/// `[out_c, in_c · kernel_elems]` (reshape it, e.g. to `[out_c, in_c, kh, kw]`), bias `[out_c]`.
pub fn conv_init(
    rng: &mut Rng,
    out_c: usize,
    in_c: usize,
    kernel_elems: usize,
) -> (Tensor, Tensor) {
    let fan_in = in_c * kernel_elems;
    fan_in_init(rng, &[out_c, fan_in], out_c, fan_in)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mean_var(xs: &[f32]) -> (f64, f64) {
        let n = xs.len() as f64;
        let m = xs.iter().map(|&x| x as f64).sum::<f64>() / n;
        let v = xs.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n;
        (m, v)
    }

    #[test]
    fn deterministic_and_seed_dependent() {
        let mut a = Rng::new(42);
        let mut b = Rng::new(42);
        let mut c = Rng::new(43);
        let xa: Vec<u64> = (0..16).map(|_| a.next_u64()).collect();
        let xb: Vec<u64> = (0..16).map(|_| b.next_u64()).collect();
        let xc: Vec<u64> = (0..16).map(|_| c.next_u64()).collect();
        assert_eq!(xa, xb);
        assert_ne!(xa, xc);
        let ta = normal_tensor(&mut Rng::new(5), &[3, 4], 0.0, 1.0);
        let tb = normal_tensor(&mut Rng::new(5), &[3, 4], 0.0, 1.0);
        assert_eq!(ta, tb);
    }

    #[test]
    fn xoshiro_reference_values() {
        // xoshiro256** from state [1, 2, 3, 4] (reference implementation's first outputs).
        let mut r = Rng {
            s: [1, 2, 3, 4],
            spare: None,
        };
        let got: Vec<u64> = (0..3).map(|_| r.next_u64()).collect();
        assert_eq!(got, vec![11520, 0, 1509978240]);
    }

    #[test]
    fn uniform_bounds_and_moments() {
        let mut r = Rng::new(1);
        let xs: Vec<f32> = (0..200_000).map(|_| r.uniform()).collect();
        assert!(xs.iter().all(|&x| (0.0..1.0).contains(&x)));
        let (m, v) = mean_var(&xs);
        assert!((m - 0.5).abs() < 0.005, "mean {m}");
        assert!((v - 1.0 / 12.0).abs() < 0.002, "var {v}");
        let ys: Vec<f32> = (0..10_000).map(|_| r.uniform_range(-3.0, -1.0)).collect();
        assert!(ys.iter().all(|&y| (-3.0..-1.0).contains(&y)));
        let (m, _) = mean_var(&ys);
        assert!((m + 2.0).abs() < 0.03, "mean {m}");
    }

    #[test]
    fn normal_moments() {
        let mut r = Rng::new(2);
        let t = normal_tensor(&mut r, &[100_000], 1.5, 2.0);
        let (m, v) = mean_var(t.data());
        assert!((m - 1.5).abs() < 0.03, "mean {m}");
        assert!((v - 4.0).abs() < 0.1, "var {v}");
        assert!(t.data().iter().all(|x| x.is_finite()));
    }

    #[test]
    fn below_and_shuffle() {
        let mut r = Rng::new(3);
        let mut counts = [0usize; 7];
        for _ in 0..70_000 {
            counts[r.below(7)] += 1;
        }
        for c in counts {
            assert!((9_000..11_000).contains(&c), "counts {counts:?}");
        }
        assert_eq!(r.below(1), 0);
        let mut xs: Vec<usize> = (0..50).collect();
        r.shuffle(&mut xs);
        assert_ne!(xs, (0..50).collect::<Vec<_>>());
        let mut sorted = xs.clone();
        sorted.sort();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());
    }

    #[test]
    fn fork_gives_distinct_deterministic_streams() {
        let mut p1 = Rng::new(9);
        let mut p2 = Rng::new(9);
        let mut c1 = p1.fork();
        let mut c2 = p2.fork();
        let a: Vec<u64> = (0..8).map(|_| c1.next_u64()).collect();
        let b: Vec<u64> = (0..8).map(|_| p1.next_u64()).collect();
        assert_ne!(a, b);
        assert_eq!(a, (0..8).map(|_| c2.next_u64()).collect::<Vec<_>>());
        assert_eq!(b, (0..8).map(|_| p2.next_u64()).collect::<Vec<_>>());
        let mut c3 = p1.fork();
        let d: Vec<u64> = (0..8).map(|_| c3.next_u64()).collect();
        assert_ne!(a, d);
    }

    #[test]
    fn pytorch_default_init_bounds() {
        let mut r = Rng::new(4);
        let (w, b) = linear_init(&mut r, 64, 16);
        assert_eq!(w.shape(), &[64, 16]);
        assert_eq!(b.shape(), &[64]);
        let bound = 0.25;
        assert!(w.data().iter().chain(b.data()).all(|x| x.abs() < bound));
        // U(-b, b) has variance b²/3.
        let (_, v) = mean_var(w.data());
        assert!(
            (v - bound as f64 * bound as f64 / 3.0).abs() < 0.004,
            "var {v}"
        );
        let (w, b) = conv_init(&mut r, 8, 3, 9);
        assert_eq!(w.shape(), &[8, 27]);
        assert_eq!(b.shape(), &[8]);
        let bound = 1.0 / 27f32.sqrt();
        assert!(w.data().iter().chain(b.data()).all(|x| x.abs() < bound));
        assert!(w.data().iter().any(|x| x.abs() > 0.5 * bound));
    }
}
