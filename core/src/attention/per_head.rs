//! The threading policy of the attention kernels: each kernel's work is a function of one
//! (batch, head) pair, and this file is the one place that decides whether the pairs run on
//! rayon or in order on the calling thread (docs/architecture.md §5.1).
//!
//! A kernel builds one indexed parallel iterator over its per-pair output chunks
//! (`out.par_chunks_mut(..).zip(..).enumerate()`), asks [`spread`] how to run it, and hands
//! both to [`for_each_head`] or [`sum_heads`]. The serial arm drives the same iterator
//! through its rayon `Producer` as a plain iterator, so it never touches the rayon pool
//! (not even to ask its size) and visits the pairs in index order.

use rayon::iter::plumbing::{Producer, ProducerCallback};
use rayon::prelude::*;

/// How the (batch, head) pairs of one kernel call run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Spread {
    /// In index order on the calling thread.
    Serial,
    /// On the rayon pool, at least `min_per_job` pairs per job.
    Rayon { min_per_job: usize },
}

/// Smallest total flop count for which a kernel uses rayon.
const MIN_PARALLEL_FLOPS: usize = 200_000;

/// The spread of a kernel with `items` independent pairs doing `work` flops in all: rayon
/// (one pair per job at least) when there are ≥ 2 pairs, ≥ 200k flops, more than one thread,
/// and the caller is not itself a rayon worker or team section (no nested parallelism).
#[inline(always)]
pub(crate) fn spread(items: usize, work: usize) -> Spread {
    if items >= 2
        && work >= MIN_PARALLEL_FLOPS
        && !crate::threads::in_worker()
        && crate::threads::num_threads() > 1
    {
        Spread::Rayon { min_per_job: 1 }
    } else {
        Spread::Serial
    }
}

/// [`spread`] with jobs of about `items / (2 · threads)` pairs, for kernels whose jobs each
/// carry a large accumulator (the STA backward's dE).
pub(crate) fn spread_in_few_jobs(items: usize, work: usize) -> Spread {
    match spread(items, work) {
        Spread::Rayon { .. } => Spread::Rayon {
            min_per_job: (items / (2 * crate::threads::num_threads())).max(1),
        },
        Spread::Serial => Spread::Serial,
    }
}

/// Runs `body(scratch, pair)` for every item of `heads`; `scratch()` makes one scratch value
/// per job (once in the serial arm).
pub(crate) fn for_each_head<I, S>(
    heads: I,
    how: Spread,
    scratch: impl Fn() -> S + Sync + Send,
    body: impl Fn(&mut S, I::Item) + Sync + Send,
) where
    I: IndexedParallelIterator,
{
    match how {
        Spread::Serial => {
            let mut s = scratch();
            in_order(heads, |item| body(&mut s, item));
        }
        Spread::Rayon { min_per_job } => heads
            .with_min_len(min_per_job)
            .for_each_init(scratch, |s, item| body(s, item)),
    }
}

/// Runs `body(acc, pair)` for every item of `heads`, each job adding into its own zeroed
/// accumulator of `len` floats, and returns the sum of the accumulators (in the serial arm:
/// one accumulator, pairs in index order).
pub(crate) fn sum_heads<I>(
    heads: I,
    how: Spread,
    len: usize,
    body: impl Fn(&mut [f32], I::Item) + Sync + Send,
) -> Vec<f32>
where
    I: IndexedParallelIterator,
{
    match how {
        Spread::Serial => {
            let mut acc = vec![0.0f32; len];
            in_order(heads, |item| body(&mut acc, item));
            acc
        }
        Spread::Rayon { min_per_job } => heads
            .with_min_len(min_per_job)
            .fold(
                || vec![0.0f32; len],
                |mut acc, item| {
                    body(&mut acc, item);
                    acc
                },
            )
            .reduce(
                || vec![0.0f32; len],
                |mut x, y| {
                    super::tiny_loops::add_into(&mut x, &y);
                    x
                },
            ),
    }
}

/// Drives `heads` as a plain iterator on this thread, in index order.
fn in_order<I: IndexedParallelIterator>(heads: I, f: impl FnMut(I::Item)) {
    struct InOrder<F>(F);
    impl<T, F: FnMut(T)> ProducerCallback<T> for InOrder<F> {
        type Output = ();
        fn callback<P: Producer<Item = T>>(self, producer: P) {
            producer.into_iter().for_each(self.0)
        }
    }
    heads.with_producer(InOrder(f))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    /// The serial arm visits every pair once, in order, on the calling thread; the rayon arm
    /// visits every pair once; both write the same chunks.
    #[test]
    fn both_arms_visit_every_pair_once_and_serial_keeps_order() {
        for how in [Spread::Serial, Spread::Rayon { min_per_job: 1 }] {
            let mut out = vec![0.0f32; 3 * 7];
            let seen = Mutex::new(Vec::new());
            let caller = std::thread::current().id();
            for_each_head(
                out.par_chunks_mut(3).enumerate(),
                how,
                || 0usize,
                |calls, (i, o)| {
                    *calls += 1;
                    o.fill(i as f32);
                    if how == Spread::Serial {
                        assert_eq!(std::thread::current().id(), caller);
                    }
                    seen.lock().unwrap().push(i);
                },
            );
            let mut seen = seen.into_inner().unwrap();
            if how != Spread::Serial {
                seen.sort();
            }
            assert_eq!(seen, (0..7).collect::<Vec<_>>(), "{how:?}");
            let want: Vec<f32> = (0..21).map(|j| (j / 3) as f32).collect();
            assert_eq!(out, want, "{how:?}");
        }
    }

    /// Both arms of `sum_heads` give the same (exactly representable) sum.
    #[test]
    fn sum_heads_arms_agree() {
        let items = vec![0u32; 50];
        let sums: Vec<Vec<f32>> = [Spread::Serial, Spread::Rayon { min_per_job: 4 }]
            .into_iter()
            .map(|how| {
                sum_heads(items.par_iter().enumerate(), how, 3, |acc, (i, _)| {
                    acc[i % 3] += i as f32;
                })
            })
            .collect();
        let want: Vec<f32> = (0..3)
            .map(|r| (0..50).filter(|i| i % 3 == r).sum::<usize>() as f32)
            .collect();
        assert_eq!(sums[0], want);
        assert_eq!(sums[1], want);
    }

    #[test]
    fn small_or_single_pair_work_is_serial() {
        assert_eq!(spread(1, usize::MAX), Spread::Serial);
        assert_eq!(spread(64, 1000), Spread::Serial);
        assert_eq!(spread_in_few_jobs(64, 1000), Spread::Serial);
    }
}
