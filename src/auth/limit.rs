//! Token buckets keyed by tenant or client address.

use std::collections::HashMap;
use std::hash::Hash;
use std::sync::{Mutex, PoisonError};
use std::time::Instant;

/// How long to wait before the next attempt can succeed, whole seconds (≥ 1), for
/// `Retry-After`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RetryAfter(pub u32);

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

/// One token bucket per key: `rate` tokens per second, holding at most `burst`. The map is
/// bounded: past `max_keys` entries, full buckets (keys idle long enough to refill) are
/// dropped first, then everything (a flood of distinct keys must not grow memory).
#[derive(Debug)]
pub struct RateLimiter<K> {
    rate: f64,
    burst: f64,
    max_keys: usize,
    buckets: Mutex<HashMap<K, Bucket>>,
}

impl<K: Eq + Hash + Clone> RateLimiter<K> {
    /// `rate` per second (> 0), `burst` ≥ 1.
    pub fn new(rate: f64, burst: f64, max_keys: usize) -> Self {
        RateLimiter {
            rate: rate.max(f64::MIN_POSITIVE),
            burst: burst.max(1.0),
            max_keys: max_keys.max(1),
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes one token of `key`'s bucket at `now`, or says how long until one is there.
    pub fn take(&self, key: &K, now: Instant) -> Result<(), RetryAfter> {
        let mut map = self.buckets.lock().unwrap_or_else(PoisonError::into_inner);
        if !map.contains_key(key) && map.len() >= self.max_keys {
            self.evict(&mut map, now);
        }
        let (rate, burst) = (self.rate, self.burst);
        let b = map.entry(key.clone()).or_insert(Bucket {
            tokens: burst,
            at: now,
        });
        let elapsed = now.saturating_duration_since(b.at).as_secs_f64();
        b.tokens = (b.tokens + elapsed * rate).min(burst);
        b.at = now;
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Ok(())
        } else {
            let secs = ((1.0 - b.tokens) / rate).ceil().clamp(1.0, 86_400.0);
            Err(RetryAfter(secs as u32))
        }
    }

    /// True when `key` has no token left at `now` (nothing taken).
    pub fn is_exhausted(&self, key: &K, now: Instant) -> Option<RetryAfter> {
        let map = self.buckets.lock().unwrap_or_else(PoisonError::into_inner);
        let b = map.get(key)?;
        let tokens = (b.tokens + now.saturating_duration_since(b.at).as_secs_f64() * self.rate)
            .min(self.burst);
        (tokens < 1.0)
            .then(|| RetryAfter(((1.0 - tokens) / self.rate).ceil().clamp(1.0, 86_400.0) as u32))
    }

    fn evict(&self, map: &mut HashMap<K, Bucket>, now: Instant) {
        let (rate, burst) = (self.rate, self.burst);
        map.retain(|_, b| {
            b.tokens + now.saturating_duration_since(b.at).as_secs_f64() * rate < burst
        });
        if map.len() >= self.max_keys {
            map.clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    #[test]
    fn burst_then_rate() {
        let l = RateLimiter::new(2.0, 3.0, 10);
        let t0 = Instant::now();
        for _ in 0..3 {
            assert_eq!(l.take(&"a", t0), Ok(()));
        }
        assert_eq!(l.take(&"a", t0), Err(RetryAfter(1)));
        assert!(l.is_exhausted(&"a", t0).is_some());
        // Another key is independent.
        assert_eq!(l.take(&"b", t0), Ok(()));
        // Half a second refills one token at 2/s.
        assert_eq!(l.take(&"a", t0 + Duration::from_millis(500)), Ok(()));
        assert!(l.take(&"a", t0 + Duration::from_millis(500)).is_err());
        assert!(l.is_exhausted(&"a", t0 + Duration::from_secs(5)).is_none());
    }

    #[test]
    fn slow_rates_say_how_long() {
        let l = RateLimiter::new(1.0 / 60.0, 1.0, 10);
        let t0 = Instant::now();
        assert_eq!(l.take(&1, t0), Ok(()));
        assert_eq!(l.take(&1, t0), Err(RetryAfter(60)));
    }

    #[test]
    fn map_stays_bounded() {
        let l = RateLimiter::new(1.0, 1.0, 4);
        let t0 = Instant::now();
        for k in 0..100 {
            l.take(&k, t0).unwrap();
        }
        assert!(l.buckets.lock().unwrap().len() <= 4);
    }
}
