//! Latency histograms of the deployment: recorded in each process, carried to the supervisor
//! in a [`Report`], merged and summarised as percentiles in `summary.json`.

use serde::{Deserialize, Deserializer, Serialize};

use super::payload::{Report, HIST_BUCKETS};

/// Log-linear latency histogram in ns: exact below 64 ns, then 32 buckets per power of two
/// (about 3 % resolution), up to 2^40 ns.
#[derive(Debug, Clone)]
pub struct Histogram {
    pub counts: Vec<u64>,
    pub count: u64,
    pub max_ns: u64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram { counts: vec![0; HIST_BUCKETS], count: 0, max_ns: 0 }
    }
}

impl Histogram {
    pub fn bucket(v: u64) -> usize {
        if v < 64 {
            return v as usize;
        }
        let e = 63 - v.leading_zeros() as usize;
        let sub = ((v >> (e - 5)) & 31) as usize;
        (64 + (e - 6) * 32 + sub).min(HIST_BUCKETS - 1)
    }

    /// The middle of bucket `b`, ns.
    pub fn bucket_mid(b: usize) -> f64 {
        if b < 64 {
            return b as f64;
        }
        let e = (b - 64) / 32 + 6;
        let sub = ((b - 64) % 32) as u64;
        let w = 1u64 << (e - 5);
        ((32 + sub) * w) as f64 + w as f64 / 2.0
    }

    pub fn record(&mut self, ns: u64) {
        self.counts[Self::bucket(ns)] += 1;
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
    }

    pub fn merge(&mut self, o: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&o.counts) {
            *a += b;
        }
        self.count += o.count;
        self.max_ns = self.max_ns.max(o.max_ns);
    }

    pub fn from_report(r: &Report) -> Self {
        Histogram { counts: r.hist.to_vec(), count: r.count, max_ns: r.max_ns }
    }

    pub fn fill(&self, hist: &mut [u64; HIST_BUCKETS]) {
        hist.copy_from_slice(&self.counts);
    }

    /// The `p`-quantile (0..=1) in ns (bucket middle, never above the maximum).
    pub fn quantile_ns(&self, p: f64) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        let rank = ((p * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut c = 0;
        for (b, &n) in self.counts.iter().enumerate() {
            c += n;
            if c >= rank {
                return Self::bucket_mid(b).min(self.max_ns as f64);
            }
        }
        self.max_ns as f64
    }

    /// p50/p99/max in microseconds.
    pub fn summary_us(&self) -> Percentiles {
        Percentiles {
            count: self.count,
            p50_us: self.quantile_ns(0.5) / 1e3,
            p99_us: self.quantile_ns(0.99) / 1e3,
            max_us: if self.count == 0 { f64::NAN } else { self.max_ns as f64 / 1e3 },
        }
    }
}

/// Percentiles of a [`Histogram`] for summary.json (`null` where there is no value).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Percentiles {
    pub count: u64,
    #[serde(deserialize_with = "nan_if_null")]
    pub p50_us: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub p99_us: f64,
    #[serde(deserialize_with = "nan_if_null")]
    pub max_us: f64,
}

/// JSON writes a NaN as `null`; read it back as NaN.
fn nan_if_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_monotone_and_quantiles_close() {
        let mut last = 0;
        for v in [0u64, 1, 63, 64, 65, 127, 128, 1000, 10_000, 1 << 30, 1 << 39] {
            let b = Histogram::bucket(v);
            assert!(b >= last, "{v}");
            last = b;
            let mid = Histogram::bucket_mid(b);
            assert!((mid - v as f64).abs() <= 0.04 * v as f64 + 1.0, "{v} -> {mid}");
        }
        let mut h = Histogram::default();
        for v in 1..=1000u64 {
            h.record(v * 1000);
        }
        let p50 = h.quantile_ns(0.5);
        assert!((p50 - 500_000.0).abs() < 0.04 * 500_000.0, "{p50}");
        assert_eq!(h.quantile_ns(1.0), 1_000_000.0);
    }
}
