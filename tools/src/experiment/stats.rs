//! Summary statistics of success rates over training seeds: mean, sample standard deviation,
//! 95% intervals (Student t over seed means; Wilson for one seed's pooled episodes), and the
//! "within noise" rule (overlapping intervals are never called a win).

use serde::{Deserialize, Serialize};

/// Two-sided 97.5% quantiles of Student's t for 1..=30 degrees of freedom.
const T975: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
];

/// z of a two-sided 95% normal interval.
const Z95: f64 = 1.959_964;

/// The 0.975 quantile of Student's t with `df` ≥ 1 degrees of freedom (the normal quantile
/// plus the first two terms of its Cornish–Fisher expansion beyond the table).
pub fn t975(df: usize) -> f64 {
    assert!(df >= 1, "t quantile needs at least one degree of freedom");
    if df <= T975.len() {
        return T975[df - 1];
    }
    let (z, n) = (Z95, df as f64);
    z + (z.powi(3) + z) / (4.0 * n)
        + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * n * n)
}

/// How an interval was computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IntervalMethod {
    /// Student t over the per-seed success rates (two or more seeds).
    T,
    /// Wilson score interval of the pooled episodes of a single seed.
    Wilson,
}

/// Success over training seeds of one (task, demo, variant, arch, eval variant) group.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Success rate per training seed.
    pub per_seed: Vec<f64>,
    /// Mean over seeds.
    pub mean: f64,
    /// Sample standard deviation over seeds (0 for one seed).
    pub std: f64,
    /// 95% interval, clipped to [0, 1].
    pub low: f64,
    /// Upper end of the 95% interval.
    pub high: f64,
    /// t (several seeds) or Wilson (one seed).
    pub method: IntervalMethod,
}

/// Wilson score interval (95%) of `successes` out of `n` trials.
pub fn wilson(successes: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (successes as f64, n as f64);
    let p = k / n;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n;
    let center = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((center - half).max(0.0), (center + half).min(1.0))
}

/// Mean and sample standard deviation (n − 1; 0 for a single value).
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n.max(1.0);
    if v.len() < 2 {
        return (mean, 0.0);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

impl Summary {
    /// Summary of per-seed rates; `pooled` = (successes, episodes) of the single seed, used
    /// for the Wilson interval when there is one seed. None for no seeds.
    pub fn of(per_seed: &[f64], pooled: (usize, usize)) -> Option<Summary> {
        if per_seed.is_empty() {
            return None;
        }
        let (mean, std) = mean_std(per_seed);
        let (low, high, method) = if per_seed.len() == 1 {
            let (l, h) = wilson(pooled.0, pooled.1);
            (l, h, IntervalMethod::Wilson)
        } else {
            let n = per_seed.len();
            let half = t975(n - 1) * std / (n as f64).sqrt();
            (
                (mean - half).max(0.0),
                (mean + half).min(1.0),
                IntervalMethod::T,
            )
        };
        Some(Summary {
            per_seed: per_seed.to_vec(),
            mean,
            std,
            low,
            high,
            method,
        })
    }

    /// How `self` compares with `other`: overlapping intervals are "within noise".
    pub fn versus(&self, other: &Summary) -> Verdict {
        if self.low > other.high {
            Verdict::Higher
        } else if self.high < other.low {
            Verdict::Lower
        } else {
            Verdict::WithinNoise
        }
    }
}

/// Outcome of comparing two intervals.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// The first interval lies entirely above the second.
    Higher,
    /// The first interval lies entirely below the second.
    Lower,
    /// The intervals overlap: no claim.
    WithinNoise,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_std_and_t_interval() {
        let s = Summary::of(&[0.2, 0.4, 0.6], (0, 0)).unwrap();
        assert!((s.mean - 0.4).abs() < 1e-12);
        assert!((s.std - 0.2).abs() < 1e-12);
        // mean ± t(2) · s / √3 = 0.4 ± 4.303 · 0.2 / 1.732 → clipped at 0 below.
        let half = 4.303 * 0.2 / 3f64.sqrt();
        assert!((s.high - (0.4 + half).min(1.0)).abs() < 1e-12);
        assert_eq!(s.low, 0.0);
        assert_eq!(s.method, IntervalMethod::T);
        assert!(Summary::of(&[], (0, 0)).is_none());
    }

    #[test]
    fn wilson_matches_a_hand_computation() {
        // 10 of 100: p = 0.1, z = 1.96 → [0.0552, 0.1744] (standard tables).
        let (l, h) = wilson(10, 100);
        assert!(
            (l - 0.0552).abs() < 5e-4 && (h - 0.1744).abs() < 5e-4,
            "{l} {h}"
        );
        let (l, h) = wilson(0, 20);
        assert_eq!(l, 0.0);
        assert!((h - 0.1611).abs() < 5e-4, "{h}");
        let s = Summary::of(&[0.1], (10, 100)).unwrap();
        assert_eq!((s.method, s.std), (IntervalMethod::Wilson, 0.0));
    }

    #[test]
    fn t_quantiles_continue_smoothly_past_the_table() {
        assert!((t975(30) - 2.042).abs() < 1e-9);
        assert!((t975(31) - 2.040).abs() < 2e-3);
        assert!((t975(120) - 1.980).abs() < 2e-3);
        assert!(t975(10_000) > Z95 && t975(10_000) < 1.961);
    }

    #[test]
    fn overlapping_intervals_are_within_noise() {
        let a = Summary::of(&[0.5, 0.6, 0.55], (0, 0)).unwrap();
        let b = Summary::of(&[0.1, 0.12, 0.11], (0, 0)).unwrap();
        let c = Summary::of(&[0.45, 0.7, 0.5], (0, 0)).unwrap();
        assert_eq!(a.versus(&b), Verdict::Higher);
        assert_eq!(b.versus(&a), Verdict::Lower);
        assert_eq!(a.versus(&c), Verdict::WithinNoise);
    }
}
