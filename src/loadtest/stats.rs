//! Client-side statistics of one load level: the outcome of every request and its latency.
//!
//! Percentiles come from the raw samples, sorted, by the nearest-rank rule (the smallest sample
//! with at least `p` % of the samples at or below it), so a reported p99 is always a latency that
//! some request really had. Latencies of OK responses and of all responses are kept apart: ghz
//! counts only OK responses by default, which hides fast rejections (they pull the "all" numbers
//! down) and slow timeouts (they push them up).

use std::collections::BTreeMap;
use std::time::Duration;

use serde::Serialize;

/// How one request ended, as the client saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// A gRPC status the server sent (OK or an error code).
    Server(tonic::Code),
    /// The request's deadline passed on the client before an answer came: tonic's channel
    /// enforces the `grpc-timeout` it sends and answers CANCELLED "Timeout expired" locally.
    /// Bounded by the deadline: the call was cut off, not lost.
    ClientDeadline,
    /// No answer within the load generator's hard per-request limit (`request_limit_s`): a call
    /// that hung.
    ClientLimit,
    /// No status from the server (connection refused or reset, HTTP/2 protocol error, ...);
    /// the code is the one tonic mapped the transport error to.
    Transport(tonic::Code),
}

impl Outcome {
    pub fn is_ok(self) -> bool {
        self == Outcome::Server(tonic::Code::Ok)
    }
}

/// Sorts a tonic error into server-sent status, client-side timeout or transport error.
///
/// tonic builds a status it decoded from the server's headers or trailers without a source
/// error; every status it synthesises on the client side (transport failure, its own
/// `grpc-timeout` timer) carries the underlying error as its source.
pub fn classify(status: &tonic::Status) -> Outcome {
    use std::error::Error as _;
    let Some(mut src) = status.source() else {
        return Outcome::Server(status.code());
    };
    loop {
        if src.downcast_ref::<tonic::TimeoutExpired>().is_some() {
            return Outcome::ClientDeadline;
        }
        match src.source() {
            Some(next) => src = next,
            None => return Outcome::Transport(status.code()),
        }
    }
}

/// The name an outcome is reported under: the code name for server statuses,
/// `client_deadline`, `client_limit`, or `transport:CODE`.
pub fn outcome_name(o: Outcome) -> String {
    match o {
        Outcome::Server(c) => code_name(c).to_string(),
        Outcome::ClientDeadline => "client_deadline".to_string(),
        Outcome::ClientLimit => "client_limit".to_string(),
        Outcome::Transport(c) => format!("transport:{}", code_name(c)),
    }
}

/// The upper-snake name of a gRPC code (as in `bevvlm_requests_total{code}`).
pub use crate::proto::code_name;

/// Latency percentiles of a set of samples, milliseconds (`None` when there are none).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct LatencySummary {
    pub count: u64,
    pub min_ms: Option<f64>,
    pub mean_ms: Option<f64>,
    pub p50_ms: Option<f64>,
    pub p90_ms: Option<f64>,
    pub p95_ms: Option<f64>,
    pub p99_ms: Option<f64>,
    pub max_ms: Option<f64>,
}

/// Nearest-rank percentile of ascending `sorted` samples: the sample at rank
/// `ceil(p / 100 * n)` (1-based, clamped to `1..=n`). `None` for no samples.
pub fn percentile(sorted: &[f64], p: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let n = sorted.len();
    let rank = ((p / 100.0) * n as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, n) - 1])
}

/// Summarises latency samples given in seconds (sorts them in place).
pub fn summarize(samples: &mut [f64]) -> LatencySummary {
    samples.sort_by(f64::total_cmp);
    let ms = |v: Option<f64>| v.map(|s| s * 1e3);
    let n = samples.len();
    LatencySummary {
        count: n as u64,
        min_ms: ms(samples.first().copied()),
        mean_ms: ms((n > 0).then(|| samples.iter().sum::<f64>() / n as f64)),
        p50_ms: ms(percentile(samples, 50.0)),
        p90_ms: ms(percentile(samples, 90.0)),
        p95_ms: ms(percentile(samples, 95.0)),
        p99_ms: ms(percentile(samples, 99.0)),
        max_ms: ms(samples.last().copied()),
    }
}

/// Upper bounds (ms) of the latency histogram in reports; the last bucket is open (`+Inf`).
pub const HISTOGRAM_BOUNDS_MS: &[f64] = &[
    1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 2000.0, 5000.0, 10000.0, 30000.0,
];

/// One bucket of a latency histogram: samples in `(previous le, le]` ms.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HistBucket {
    /// Upper bound in ms, `"+Inf"` for the last bucket.
    pub le_ms: String,
    pub count: u64,
}

/// Non-cumulative histogram of latency samples (seconds) over [`HISTOGRAM_BOUNDS_MS`].
pub fn histogram(samples: &[f64]) -> Vec<HistBucket> {
    let mut counts = vec![0u64; HISTOGRAM_BOUNDS_MS.len() + 1];
    for s in samples {
        let ms = s * 1e3;
        let i = HISTOGRAM_BOUNDS_MS
            .iter()
            .position(|b| ms <= *b)
            .unwrap_or(HISTOGRAM_BOUNDS_MS.len());
        counts[i] += 1;
    }
    counts
        .into_iter()
        .enumerate()
        .map(|(i, count)| HistBucket {
            le_ms: HISTOGRAM_BOUNDS_MS
                .get(i)
                .map_or("+Inf".to_string(), |b| format!("{b}")),
            count,
        })
        .collect()
}

/// Every recorded request of a level: its outcome and latency (seconds).
#[derive(Debug, Clone, Default)]
pub struct LevelStats {
    ok_latency: Vec<f64>,
    all_latency: Vec<f64>,
    /// Statuses the server sent, OK included, by code name.
    codes: BTreeMap<&'static str, u64>,
    /// Latencies by outcome name (see [`outcome_name`]).
    by_outcome: BTreeMap<String, Vec<f64>>,
    client_deadlines: u64,
    client_limits: u64,
    /// Transport errors by the code tonic mapped them to.
    transport: BTreeMap<&'static str, u64>,
}

impl LevelStats {
    pub fn record(&mut self, outcome: Outcome, latency: Duration) {
        let s = latency.as_secs_f64();
        self.all_latency.push(s);
        self.by_outcome
            .entry(outcome_name(outcome))
            .or_default()
            .push(s);
        match outcome {
            Outcome::Server(c) => {
                if c == tonic::Code::Ok {
                    self.ok_latency.push(s);
                }
                *self.codes.entry(code_name(c)).or_default() += 1;
            }
            Outcome::ClientDeadline => self.client_deadlines += 1,
            Outcome::ClientLimit => self.client_limits += 1,
            Outcome::Transport(c) => *self.transport.entry(code_name(c)).or_default() += 1,
        }
    }

    pub fn merge(&mut self, other: LevelStats) {
        self.ok_latency.extend(other.ok_latency);
        self.all_latency.extend(other.all_latency);
        for (k, v) in other.codes {
            *self.codes.entry(k).or_default() += v;
        }
        self.client_deadlines += other.client_deadlines;
        self.client_limits += other.client_limits;
        for (k, v) in other.by_outcome {
            self.by_outcome.entry(k).or_default().extend(v);
        }
        for (k, v) in other.transport {
            *self.transport.entry(k).or_default() += v;
        }
    }

    /// Requests recorded (every outcome).
    pub fn recorded(&self) -> u64 {
        self.all_latency.len() as u64
    }

    pub fn ok(&self) -> u64 {
        self.ok_latency.len() as u64
    }

    /// Every outcome other than OK.
    pub fn errors(&self) -> u64 {
        self.recorded() - self.ok()
    }

    /// Responses the server sent with this code name (`"OK"`, `"RESOURCE_EXHAUSTED"`, ...).
    pub fn code(&self, name: &str) -> u64 {
        self.codes.get(name).copied().unwrap_or(0)
    }

    pub fn codes(&self) -> &BTreeMap<&'static str, u64> {
        &self.codes
    }

    /// Calls cut off on the client at their `grpc-timeout`.
    pub fn client_deadlines(&self) -> u64 {
        self.client_deadlines
    }

    /// Calls that hit the hard per-request limit (hung).
    pub fn client_limits(&self) -> u64 {
        self.client_limits
    }

    pub fn transport(&self) -> &BTreeMap<&'static str, u64> {
        &self.transport
    }

    pub fn transport_errors(&self) -> u64 {
        self.transport.values().sum()
    }

    /// Server statuses + client timeouts + transport errors: equals [`Self::recorded`].
    pub fn accounted(&self) -> u64 {
        self.codes.values().sum::<u64>()
            + self.client_deadlines
            + self.client_limits
            + self.transport_errors()
    }

    pub fn ok_summary(&self) -> LatencySummary {
        summarize(&mut self.ok_latency.clone())
    }

    pub fn all_summary(&self) -> LatencySummary {
        summarize(&mut self.all_latency.clone())
    }

    /// Latency summary per outcome (`"OK"`, `"RESOURCE_EXHAUSTED"`, `"client_timeout"`,
    /// `"transport:UNAVAILABLE"`, ...).
    pub fn by_outcome(&self) -> BTreeMap<String, LatencySummary> {
        self.by_outcome
            .iter()
            .map(|(k, v)| (k.clone(), summarize(&mut v.clone())))
            .collect()
    }

    /// Latency histogram of all responses.
    pub fn all_histogram(&self) -> Vec<HistBucket> {
        histogram(&self.all_latency)
    }

    /// Latency histogram of OK responses.
    pub fn ok_histogram(&self) -> Vec<HistBucket> {
        histogram(&self.ok_latency)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(percentile(&v, 50.0), Some(5.0));
        assert_eq!(percentile(&v, 90.0), Some(9.0));
        assert_eq!(percentile(&v, 91.0), Some(10.0));
        assert_eq!(percentile(&v, 99.0), Some(10.0));
        assert_eq!(percentile(&v, 100.0), Some(10.0));
        assert_eq!(percentile(&v, 0.0), Some(1.0));
        assert_eq!(percentile(&v, 10.0), Some(1.0));
        assert_eq!(percentile(&v, 11.0), Some(2.0));
        assert_eq!(percentile(&[], 50.0), None);
        assert_eq!(percentile(&[7.0], 99.0), Some(7.0));
        // 100 samples: p99 is the 99th, not an interpolation towards the 100th.
        let w: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&w, 99.0), Some(99.0));
        assert_eq!(percentile(&w, 50.0), Some(50.0));
    }

    #[test]
    fn summary_sorts_and_converts_to_ms() {
        let mut s = vec![0.003, 0.001, 0.002, 0.010];
        let sum = summarize(&mut s);
        assert_eq!(sum.count, 4);
        assert_eq!(sum.min_ms, Some(1.0));
        assert_eq!(sum.p50_ms, Some(2.0));
        assert_eq!(sum.p99_ms, Some(10.0));
        assert_eq!(sum.max_ms, Some(10.0));
        assert!((sum.mean_ms.unwrap() - 4.0).abs() < 1e-9);
        let empty = summarize(&mut []);
        assert_eq!(empty.count, 0);
        assert_eq!(empty.p50_ms, None);
    }

    #[test]
    fn every_outcome_is_counted_once() {
        let mut a = LevelStats::default();
        let ms = Duration::from_millis;
        a.record(Outcome::Server(tonic::Code::Ok), ms(10));
        a.record(Outcome::Server(tonic::Code::Ok), ms(30));
        a.record(Outcome::Server(tonic::Code::ResourceExhausted), ms(1));
        let mut b = LevelStats::default();
        b.record(Outcome::ClientDeadline, ms(500));
        b.record(Outcome::ClientLimit, ms(900));
        b.record(Outcome::Transport(tonic::Code::Unavailable), ms(2));
        b.record(Outcome::Server(tonic::Code::DeadlineExceeded), ms(100));
        a.merge(b);
        assert_eq!(a.recorded(), 7);
        assert_eq!(a.accounted(), 7);
        assert_eq!(a.ok(), 2);
        assert_eq!(a.errors(), 5);
        assert_eq!(a.code("OK"), 2);
        assert_eq!(a.code("RESOURCE_EXHAUSTED"), 1);
        assert_eq!(a.code("DEADLINE_EXCEEDED"), 1);
        assert_eq!(a.client_deadlines(), 1);
        assert_eq!(a.client_limits(), 1);
        assert_eq!(a.transport_errors(), 1);
        assert_eq!(a.transport().get("UNAVAILABLE"), Some(&1));
        assert_eq!(a.ok_summary().max_ms, Some(30.0));
        assert_eq!(a.all_summary().max_ms, Some(900.0));
        assert_eq!(a.all_summary().min_ms, Some(1.0));
        let by = a.by_outcome();
        assert_eq!(by.len(), 6);
        assert_eq!(by["OK"].count, 2);
        assert_eq!(by["OK"].p99_ms, Some(30.0));
        assert_eq!(by["RESOURCE_EXHAUSTED"].p99_ms, Some(1.0));
        assert_eq!(by["client_deadline"].max_ms, Some(500.0));
        assert_eq!(by["client_limit"].max_ms, Some(900.0));
        assert_eq!(by["transport:UNAVAILABLE"].count, 1);
    }

    #[test]
    fn histogram_buckets_are_upper_inclusive() {
        let h = histogram(&[0.001, 0.0011, 0.050, 100.0]);
        assert_eq!(h.len(), HISTOGRAM_BOUNDS_MS.len() + 1);
        assert_eq!(h[0].le_ms, "1");
        assert_eq!(h[0].count, 1);
        assert_eq!(h[1].count, 1);
        assert_eq!(h.iter().find(|b| b.le_ms == "50").unwrap().count, 1);
        assert_eq!(h.last().unwrap().le_ms, "+Inf");
        assert_eq!(h.last().unwrap().count, 1);
        assert_eq!(h.iter().map(|b| b.count).sum::<u64>(), 4);
    }

    #[test]
    fn server_statuses_have_no_source() {
        let s = tonic::Status::resource_exhausted("queue full");
        assert_eq!(
            classify(&s),
            Outcome::Server(tonic::Code::ResourceExhausted)
        );
        let t = tonic::Status::from_error(Box::new(tonic::TimeoutExpired(())));
        assert_eq!(t.code(), tonic::Code::Cancelled);
        assert_eq!(classify(&t), Outcome::ClientDeadline);
        let io = std::io::Error::new(std::io::ErrorKind::ConnectionReset, "reset");
        let e = tonic::Status::from_error(Box::new(io));
        assert_eq!(classify(&e), Outcome::Transport(tonic::Code::Unknown));
    }
}
