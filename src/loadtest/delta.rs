//! What the server counted during a phase: the difference of two `/metrics` snapshots.

use std::collections::BTreeMap;

use serde::Serialize;

use super::{PLAN_METHOD, prom, report};

/// Batches whose size fell in one `bevvlm_batch_size` bucket.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BatchBucket {
    /// The sizes the bucket holds: `"3"`, `"5-6"`, `">64"`.
    pub sizes: String,
    pub batches: f64,
}

/// Server-side numbers of one level: differences of two `/metrics` snapshots.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ServerDelta {
    /// `bevvlm_requests_total{method="bevvlm.v1.Planner/Plan"}` by code.
    pub plan_requests: BTreeMap<String, f64>,
    pub plan_requests_total: f64,
    /// Mean of `bevvlm_queue_wait_seconds` (admission to batch start), ms.
    pub queue_wait_mean_ms: Option<f64>,
    pub queue_wait_count: f64,
    /// Mean of `bevvlm_stage_duration_seconds{stage="plan"}`: one planner call (a whole batch), ms.
    pub plan_mean_ms: Option<f64>,
    /// Planner calls (batches).
    pub batches: f64,
    /// Mean of every stage with observations, ms (decode, pca, render, queue, plan, ...).
    pub stage_mean_ms: BTreeMap<String, f64>,
    /// Mean requests per batch (`bevvlm_batch_size`).
    pub batch_size_mean: Option<f64>,
    /// Batches per batch-size bucket, non-cumulative; only buckets with batches.
    pub batch_size: Vec<BatchBucket>,
    /// `bevvlm_rejected_total` by reason.
    pub rejected: BTreeMap<String, f64>,
    pub expired: f64,
    pub cancelled: f64,
    /// `bevvlm_withdrawn_total` by reason: sequences taken out of the running batch
    /// (continuous batching) before they finished.
    pub withdrawn: BTreeMap<String, f64>,
    /// Server-side p99 of `bevvlm_refusal_duration_seconds` by code (receipt to refusal), ms.
    pub refusal_p99_ms: BTreeMap<String, f64>,
    pub queue_depth_after: Option<f64>,
    /// Largest `bevvlm_queue_depth` seen by polling `/metrics` every 0.5 s during the level.
    pub queue_depth_max_sampled: Option<f64>,
    pub queue_capacity: Option<f64>,
}

fn delta_map(a: BTreeMap<String, f64>, b: &BTreeMap<String, f64>) -> BTreeMap<String, f64> {
    let mut out: BTreeMap<String, f64> = a
        .into_iter()
        .map(|(k, v)| {
            let d = v - b.get(&k).copied().unwrap_or(0.0);
            (k, d)
        })
        .collect();
    out.retain(|_, v| *v != 0.0);
    out
}

/// Label of a batch-size bucket `(lo, hi]` for integer sizes: `"3"`, `"5-6"`, `">64"`.
fn size_label(lo: Option<f64>, hi: Option<f64>) -> String {
    // Batch sizes are at least 1.
    let first = lo.map_or(1.0, |l| l.floor() + 1.0);
    match hi {
        None => format!(">{}", report::fmt_num(first - 1.0)),
        Some(h) if h.floor() <= first => report::fmt_num(h.floor()),
        Some(h) => format!("{}-{}", report::fmt_num(first), report::fmt_num(h.floor())),
    }
}

/// The server-side differences between two snapshots.
pub fn server_delta(before: &prom::Exposition, after: &prom::Exposition) -> ServerDelta {
    let plan = [("method", PLAN_METHOD)];
    let plan_requests = delta_map(
        after.by_label("bevvlm_requests_total", "code", &plan),
        &before.by_label("bevvlm_requests_total", "code", &plan),
    );
    let hist = |name: &str, filter: &[(&str, &str)]| {
        let a = after.histogram(name, filter)?;
        Some(match before.histogram(name, filter) {
            Some(b) => a.delta(&b),
            None => a,
        })
    };
    let queue = hist("bevvlm_queue_wait_seconds", &[]).unwrap_or_default();
    let plan_h = hist("bevvlm_stage_duration_seconds", &[("stage", "plan")]).unwrap_or_default();
    let mut stage_mean_ms = BTreeMap::new();
    for stage in after
        .by_label("bevvlm_stage_duration_seconds_count", "stage", &[])
        .keys()
    {
        if let Some(m) =
            hist("bevvlm_stage_duration_seconds", &[("stage", stage)]).and_then(|h| h.mean())
        {
            stage_mean_ms.insert(stage.clone(), m * 1e3);
        }
    }
    let batch = hist("bevvlm_batch_size", &[]).unwrap_or_default();
    let counter = |name: &str| after.sum(name, &[]) - before.sum(name, &[]);
    ServerDelta {
        plan_requests_total: plan_requests.values().sum(),
        plan_requests,
        queue_wait_mean_ms: queue.mean().map(|m| m * 1e3),
        queue_wait_count: queue.count,
        plan_mean_ms: plan_h.mean().map(|m| m * 1e3),
        batches: plan_h.count,
        stage_mean_ms,
        batch_size_mean: batch.mean(),
        batch_size: batch
            .bucket_counts()
            .into_iter()
            .filter(|b| b.count != 0.0)
            .map(|b| BatchBucket {
                sizes: size_label(b.lo, b.hi),
                batches: b.count,
            })
            .collect(),
        rejected: delta_map(
            after.by_label("bevvlm_rejected_total", "reason", &[]),
            &before.by_label("bevvlm_rejected_total", "reason", &[]),
        ),
        expired: counter("bevvlm_expired_total"),
        cancelled: counter("bevvlm_cancelled_total"),
        withdrawn: delta_map(
            after.by_label("bevvlm_withdrawn_total", "reason", &[]),
            &before.by_label("bevvlm_withdrawn_total", "reason", &[]),
        ),
        refusal_p99_ms: after
            .by_label("bevvlm_refusal_duration_seconds_count", "code", &[])
            .keys()
            .filter_map(|code| {
                let h = hist("bevvlm_refusal_duration_seconds", &[("code", code)])?;
                Some((code.clone(), h.quantile(0.99)? * 1e3))
            })
            .collect(),
        queue_depth_after: after.value("bevvlm_queue_depth", &[]),
        queue_depth_max_sampled: None,
        queue_capacity: after.value("bevvlm_queue_capacity", &[]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_size_bucket_labels() {
        assert_eq!(size_label(None, Some(1.0)), "1");
        assert_eq!(size_label(Some(4.0), Some(6.0)), "5-6");
        assert_eq!(size_label(Some(2.0), Some(3.0)), "3");
        assert_eq!(size_label(Some(64.0), None), ">64");
    }

    #[test]
    fn deltas_of_two_snapshots() {
        let m = crate::metrics::Metrics::new();
        m.requests.with_label_values(&[PLAN_METHOD, "OK"]).inc_by(5);
        m.batch_size.observe(2.0);
        m.stage("plan", 10.0);
        m.queue_wait.observe(0.002);
        let before = prom::Exposition::parse(&m.render()).unwrap();
        m.requests.with_label_values(&[PLAN_METHOD, "OK"]).inc_by(3);
        m.requests
            .with_label_values(&[PLAN_METHOD, "RESOURCE_EXHAUSTED"])
            .inc_by(2);
        m.requests
            .with_label_values(&["bevvlm.v1.Planner/GetModelInfo", "OK"])
            .inc();
        m.rejected.with_label_values(&["queue_full"]).inc_by(2);
        for b in [1.0, 3.0, 3.0, 5.0] {
            m.batch_size.observe(b);
        }
        m.stage("plan", 30.0);
        m.stage("plan", 50.0);
        m.queue_wait.observe(0.004);
        m.queue_wait.observe(0.008);
        m.expired.inc();
        let after = prom::Exposition::parse(&m.render()).unwrap();
        let d = server_delta(&before, &after);
        assert_eq!(d.plan_requests_total, 5.0);
        assert_eq!(d.plan_requests["OK"], 3.0);
        assert_eq!(d.plan_requests["RESOURCE_EXHAUSTED"], 2.0);
        assert_eq!(d.rejected["queue_full"], 2.0);
        assert_eq!(d.expired, 1.0);
        assert_eq!(d.cancelled, 0.0);
        assert_eq!(d.batches, 2.0);
        assert!((d.plan_mean_ms.unwrap() - 40.0).abs() < 1e-9);
        assert!((d.queue_wait_mean_ms.unwrap() - 6.0).abs() < 1e-9);
        assert_eq!(d.queue_wait_count, 2.0);
        assert!((d.batch_size_mean.unwrap() - 3.0).abs() < 1e-9);
        let sizes: Vec<(&str, f64)> = d
            .batch_size
            .iter()
            .map(|b| (b.sizes.as_str(), b.batches))
            .collect();
        assert_eq!(sizes, vec![("1", 1.0), ("3", 2.0), ("5-6", 1.0)]);
        assert!((d.stage_mean_ms["plan"] - 40.0).abs() < 1e-9);
    }
}
