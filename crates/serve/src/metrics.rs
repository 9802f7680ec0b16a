//! `/metrics`: request counters, recent latencies and the server's limits in use, as JSON or in
//! Prometheus' text format.

use std::collections::VecDeque;

use axum::http::{HeaderMap, Uri};
use strata_vla::{Route, RouteCounts};

/// Request counters and recent latencies for `/metrics` and the periodic log line.
#[derive(Default)]
pub(crate) struct Metrics {
    pub connections: u64,
    pub open_connections: u64,
    /// TCP connections answered 503 because `--max-connections` were open.
    pub refused_connections: u64,
    /// Requests answered "server busy" because `--max-queued-requests` already waited.
    pub busy_requests: u64,
    /// Connections closed for silence (`--idle-timeout-s`) or a request that stopped arriving
    /// (`--request-timeout-s`), or a client that stopped reading its replies.
    pub timed_out: u64,
    pub requests: u64,
    pub errors: u64,
    /// Requests refused because the actions were NaN / ±inf (also counted in `errors`).
    pub non_finite_actions: u64,
    pub routes: RouteCounts,
    pub latencies_ms: VecDeque<f64>,
    /// Over all requests (the quantiles cover the last [`Self::WINDOW`]).
    pub latency_sum_ms: f64,
}

impl Metrics {
    const WINDOW: usize = 1000;

    pub fn record(&mut self, ms: f64, route: Option<Route>) {
        self.requests += 1;
        self.latency_sum_ms += ms;
        if self.latencies_ms.len() == Self::WINDOW {
            self.latencies_ms.pop_front();
        }
        self.latencies_ms.push_back(ms);
        if let Some(r) = route {
            self.routes.add(r);
        }
    }

    fn percentile(&self, p: f64) -> Option<f64> {
        let mut v: Vec<f64> = self.latencies_ms.iter().copied().collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(v[((v.len() - 1) as f64 * p).round() as usize])
    }

    pub fn json(&self, gauges: &Gauges) -> serde_json::Value {
        let served = self.routes.total().max(1) as f64;
        serde_json::json!({
            "connections": self.connections,
            "requests": self.requests,
            "errors": self.errors,
            "non_finite_actions": self.non_finite_actions,
            "open_connections": self.open_connections,
            "refused_connections": self.refused_connections,
            "busy_requests": self.busy_requests,
            "timed_out": self.timed_out,
            "queued_requests": gauges.queued_requests,
            "buffered_bytes": gauges.buffered_bytes,
            "tcp_connections": gauges.tcp_connections,
            "limits": {
                "max_connections": gauges.max_connections,
                "max_buffered_bytes": gauges.max_buffered_bytes,
                "max_queued_requests": gauges.max_queued_requests,
            },
            "latency_ms": {"p50": self.percentile(0.5), "p90": self.percentile(0.9), "p99": self.percentile(0.99)},
            "routes": self.routes,
            "hit_rate": self.routes.hit as f64 / served,
            "skip_rate": (self.routes.bypass + self.routes.hit) as f64 / served,
        })
    }

    /// The same numbers in Prometheus' text exposition format (version 0.0.4): counters end in
    /// `_total`, latency is a summary in seconds over the recent window.
    pub fn prometheus(&self, gauges: &Gauges) -> String {
        use std::fmt::Write;
        let mut out = String::new();
        let mut family = |name: &str, kind: &str, help: &str, samples: &[(String, f64)]| {
            let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
            for (labels, v) in samples {
                let _ = writeln!(out, "{name}{labels} {v}");
            }
        };
        let one = |v: f64| [(String::new(), v)];
        family(
            "strata_connections_total",
            "counter",
            "Websocket connections accepted.",
            &one(self.connections as f64),
        );
        family(
            "strata_connections_open",
            "gauge",
            "Websocket connections open now.",
            &one(self.open_connections as f64),
        );
        family(
            "strata_requests_total",
            "counter",
            "Inference requests answered with actions.",
            &one(self.requests as f64),
        );
        family(
            "strata_request_errors_total",
            "counter",
            "Requests answered with an error message.",
            &one(self.errors as f64),
        );
        family(
            "strata_non_finite_actions_total",
            "counter",
            "Requests refused because the policy's actions were NaN or infinite.",
            &one(self.non_finite_actions as f64),
        );
        family(
            "strata_connections_refused_total",
            "counter",
            "TCP connections answered 503 because --max-connections were open.",
            &one(self.refused_connections as f64),
        );
        family(
            "strata_requests_busy_total",
            "counter",
            "Requests refused because --max-queued-requests already waited for the model.",
            &one(self.busy_requests as f64),
        );
        family(
            "strata_connections_timed_out_total",
            "counter",
            "Connections closed for silence, a stalled request or unread replies.",
            &one(self.timed_out as f64),
        );
        family(
            "strata_requests_queued",
            "gauge",
            "Requests waiting for the model now.",
            &one(gauges.queued_requests as f64),
        );
        family(
            "strata_buffered_bytes",
            "gauge",
            "Request bytes read from clients and not yet answered.",
            &one(gauges.buffered_bytes as f64),
        );
        family(
            "strata_tcp_connections",
            "gauge",
            "TCP connections holding a --max-connections slot now (this scrape's included).",
            &one(gauges.tcp_connections as f64),
        );
        let routes = Route::ALL
            .iter()
            .map(|&r| {
                (
                    format!("{{route=\"{}\"}}", r.name()),
                    self.routes.get(r) as f64,
                )
            })
            .collect::<Vec<_>>();
        family(
            "strata_geometry_routes_total",
            "counter",
            "StrataVLA requests by geometry route (bypass, cache hit, miss).",
            &routes,
        );
        let mut latency: Vec<(String, f64)> = [0.5, 0.9, 0.99]
            .iter()
            .filter_map(|&q| {
                self.percentile(q)
                    .map(|ms| (format!("{{quantile=\"{q}\"}}"), ms / 1e3))
            })
            .collect();
        latency.push(("_sum".into(), self.latency_sum_ms / 1e3));
        latency.push(("_count".into(), self.requests as f64));
        // `_sum` / `_count` are suffixes of the metric name, not labels.
        let _ = writeln!(
            out,
            "# HELP strata_request_duration_seconds Request time from receipt to reply sent (quantiles over the last {} requests).\n# TYPE strata_request_duration_seconds summary",
            Self::WINDOW
        );
        for (suffix, v) in latency {
            let (name, labels) = match suffix.strip_prefix('_') {
                Some(s) => (
                    format!("strata_request_duration_seconds_{s}"),
                    String::new(),
                ),
                None => ("strata_request_duration_seconds".to_string(), suffix),
            };
            let _ = writeln!(out, "{name}{labels} {v}");
        }
        out
    }
}

/// Which `/metrics` format a request asks for: `?format=json|prometheus`, else Prometheus when
/// `Accept` names `text/plain` or OpenMetrics (what Prometheus' scraper sends) and not JSON,
/// else JSON.
pub(crate) fn wants_prometheus(uri: &Uri, headers: &HeaderMap) -> Result<bool, String> {
    let format = uri
        .query()
        .unwrap_or("")
        .split('&')
        .find_map(|kv| kv.strip_prefix("format="));
    match format {
        Some("prometheus") => return Ok(true),
        Some("json") => return Ok(false),
        Some(other) => return Err(format!("unknown format {other:?} (json, prometheus)")),
        None => {}
    }
    let accept = headers
        .get(axum::http::header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    Ok(!accept.contains("application/json")
        && (accept.contains("text/plain") || accept.contains("application/openmetrics-text")))
}

/// Values read at scrape time rather than counted.
pub(crate) struct Gauges {
    pub queued_requests: usize,
    pub buffered_bytes: usize,
    /// TCP connections holding a `--max-connections` slot (websockets, HTTP requests being
    /// answered, the scrape itself, connections still sending their request head).
    pub tcp_connections: usize,
    pub max_connections: usize,
    pub max_buffered_bytes: usize,
    pub max_queued_requests: usize,
}
