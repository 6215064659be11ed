//! A small reader of the Prometheus text exposition format (version 0.0.4), enough to diff a
//! server's `/metrics` before and after a load level: counters, gauges and histograms
//! (`_bucket{le}`, `_sum`, `_count`) with labels. Plus [`fetch`], a raw HTTP/1.0 GET over a
//! `TcpStream` (no HTTP client dependency).

use std::collections::BTreeMap;
use std::time::Duration;

use anyhow::{Context, bail};
use serde::Serialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// One sample line: `name{labels} value`.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub name: String,
    /// In the order the line gives them.
    pub labels: Vec<(String, String)>,
    pub value: f64,
}

impl Sample {
    pub fn label(&self, key: &str) -> Option<&str> {
        self.labels
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    /// True if every `(key, value)` of `filter` is among the sample's labels.
    pub fn matches(&self, filter: &[(&str, &str)]) -> bool {
        filter.iter().all(|(k, v)| self.label(k) == Some(*v))
    }
}

/// A parse failure, with the 1-based line number.
#[derive(Debug, Clone, PartialEq)]
pub struct ParseError {
    pub line: usize,
    pub message: String,
}

impl std::fmt::Display for ParseError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "metrics line {}: {}", self.line, self.message)
    }
}

impl std::error::Error for ParseError {}

/// A parsed exposition.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Exposition {
    pub samples: Vec<Sample>,
    /// `# TYPE` lines: metric family name -> counter / gauge / histogram / summary / untyped.
    pub types: BTreeMap<String, String>,
}

/// A histogram's cumulative buckets, sum and count.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Histogram {
    /// `(le, cumulative count)`, ascending by `le`; the last is `+Inf` in a complete histogram.
    pub buckets: Vec<(f64, f64)>,
    pub sum: f64,
    pub count: f64,
}

/// One non-cumulative bucket: observations in `(lo, hi]`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Bucket {
    /// Lower bound (exclusive); `None` for the first bucket.
    pub lo: Option<f64>,
    /// Upper bound (inclusive); `None` for `+Inf`.
    pub hi: Option<f64>,
    pub count: f64,
}

impl Histogram {
    /// `self - before`, bucket by bucket (a bucket missing from `before` counts as 0).
    pub fn delta(&self, before: &Histogram) -> Histogram {
        let prev = |le: f64| {
            before
                .buckets
                .iter()
                .find(|(b, _)| b.total_cmp(&le).is_eq())
                .map_or(0.0, |(_, c)| *c)
        };
        Histogram {
            buckets: self
                .buckets
                .iter()
                .map(|(le, c)| (*le, c - prev(*le)))
                .collect(),
            sum: self.sum - before.sum,
            count: self.count - before.count,
        }
    }

    /// Mean observation (`sum / count`), `None` when empty.
    pub fn mean(&self) -> Option<f64> {
        (self.count > 0.0).then(|| self.sum / self.count)
    }

    /// The `q`-quantile (0..1) estimated as Prometheus' `histogram_quantile` does: linear
    /// interpolation inside the bucket that holds it (from 0 for the first bucket; the last
    /// finite bound when it falls in `+Inf`). `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.count <= 0.0 || self.buckets.is_empty() {
            return None;
        }
        let rank = q.clamp(0.0, 1.0) * self.count;
        let (mut lo, mut below) = (0.0f64, 0.0f64);
        for (le, c) in &self.buckets {
            if *c >= rank && *c > below {
                if !le.is_finite() {
                    return Some(lo);
                }
                return Some(lo + (le - lo) * (rank - below) / (c - below));
            }
            if le.is_finite() {
                lo = *le;
            }
            below = *c;
        }
        Some(lo)
    }

    /// The non-cumulative buckets.
    pub fn bucket_counts(&self) -> Vec<Bucket> {
        let mut out = Vec::with_capacity(self.buckets.len());
        let mut lo = None;
        let mut below = 0.0;
        for (le, c) in &self.buckets {
            out.push(Bucket {
                lo,
                hi: le.is_finite().then_some(*le),
                count: c - below,
            });
            lo = Some(*le);
            below = *c;
        }
        out
    }
}

fn err(line: usize, message: impl Into<String>) -> ParseError {
    ParseError {
        line,
        message: message.into(),
    }
}

fn is_name_char(c: char, first: bool) -> bool {
    c.is_ascii_alphabetic() || c == '_' || c == ':' || (!first && c.is_ascii_digit())
}

/// Parses a sample value: a float, `+Inf`, `-Inf` or `NaN`.
pub fn parse_value(s: &str) -> Option<f64> {
    match s {
        "+Inf" | "Inf" => Some(f64::INFINITY),
        "-Inf" => Some(f64::NEG_INFINITY),
        "NaN" => Some(f64::NAN),
        _ => s.parse().ok(),
    }
}

/// Parses `{k="v",...}` starting at `s` (which begins with `{`); returns the labels and the
/// rest of the line after `}`.
/// Label pairs of one sample.
type Labels = Vec<(String, String)>;

fn parse_labels(s: &str, line: usize) -> Result<(Labels, &str), ParseError> {
    let mut labels = Vec::new();
    let mut rest = &s[1..];
    loop {
        rest = rest.trim_start();
        if let Some(r) = rest.strip_prefix('}') {
            return Ok((labels, r));
        }
        let end = rest
            .char_indices()
            .find(|&(i, c)| !is_name_char(c, i == 0))
            .map_or(rest.len(), |(i, _)| i);
        if end == 0 {
            return Err(err(line, format!("bad label name at {rest:?}")));
        }
        let key = rest[..end].to_string();
        rest = rest[end..].trim_start();
        rest = rest
            .strip_prefix('=')
            .ok_or_else(|| err(line, format!("expected '=' after label {key}")))?
            .trim_start();
        rest = rest
            .strip_prefix('"')
            .ok_or_else(|| err(line, format!("expected '\"' for label {key}")))?;
        let mut value = String::new();
        let mut chars = rest.char_indices();
        let close = loop {
            match chars.next() {
                None => return Err(err(line, format!("unterminated value of label {key}"))),
                Some((i, '"')) => break i,
                Some((_, '\\')) => match chars.next() {
                    Some((_, 'n')) => value.push('\n'),
                    Some((_, '\\')) => value.push('\\'),
                    Some((_, '"')) => value.push('"'),
                    Some((_, c)) => {
                        value.push('\\');
                        value.push(c);
                    }
                    None => return Err(err(line, "dangling escape")),
                },
                Some((_, c)) => value.push(c),
            }
        };
        labels.push((key, value));
        rest = rest[close + 1..].trim_start();
        if let Some(r) = rest.strip_prefix(',') {
            rest = r;
        } else if !rest.starts_with('}') {
            return Err(err(line, format!("expected ',' or '}}' at {rest:?}")));
        }
    }
}

impl Exposition {
    /// Parses a text exposition. Comments other than `# TYPE` are skipped; timestamps after
    /// the value are accepted and ignored.
    pub fn parse(text: &str) -> Result<Exposition, ParseError> {
        let mut out = Exposition::default();
        for (i, raw) in text.lines().enumerate() {
            let line = i + 1;
            let l = raw.trim();
            if l.is_empty() {
                continue;
            }
            if let Some(c) = l.strip_prefix('#') {
                let mut parts = c.split_whitespace();
                if parts.next() == Some("TYPE")
                    && let (Some(name), Some(kind)) = (parts.next(), parts.next())
                {
                    out.types.insert(name.to_string(), kind.to_string());
                }
                continue;
            }
            let end = l
                .char_indices()
                .find(|&(i, c)| !is_name_char(c, i == 0))
                .map_or(l.len(), |(i, _)| i);
            if end == 0 {
                return Err(err(line, format!("bad metric name in {l:?}")));
            }
            let name = l[..end].to_string();
            let mut rest = &l[end..];
            let mut labels = Vec::new();
            if rest.starts_with('{') {
                let (ls, r) = parse_labels(rest, line)?;
                labels = ls;
                rest = r;
            }
            let mut fields = rest.split_whitespace();
            let v = fields
                .next()
                .ok_or_else(|| err(line, format!("no value for {name}")))?;
            let value =
                parse_value(v).ok_or_else(|| err(line, format!("bad value {v:?} for {name}")))?;
            if let Some(ts) = fields.next()
                && ts.parse::<i64>().is_err()
            {
                return Err(err(line, format!("bad timestamp {ts:?}")));
            }
            out.samples.push(Sample {
                name,
                labels,
                value,
            });
        }
        Ok(out)
    }

    /// Samples named `name` whose labels include all of `filter`.
    pub fn matching<'a>(
        &'a self,
        name: &'a str,
        filter: &'a [(&'a str, &'a str)],
    ) -> impl Iterator<Item = &'a Sample> + 'a {
        self.samples
            .iter()
            .filter(move |s| s.name == name && s.matches(filter))
    }

    /// The first matching sample's value.
    pub fn value(&self, name: &str, filter: &[(&str, &str)]) -> Option<f64> {
        self.matching(name, filter).next().map(|s| s.value)
    }

    /// Sum over all matching samples (0 when none match).
    pub fn sum(&self, name: &str, filter: &[(&str, &str)]) -> f64 {
        self.matching(name, filter).map(|s| s.value).sum()
    }

    /// Matching samples summed by the value of `label` (samples without it are skipped).
    pub fn by_label(
        &self,
        name: &str,
        label: &str,
        filter: &[(&str, &str)],
    ) -> BTreeMap<String, f64> {
        let mut out = BTreeMap::new();
        for s in self.matching(name, filter) {
            if let Some(v) = s.label(label) {
                *out.entry(v.to_string()).or_insert(0.0) += s.value;
            }
        }
        out
    }

    /// The histogram family `name` (`name_bucket`, `name_sum`, `name_count`) restricted to
    /// series whose labels include `filter`; series that differ in other labels are added up.
    /// `None` if there is no `_count` sample.
    pub fn histogram(&self, name: &str, filter: &[(&str, &str)]) -> Option<Histogram> {
        let count_name = format!("{name}_count");
        let mut counts = self.matching(&count_name, filter).peekable();
        counts.peek()?;
        let count = counts.map(|s| s.value).sum();
        let sum = self.sum(&format!("{name}_sum"), filter);
        let mut buckets: Vec<(f64, f64)> = Vec::new();
        for s in self.matching(&format!("{name}_bucket"), filter) {
            let Some(le) = s.label("le").and_then(parse_value) else {
                continue;
            };
            match buckets.iter_mut().find(|(b, _)| b.total_cmp(&le).is_eq()) {
                Some((_, c)) => *c += s.value,
                None => buckets.push((le, s.value)),
            }
        }
        buckets.sort_by(|a, b| a.0.total_cmp(&b.0));
        Some(Histogram {
            buckets,
            sum,
            count,
        })
    }
}

/// `http://host:port/path` split into `("host", port, "/path")` (port 80 and path `/` by default).
pub fn parse_http_url(url: &str) -> anyhow::Result<(String, u16, String)> {
    let rest = url
        .strip_prefix("http://")
        .with_context(|| format!("metrics URL {url:?} must start with http://"))?;
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    let (host, port) = match authority.strip_prefix('[') {
        // [v6] or [v6]:port
        Some(v6) => {
            let (h, after) = v6
                .split_once(']')
                .with_context(|| format!("unterminated IPv6 address in {url:?}"))?;
            match after.strip_prefix(':') {
                Some(p) => (h, p),
                None if after.is_empty() => (h, "80"),
                None => bail!("bad authority in metrics URL {url:?}"),
            }
        }
        None => authority.rsplit_once(':').unwrap_or((authority, "80")),
    };
    let port: u16 = port
        .parse()
        .with_context(|| format!("bad port in metrics URL {url:?}"))?;
    if host.is_empty() {
        bail!("no host in metrics URL {url:?}");
    }
    Ok((host.to_string(), port, path.to_string()))
}

/// Largest `/metrics` body read (a guard against a wrong URL streaming forever).
const MAX_BODY: u64 = 32 << 20;

/// GETs `url` with HTTP/1.0 (the server closes the connection after the body) and returns the
/// body of a 200 response. The whole exchange is bounded by `timeout`.
pub async fn fetch(url: &str, timeout: Duration) -> anyhow::Result<String> {
    let (host, port, path) = parse_http_url(url)?;
    let exchange = async {
        let mut s = tokio::net::TcpStream::connect((host.as_str(), port))
            .await
            .with_context(|| format!("connecting to {host}:{port}"))?;
        s.write_all(
            format!("GET {path} HTTP/1.0\r\nHost: {host}:{port}\r\nAccept: text/plain\r\n\r\n")
                .as_bytes(),
        )
        .await?;
        let mut buf = Vec::new();
        s.take(MAX_BODY).read_to_end(&mut buf).await?;
        anyhow::Ok(buf)
    };
    let buf = tokio::time::timeout(timeout, exchange)
        .await
        .with_context(|| format!("GET {url} took longer than {timeout:?}"))??;
    let text = String::from_utf8_lossy(&buf);
    let (head, body) = text
        .split_once("\r\n\r\n")
        .with_context(|| format!("GET {url}: no end of HTTP headers"))?;
    let status = head.lines().next().unwrap_or("");
    let code = status.split_whitespace().nth(1).unwrap_or("");
    if code != "200" {
        bail!("GET {url}: {status}");
    }
    Ok(body.to_string())
}

/// [`fetch`] then [`Exposition::parse`].
pub async fn scrape(url: &str, timeout: Duration) -> anyhow::Result<Exposition> {
    let body = fetch(url, timeout).await?;
    Ok(Exposition::parse(&body)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = r#"# HELP bevvlm_requests_total Finished gRPC calls by method and status code
# TYPE bevvlm_requests_total counter
bevvlm_requests_total{code="OK",method="bevvlm.v1.Planner/Plan"} 120
bevvlm_requests_total{code="RESOURCE_EXHAUSTED",method="bevvlm.v1.Planner/Plan"} 7
bevvlm_requests_total{code="OK",method="bevvlm.v1.Planner/GetModelInfo"} 1
# HELP bevvlm_queue_depth Requests waiting for the planner
# TYPE bevvlm_queue_depth gauge
bevvlm_queue_depth 3
# TYPE bevvlm_batch_size histogram
bevvlm_batch_size_bucket{le="1"} 10
bevvlm_batch_size_bucket{le="2"} 14
bevvlm_batch_size_bucket{le="4"} 20
bevvlm_batch_size_bucket{le="+Inf"} 21
bevvlm_batch_size_sum 48
bevvlm_batch_size_count 21
# TYPE bevvlm_stage_duration_seconds histogram
bevvlm_stage_duration_seconds_bucket{stage="plan",le="0.01"} 5
bevvlm_stage_duration_seconds_bucket{stage="plan",le="+Inf"} 6
bevvlm_stage_duration_seconds_sum{stage="plan"} 0.5
bevvlm_stage_duration_seconds_count{stage="plan"} 6
bevvlm_stage_duration_seconds_bucket{stage="queue",le="0.01"} 1
bevvlm_stage_duration_seconds_bucket{stage="queue",le="+Inf"} 2
bevvlm_stage_duration_seconds_sum{stage="queue"} 0.25
bevvlm_stage_duration_seconds_count{stage="queue"} 2
weird_metric{a="x\"y\\z\nw", b = "2",} -Inf 1700000000000
nan_metric NaN
"#;

    #[test]
    fn counters_gauges_and_labels() {
        let e = Exposition::parse(TEXT).unwrap();
        assert_eq!(e.types["bevvlm_requests_total"], "counter");
        assert_eq!(e.types["bevvlm_batch_size"], "histogram");
        assert_eq!(e.value("bevvlm_queue_depth", &[]), Some(3.0));
        let plan = [("method", "bevvlm.v1.Planner/Plan")];
        assert_eq!(e.sum("bevvlm_requests_total", &plan), 127.0);
        assert_eq!(e.sum("bevvlm_requests_total", &[]), 128.0);
        assert_eq!(
            e.value(
                "bevvlm_requests_total",
                &[("code", "RESOURCE_EXHAUSTED"), plan[0]]
            ),
            Some(7.0)
        );
        let by = e.by_label("bevvlm_requests_total", "code", &plan);
        assert_eq!(by.len(), 2);
        assert_eq!(by["OK"], 120.0);
        assert_eq!(e.value("missing", &[]), None);
        assert_eq!(e.sum("missing", &[]), 0.0);
        let w = e.matching("weird_metric", &[]).next().unwrap();
        assert_eq!(w.label("a"), Some("x\"y\\z\nw"));
        assert_eq!(w.label("b"), Some("2"));
        assert_eq!(w.value, f64::NEG_INFINITY);
        assert!(e.value("nan_metric", &[]).unwrap().is_nan());
    }

    #[test]
    fn quantiles_interpolate_like_prometheus() {
        let h = Histogram {
            buckets: vec![
                (0.001, 50.0),
                (0.005, 90.0),
                (0.01, 100.0),
                (f64::INFINITY, 100.0),
            ],
            sum: 0.2,
            count: 100.0,
        };
        assert!((h.quantile(0.5).unwrap() - 0.001).abs() < 1e-12);
        assert!((h.quantile(0.7).unwrap() - 0.003).abs() < 1e-12);
        assert!((h.quantile(0.99).unwrap() - 0.0095).abs() < 1e-12);
        assert!((h.quantile(0.25).unwrap() - 0.0005).abs() < 1e-12);
        assert_eq!(Histogram::default().quantile(0.5), None);
        let tail = Histogram {
            buckets: vec![(0.001, 1.0), (f64::INFINITY, 2.0)],
            sum: 9.0,
            count: 2.0,
        };
        assert_eq!(tail.quantile(0.99), Some(0.001));
    }

    #[test]
    fn histograms_with_labels_and_deltas() {
        let e = Exposition::parse(TEXT).unwrap();
        let h = e.histogram("bevvlm_batch_size", &[]).unwrap();
        assert_eq!(h.count, 21.0);
        assert_eq!(h.sum, 48.0);
        assert_eq!(h.buckets.len(), 4);
        assert_eq!(h.buckets[3].0, f64::INFINITY);
        let b = h.bucket_counts();
        assert_eq!(
            b.iter().map(|b| b.count).collect::<Vec<_>>(),
            vec![10.0, 4.0, 6.0, 1.0]
        );
        assert_eq!(b[0].lo, None);
        assert_eq!(b[1].lo, Some(1.0));
        assert_eq!(b[3].hi, None);
        let plan = e
            .histogram("bevvlm_stage_duration_seconds", &[("stage", "plan")])
            .unwrap();
        assert_eq!(plan.count, 6.0);
        assert!((plan.mean().unwrap() - 0.5 / 6.0).abs() < 1e-12);
        assert_eq!(plan.buckets, vec![(0.01, 5.0), (f64::INFINITY, 6.0)]);
        // Without the stage filter the two series add up.
        let all = e.histogram("bevvlm_stage_duration_seconds", &[]).unwrap();
        assert_eq!(all.count, 8.0);
        assert_eq!(all.buckets, vec![(0.01, 6.0), (f64::INFINITY, 8.0)]);
        assert!(e.histogram("bevvlm_nothing", &[]).is_none());

        let before = Histogram {
            buckets: vec![(1.0, 4.0), (2.0, 4.0), (f64::INFINITY, 5.0)],
            sum: 8.0,
            count: 5.0,
        };
        let d = h.delta(&before);
        assert_eq!(d.count, 16.0);
        assert_eq!(d.sum, 40.0);
        assert_eq!(
            d.buckets,
            vec![(1.0, 6.0), (2.0, 10.0), (4.0, 20.0), (f64::INFINITY, 16.0)]
        );
        assert_eq!(Histogram::default().mean(), None);
    }

    #[test]
    fn real_encoder_output_parses() {
        let m = crate::metrics::Metrics::new();
        m.requests
            .with_label_values(&["bevvlm.v1.Planner/Plan", "OK"])
            .inc_by(3);
        m.batch_size.observe(3.0);
        m.batch_size.observe(1.0);
        m.stage("plan", 12.0);
        m.rejected.with_label_values(&["queue_full"]).inc();
        let e = Exposition::parse(&m.render()).unwrap();
        assert_eq!(
            e.sum(
                "bevvlm_requests_total",
                &[("method", "bevvlm.v1.Planner/Plan")]
            ),
            3.0
        );
        let b = e.histogram("bevvlm_batch_size", &[]).unwrap();
        assert_eq!((b.count, b.sum), (2.0, 4.0));
        assert_eq!(b.bucket_counts()[0].count, 1.0);
        let p = e
            .histogram("bevvlm_stage_duration_seconds", &[("stage", "plan")])
            .unwrap();
        assert!((p.mean().unwrap() - 0.012).abs() < 1e-9);
        assert_eq!(
            e.value("bevvlm_rejected_total", &[("reason", "queue_full")]),
            Some(1.0)
        );
    }

    #[test]
    fn malformed_lines_are_errors() {
        assert!(Exposition::parse("x{a=\"1\"").is_err());
        assert!(Exposition::parse("x{a=1} 2").is_err());
        assert!(Exposition::parse("x abc").is_err());
        assert!(Exposition::parse("x").is_err());
        assert!(Exposition::parse("{a=\"1\"} 2").is_err());
        let e = Exposition::parse("x 1 notatime").unwrap_err();
        assert_eq!(e.line, 1);
    }

    #[test]
    fn http_urls() {
        assert_eq!(
            parse_http_url("http://127.0.0.1:9171/metrics").unwrap(),
            ("127.0.0.1".into(), 9171, "/metrics".into())
        );
        assert_eq!(
            parse_http_url("http://localhost").unwrap(),
            ("localhost".into(), 80, "/".into())
        );
        assert_eq!(
            parse_http_url("http://[::1]:9090/m").unwrap(),
            ("::1".into(), 9090, "/m".into())
        );
        assert!(parse_http_url("https://x/metrics").is_err());
        assert!(parse_http_url("http://x:port/").is_err());
        assert_eq!(parse_http_url("http://[::1]").unwrap().1, 80);
    }

    #[tokio::test]
    async fn fetch_over_loopback() {
        let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = l.local_addr().unwrap();
        let server = tokio::spawn(async move {
            for reply in [
                "HTTP/1.0 200 OK\r\nContent-Type: text/plain\r\n\r\nup 1\n",
                "HTTP/1.0 404 Not Found\r\n\r\nnope",
            ] {
                let (mut s, _) = l.accept().await.unwrap();
                let mut req = vec![0u8; 1024];
                let n = s.read(&mut req).await.unwrap();
                assert!(String::from_utf8_lossy(&req[..n]).starts_with("GET /metrics HTTP/1.0"));
                s.write_all(reply.as_bytes()).await.unwrap();
            }
        });
        let url = format!("http://{addr}/metrics");
        let e = scrape(&url, Duration::from_secs(5)).await.unwrap();
        assert_eq!(e.value("up", &[]), Some(1.0));
        let e = fetch(&url, Duration::from_secs(5)).await.unwrap_err();
        assert!(e.to_string().contains("404"), "{e}");
        server.await.unwrap();
    }
}
