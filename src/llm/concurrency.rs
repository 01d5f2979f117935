//! A model's in-flight limit: how many of its calls may be outstanding at the provider.
//!
//! With `rpm`/`tpm` configured the gateway paces calls itself and the limit is the fixed
//! `max_in_flight`. Without them the gateway does not know the provider's limits, so the
//! limit adapts AIMD-style, as Inspect AI's adaptive connections do and as TCP's congestion
//! window does:
//!
//! - **Cut** (multiplicative decrease): an answer 429 halves the limit (floor 1). Only one cut
//!   per round: a 429 to an attempt sent before the last cut is the same congestion that cut
//!   already answered, so it does not cut again (each attempt carries the epoch it was sent
//!   in; a cut starts a new epoch).
//! - **Grow** (additive increase): after as many successes as the limit (about one round of
//!   calls) without a cut, the limit grows by one, up to the ceiling.
//! - **Bounds**: floor 1, ceiling the model's `max_in_flight` (default 64). The limit starts at
//!   the ceiling, so a provider that never answers 429 (a local engine, a vLLM server) sees
//!   exactly the configured concurrency, and the first 429s bring it down within a few rounds.
//!
//! A call holds its [`Slot`] for its whole life, retries and back-off included: the limit
//! counts calls the provider still has to serve. Lowering the limit takes permits away as
//! calls end (a debt), never from calls in flight.

use std::sync::{Mutex, MutexGuard};
use tokio::sync::{Semaphore, SemaphorePermit};

/// What a model's in-flight limit did over the gateway's life (for `llm bench` and the end of
/// a run).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct InFlightReport {
    /// Whether the limit adapts (no `rpm`/`tpm` configured) or is the fixed `max_in_flight`.
    pub adaptive: bool,
    /// The limit now: where it settled.
    pub limit: usize,
    /// The ceiling (`max_in_flight`); also the start.
    pub ceiling: usize,
    /// The lowest the limit went.
    pub min: usize,
    /// How many times a 429 cut it.
    pub cuts: u64,
    /// How many times it grew by one.
    pub increases: u64,
}

impl std::fmt::Display for InFlightReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.adaptive {
            write!(
                f,
                "adaptive in-flight limit {} (ceiling {}, lowest {}, cut {} time(s), grew {} time(s))",
                self.limit, self.ceiling, self.min, self.cuts, self.increases
            )
        } else {
            write!(f, "fixed in-flight limit {} (rpm/tpm configured)", self.limit)
        }
    }
}

#[derive(Debug)]
struct State {
    limit: usize,
    /// Permits to take away as calls end (the limit was lowered below the permits out).
    debt: usize,
    epoch: u64,
    successes: usize,
    min: usize,
    cuts: u64,
    increases: u64,
}

/// A model's in-flight limit, fixed or adaptive.
#[derive(Debug)]
pub struct InFlightLimit {
    sem: Semaphore,
    adaptive: bool,
    ceiling: usize,
    state: Mutex<State>,
}

/// One call's place under the limit; released (or taken away, to pay a debt) on drop.
pub struct Slot<'a> {
    owner: &'a InFlightLimit,
    permit: Option<SemaphorePermit<'a>>,
    epoch: u64,
}

impl InFlightLimit {
    /// At most `n` calls, always.
    pub fn fixed(n: usize) -> InFlightLimit {
        InFlightLimit::new(n, false)
    }

    /// Start at `ceiling`, cut on 429, grow back on success (see the module doc).
    pub fn adaptive(ceiling: usize) -> InFlightLimit {
        InFlightLimit::new(ceiling, true)
    }

    fn new(n: usize, adaptive: bool) -> InFlightLimit {
        let n = n.max(1);
        InFlightLimit {
            sem: Semaphore::new(n),
            adaptive,
            ceiling: n,
            state: Mutex::new(State {
                limit: n,
                debt: 0,
                epoch: 0,
                successes: 0,
                min: n,
                cuts: 0,
                increases: 0,
            }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // Plain numbers: a panic elsewhere mid-update leaves them usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Wait for a place. `None`: the limit was closed.
    pub async fn acquire(&self) -> Option<Slot<'_>> {
        let permit = self.sem.acquire().await.ok()?;
        let epoch = self.lock().epoch;
        Some(Slot {
            owner: self,
            permit: Some(permit),
            epoch,
        })
    }

    /// A new attempt of the slot's call is about to be sent (it belongs to the current epoch).
    pub fn sending(&self, slot: &mut Slot<'_>) {
        slot.epoch = self.lock().epoch;
    }

    /// The slot's attempt was answered 429 `rate_limit_exceeded`.
    pub fn rate_limited(&self, slot: &Slot<'_>) {
        if !self.adaptive {
            return;
        }
        let mut s = self.lock();
        if slot.epoch != s.epoch {
            // Sent before the last cut: that cut already answered this congestion.
            return;
        }
        if s.limit == 1 {
            // At the floor: nothing to cut, but this round is answered.
            s.epoch += 1;
            s.successes = 0;
            return;
        }
        let new = (s.limit / 2).max(1);
        let drop_by = s.limit - new;
        s.limit = new;
        s.min = s.min.min(new);
        s.epoch += 1;
        s.successes = 0;
        s.cuts += 1;
        // Take what is free now; the rest as calls end.
        let mut taken = 0;
        while taken < drop_by {
            match self.sem.try_acquire() {
                Ok(p) => {
                    p.forget();
                    taken += 1;
                }
                Err(_) => break,
            }
        }
        s.debt += drop_by - taken;
        tracing::debug!(limit = new, debt = s.debt, "in-flight limit cut after a 429");
    }

    /// The slot's attempt succeeded.
    pub fn succeeded(&self, _slot: &Slot<'_>) {
        if !self.adaptive {
            return;
        }
        let mut s = self.lock();
        if s.limit >= self.ceiling {
            return;
        }
        s.successes += 1;
        if s.successes >= s.limit {
            s.successes = 0;
            s.limit += 1;
            s.increases += 1;
            if s.debt > 0 {
                s.debt -= 1;
            } else {
                self.sem.add_permits(1);
            }
        }
    }

    /// The limit now.
    pub fn limit(&self) -> usize {
        self.lock().limit
    }

    pub fn report(&self) -> InFlightReport {
        let s = self.lock();
        InFlightReport {
            adaptive: self.adaptive,
            limit: s.limit,
            ceiling: self.ceiling,
            min: s.min,
            cuts: s.cuts,
            increases: s.increases,
        }
    }

    /// Wake every waiter with `None` (the gateway is going away).
    pub fn close(&self) {
        self.sem.close();
    }
}

impl Drop for Slot<'_> {
    fn drop(&mut self) {
        let Some(permit) = self.permit.take() else { return };
        let mut s = self.owner.lock();
        if s.debt > 0 {
            s.debt -= 1;
            permit.forget();
        }
        // Otherwise the permit goes back when it drops here.
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn cuts_halve_once_per_epoch_and_successes_grow_it_back() {
        let l = InFlightLimit::adaptive(8);
        let mut a = l.acquire().await.unwrap();
        let mut b = l.acquire().await.unwrap();
        l.sending(&mut a);
        l.sending(&mut b);
        // Two 429s to attempts of the same round: one cut.
        l.rate_limited(&a);
        l.rate_limited(&b);
        assert_eq!(l.limit(), 4);
        // Two slots are out and the limit is 4: two permits left to take.
        assert_eq!(l.sem.available_permits(), 2);
        l.sending(&mut a);
        l.rate_limited(&a);
        assert_eq!(l.limit(), 2);
        assert_eq!(l.sem.available_permits(), 0);
        l.sending(&mut a);
        l.rate_limited(&a);
        assert_eq!(l.limit(), 1);
        // One slot too many is out: its permit is taken when it ends.
        drop(b);
        assert_eq!(l.sem.available_permits(), 0);
        l.sending(&mut a);
        l.rate_limited(&a);
        assert_eq!(l.limit(), 1, "floor 1");
        // Growth: +1 after `limit` successes.
        for _ in 0..(1 + 2 + 3 + 4 + 5 + 6 + 7) {
            l.succeeded(&a);
        }
        assert_eq!(l.limit(), 8);
        l.succeeded(&a);
        assert_eq!(l.limit(), 8, "ceiling");
        drop(a);
        assert_eq!(l.sem.available_permits(), 8);
        let r = l.report();
        assert_eq!((r.limit, r.ceiling, r.min, r.cuts, r.increases), (8, 8, 1, 3, 7));
    }

    #[tokio::test]
    async fn a_fixed_limit_never_moves() {
        let l = InFlightLimit::fixed(3);
        let mut a = l.acquire().await.unwrap();
        l.sending(&mut a);
        l.rate_limited(&a);
        l.succeeded(&a);
        assert_eq!(l.limit(), 3);
        assert!(!l.report().adaptive);
    }
}
