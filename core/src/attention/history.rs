//! A policy's history, as one value: the window length k and how lags map to lag embeddings
//! (the lag plan). Training (`sta::sta_forward`/`sta_backward`) and stepping
//! (`sta_step::StaCache`) both read it, so the exact-vs-clamped decision is made once, here.
//!
//! Window W(t) = { max(0, t−k) ≤ τ ≤ t }; state S_τ = s_τ + E_{lag(t−τ)} (paper eq. 2) with
//! - [`LagPlan::Exact`]: lag(j) = j, E has k+1 rows (the paper's formula);
//! - [`LagPlan::Clamped`]`(R)`: lag(j) = min(j, R): lags ≥ R share E_R, so E needs only
//!   min(R, k)+1 rows and a step costs O(R) whatever k is (docs/sta.md §6).
//!
//! The normalizer is 1/√(dk·ds·max(k, 1)) for either plan ([`sta_scale`]).

/// The lag clamp R that [`History::with_default_lags`] uses for long histories (k > R).
pub const DEFAULT_LAG_CLAMP: usize = 16;

/// How lags j = t − τ map to lag embeddings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum LagPlan {
    /// Every lag 0..=k has its own embedding (the paper's formula).
    Exact,
    /// Lags ≥ R share E_R (R ≥ k is the exact formula).
    Clamped(usize),
}

/// A policy's history: window length `k` and the lag plan.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct History {
    /// History length k: the window W(t) holds k+1 steps.
    pub k: usize,
    /// How lags map to embeddings.
    pub lags: LagPlan,
}

impl History {
    /// History `k` with one embedding per lag.
    pub fn exact(k: usize) -> History {
        History {
            k,
            lags: LagPlan::Exact,
        }
    }

    /// History `k` whose lags ≥ `r` share E_r.
    pub fn clamped(k: usize, r: usize) -> History {
        History {
            k,
            lags: LagPlan::Clamped(r),
        }
    }

    /// History `k` with an optional clamp (`None`: exact).
    pub fn new(k: usize, lag_clamp: Option<usize>) -> History {
        match lag_clamp {
            None => History::exact(k),
            Some(r) => History::clamped(k, r),
        }
    }

    /// History `k` with the default plan: exact for k ≤ [`DEFAULT_LAG_CLAMP`], else clamped
    /// at it (docs/sta.md §6).
    pub fn with_default_lags(k: usize) -> History {
        History::new(k, (k > DEFAULT_LAG_CLAMP).then_some(DEFAULT_LAG_CLAMP))
    }

    /// The clamp R as configured (`None`: exact).
    pub fn lag_clamp(&self) -> Option<usize> {
        match self.lags {
            LagPlan::Exact => None,
            LagPlan::Clamped(r) => Some(r),
        }
    }

    /// The largest embedding index read: min(R, k) (k when exact).
    pub fn max_lag(&self) -> usize {
        self.lag_clamp().map_or(self.k, |r| r.min(self.k))
    }

    /// Rows the lag embedding E must have (its axis 1): min(R, k) + 1. More rows are accepted
    /// (only the first ones are read; their gradients are zero in sequence mode).
    pub fn lag_rows(&self) -> usize {
        self.max_lag() + 1
    }

    /// Lags 0..rc with their own embedding: rc = min(R, k+1) (k+1 when exact).
    pub fn own_lags(&self) -> usize {
        self.lag_clamp().unwrap_or(self.k + 1).min(self.k + 1)
    }

    /// True when lags ≥ R exist in the window and share E_R (kept as a sum of A blocks).
    pub fn shares_lags(&self) -> bool {
        self.lag_clamp().is_some_and(|r| r <= self.k)
    }

    /// The STA normalizer of this history, 1/√(dk·ds·max(k, 1)).
    pub fn scale(&self, dk: usize, ds: usize) -> f32 {
        sta_scale(dk, ds, self.k)
    }
}

/// The STA score normalizer 1/√(dk·ds·max(k,1)) (k = 0: no history, 1/√(dk·ds)).
pub fn sta_scale(dk: usize, ds: usize, k: usize) -> f32 {
    1.0 / ((dk * ds * k.max(1)) as f64).sqrt() as f32
}

/// S = s_t + E_j: a state block shifted by its lag embedding (`out`, `s_t`, `e_j` of N·ds).
#[inline(always)]
pub(crate) fn shifted(out: &mut [f32], s_t: &[f32], e_j: &[f32]) {
    for ((o, &a), &b) in out.iter_mut().zip(s_t).zip(e_j) {
        *o = a + b;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_plan_is_exact_up_to_sixteen() {
        assert_eq!(History::with_default_lags(16), History::exact(16));
        assert_eq!(History::with_default_lags(17), History::clamped(17, 16));
        assert_eq!(History::with_default_lags(63).lag_rows(), 17);
    }

    #[test]
    fn lag_counts() {
        let h = History::exact(5);
        assert_eq!((h.lag_rows(), h.own_lags(), h.shares_lags()), (6, 6, false));
        let h = History::clamped(5, 2);
        assert_eq!((h.lag_rows(), h.own_lags(), h.shares_lags()), (3, 2, true));
        // R > k: nothing is shared, the exact formula.
        let h = History::clamped(3, 7);
        assert_eq!((h.lag_rows(), h.own_lags(), h.shares_lags()), (4, 4, false));
        // R = k: lag k alone uses E_k through the shared sum (same formula as exact).
        let h = History::clamped(4, 4);
        assert_eq!((h.lag_rows(), h.own_lags(), h.shares_lags()), (5, 4, true));
    }
}
