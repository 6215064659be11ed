//! Terminal tables of a load test.

use std::fmt::Write as _;

use super::LevelReport;

/// A number without trailing zeros: `10`, `2.5`, `0.125`.
pub fn fmt_num(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{v:.0}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// Milliseconds with 3 significant-ish digits; `-` for none.
pub fn fmt_ms(v: Option<f64>) -> String {
    match v {
        None => "-".into(),
        Some(v) if v < 10.0 => format!("{v:.2}"),
        Some(v) if v < 100.0 => format!("{v:.1}"),
        Some(v) => format!("{v:.0}"),
    }
}

fn rps(v: f64) -> String {
    if v < 10.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.1}")
    }
}

/// Every non-OK outcome of a level: `RESOURCE_EXHAUSTED=12 client_deadline=1 transport:UNAVAILABLE=2`
/// (`none` when everything was OK).
pub fn error_breakdown(l: &LevelReport) -> String {
    let mut parts: Vec<String> = l
        .codes
        .iter()
        .filter(|(k, _)| k.as_str() != "OK")
        .map(|(k, v)| format!("{k}={v}"))
        .collect();
    if l.client_deadline > 0 {
        parts.push(format!("client_deadline={}", l.client_deadline));
    }
    if l.client_limit > 0 {
        parts.push(format!("client_limit(hung)={}", l.client_limit));
    }
    for (k, v) in &l.transport_errors {
        parts.push(format!("transport:{k}={v}"));
    }
    if l.not_sent_in_flight_cap > 0 {
        parts.push(format!(
            "not_sent(in-flight cap)={}",
            l.not_sent_in_flight_cap
        ));
    }
    if parts.is_empty() {
        "none".into()
    } else {
        parts.join(" ")
    }
}

/// Client-side table: counts, throughput, latency of OK and of all responses.
pub fn client_table(levels: &[LevelReport]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<10} {:>6} {:>6} {:>5} {:>9} {:>8} {:>8} | {:>7} {:>7} {:>7} {:>7} | {:>7} {:>7} {:>7} {:>7} | errors",
        "level",
        "sent",
        "ok",
        "err",
        "offered/s",
        "ok/s",
        "all/s",
        "p50",
        "p90",
        "p99",
        "max",
        "p50",
        "p90",
        "p99",
        "max"
    );
    let _ = writeln!(
        s,
        "{:<10} {:>6} {:>6} {:>5} {:>9} {:>8} {:>8} | {:^31} | {:^31} |",
        "", "", "", "", "", "", "", "latency of OK (ms)", "latency of all (ms)"
    );
    for l in levels {
        let (o, a) = (&l.latency_ok, &l.latency_all);
        let _ = writeln!(
            s,
            "{:<10} {:>6} {:>6} {:>5} {:>9} {:>8} {:>8} | {:>7} {:>7} {:>7} {:>7} | {:>7} {:>7} {:>7} {:>7} | {}",
            l.label,
            l.sent,
            l.ok,
            l.errors,
            rps(l.offered_rps),
            rps(l.achieved_ok_rps),
            rps(l.achieved_all_rps),
            fmt_ms(o.p50_ms),
            fmt_ms(o.p90_ms),
            fmt_ms(o.p99_ms),
            fmt_ms(o.max_ms),
            fmt_ms(a.p50_ms),
            fmt_ms(a.p90_ms),
            fmt_ms(a.p99_ms),
            fmt_ms(a.max_ms),
            error_breakdown(l),
        );
    }
    s
}

/// Server-side table from the `/metrics` deltas.
pub fn server_table(levels: &[LevelReport]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<10} {:>8} {:>9} {:>9} {:>8} {:>7} {:>9} {:>7} {:>7} {:>6}  {:<28} rejected",
        "level",
        "srv_reqs",
        "queue ms",
        "prep ms",
        "plan ms",
        "batches",
        "mean bs",
        "expired",
        "cancel",
        "depth",
        "batch sizes (size:batches)"
    );
    for l in levels {
        let Some(d) = &l.server else {
            let _ = writeln!(
                s,
                "{:<10} (no server metrics: {})",
                l.label,
                l.server_error.as_deref().unwrap_or("no --metrics-url")
            );
            continue;
        };
        let prep: Option<f64> = ["decode", "pca", "render"]
            .iter()
            .map(|k| d.stage_mean_ms.get(*k).copied())
            .sum();
        let sizes = d
            .batch_size
            .iter()
            .map(|b| format!("{}:{}", b.sizes, fmt_num(b.batches)))
            .collect::<Vec<_>>()
            .join(" ");
        let rejected = if d.rejected.is_empty() {
            "-".to_string()
        } else {
            d.rejected
                .iter()
                .map(|(k, v)| format!("{k}={}", fmt_num(*v)))
                .collect::<Vec<_>>()
                .join(" ")
        };
        let _ = writeln!(
            s,
            "{:<10} {:>8} {:>9} {:>9} {:>8} {:>7} {:>9} {:>7} {:>7} {:>6}  {:<28} {}",
            l.label,
            fmt_num(d.plan_requests_total),
            fmt_ms(d.queue_wait_mean_ms),
            fmt_ms(prep),
            fmt_ms(d.plan_mean_ms),
            fmt_num(d.batches),
            d.batch_size_mean.map_or("-".into(), |m| format!("{m:.2}")),
            fmt_num(d.expired),
            fmt_num(d.cancelled),
            d.queue_depth_max_sampled.map_or("-".into(), fmt_num),
            sizes,
            rejected,
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn number_formats() {
        assert_eq!(fmt_num(10.0), "10");
        assert_eq!(fmt_num(2.5), "2.5");
        assert_eq!(fmt_num(0.125), "0.125");
        assert_eq!(fmt_ms(None), "-");
        assert_eq!(fmt_ms(Some(1.234)), "1.23");
        assert_eq!(fmt_ms(Some(12.34)), "12.3");
        assert_eq!(fmt_ms(Some(1234.4)), "1234");
    }
}
