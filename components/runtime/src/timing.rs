//! Durations of a node's cycle, kept for a summary at its end: the hardware adapters
//! (`strata franka`, `strata lwr-sim`) report their own work and wake-ups per tick with
//! it, so that a late State can be told apart from a late answer to it.

use std::time::Duration;

/// Durations in microseconds: a histogram of 10 µs buckets up to 20 ms (the last bucket:
/// that long or longer), allocated once, so recording never allocates.
#[derive(Debug, Clone)]
pub struct MicrosHistogram {
    counts: Vec<u64>,
}

impl Default for MicrosHistogram {
    fn default() -> Self {
        MicrosHistogram { counts: vec![0; 2001] }
    }
}

impl MicrosHistogram {
    /// One duration.
    pub fn record(&mut self, d: Duration) {
        let bucket = (d.as_micros() / 10) as usize;
        let last = self.counts.len() - 1;
        self.counts[bucket.min(last)] += 1;
    }

    /// Durations recorded.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// The upper edge of the bucket holding quantile `p` ∈ [0, 1], µs (0 when empty).
    pub fn quantile(&self, p: f64) -> u64 {
        let total = self.total();
        let want = (p * total as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (b, c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= want && total > 0 {
                return (b as u64 + 1) * 10;
            }
        }
        0
    }

    /// "p50 A µs, p99 B µs, max C µs of N" (bucket edges; a figure in the last bucket as
    /// "≥ 20000"), or "none" when empty.
    pub fn summary(&self) -> String {
        if self.total() == 0 {
            return "none".into();
        }
        let edge = |p: f64| match self.quantile(p) {
            q if q >= self.counts.len() as u64 * 10 => format!("≥ {}", (self.counts.len() as u64 - 1) * 10),
            q => q.to_string(),
        };
        format!("p50 {} µs, p99 {} µs, max {} µs of {}", edge(0.5), edge(0.99), edge(1.0), self.total())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn microsecond_quantiles_are_bucket_edges() {
        let mut h = MicrosHistogram::default();
        assert_eq!(h.quantile(0.5), 0);
        assert_eq!(h.summary(), "none");
        for us in [995, 1000, 1004, 1100] {
            h.record(Duration::from_micros(us));
        }
        h.record(Duration::from_secs(1));
        assert_eq!((h.quantile(0.2), h.quantile(0.6), h.quantile(0.8), h.quantile(1.0)), (1000, 1010, 1110, 20010));
        assert_eq!(h.total(), 5);
        assert_eq!(h.summary(), "p50 1010 µs, p99 ≥ 20000 µs, max ≥ 20000 µs of 5");
    }
}
