//! `/metrics` in the Prometheus text format (0.0.4), written by `prometheus-client`: the control
//! loop's tick-lateness histogram, deadline misses, telemetry drops, and requests by protocol,
//! route and status. The crate escapes label values (a route or method name with a quote, a
//! backslash or a newline cannot break the page) and names counters `_total` itself.

use prometheus_client::encoding::{EncodeLabelSet, EncodeMetric, MetricEncoder, NoLabelSet};
use prometheus_client::metrics::MetricType;
use prometheus_client::metrics::counter::{ConstCounter, Counter};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;
use robot_core::control::{LATENESS_BUCKET_NS, LoopStats};
use std::borrow::Cow;

/// Histogram bucket edges reported for tick lateness, µs.
const LATENESS_EDGES_US: [u64; 10] = [5, 10, 25, 50, 100, 200, 500, 1000, 2000, 5000];

/// One request counter's labels.
#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RequestLabels {
    /// "http" or "grpc".
    protocol: &'static str,
    /// The route template or the gRPC method: the router's own `&'static str` (no copy per
    /// request), owned only for a route outside the route table.
    route: Cow<'static, str>,
    /// The HTTP status, or the gRPC status code.
    status: u16,
}

/// Request counters.
#[derive(Debug, Default)]
pub struct Metrics {
    requests: Family<RequestLabels, Counter>,
}

impl Metrics {
    /// Counts one request (`protocol` is "http" or "grpc"; `route` a route template or method).
    /// A counter seen before costs a read lock and a hash lookup: no allocation, no mutex.
    pub fn record(&self, protocol: &'static str, route: impl Into<Cow<'static, str>>, status: u16) {
        self.requests
            .get_or_create(&RequestLabels {
                protocol,
                route: route.into(),
                status,
            })
            .inc();
    }

    /// The metrics page.
    pub fn render(&self, loop_stats: &LoopStats, uptime_s: f64) -> String {
        let mut r = Registry::default();
        r.register(
            "nursebot_uptime_seconds",
            "Seconds since the server started",
            ConstGauge::new(uptime_s),
        );
        let counters = [
            ("nursebot_ticks", "Control-loop ticks run", loop_stats.ticks),
            (
                "nursebot_deadline_misses",
                "Ticks that ended after the next tick's deadline",
                loop_stats.deadline_misses,
            ),
            (
                "nursebot_ticks_skipped",
                "Ticks the control loop skipped when it woke more than ten periods behind (a stalled machine)",
                loop_stats.ticks_skipped,
            ),
            (
                "nursebot_telemetry_dropped",
                "Live telemetry samples the streams' queue could not take (the stored path has its own)",
                loop_stats.telemetry_dropped,
            ),
            (
                "nursebot_pressure_frames_dropped",
                "Pressure frames dropped because the queue was full",
                loop_stats.pressure_dropped,
            ),
            (
                "nursebot_stored_telemetry_dropped",
                "Stored telemetry samples the stored queue could not take (each run is a record_gap of its transfer)",
                loop_stats.stored_telemetry_dropped,
            ),
            (
                "nursebot_stored_pressure_maps_dropped",
                "Stored pressure maps the stored queue could not take",
                loop_stats.stored_pressure_dropped,
            ),
        ];
        for (name, help, value) in counters {
            r.register(name, help, ConstCounter::new(value));
        }
        r.register(
            "nursebot_tick_lateness_seconds",
            "How late each control-loop tick started",
            Lateness::of(loop_stats),
        );
        r.register(
            "nursebot_requests",
            "Requests by protocol, route and status",
            self.requests.clone(),
        );
        let mut out = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::prometheus_text::encode(&mut out, &r);
        out
    }
}

/// The loop's lateness histogram, regrouped from its fine buckets into [`LATENESS_EDGES_US`].
#[derive(Debug)]
struct Lateness {
    /// (upper edge in s, count in this bucket alone), the last edge `+Inf`.
    buckets: Vec<(f64, u64)>,
    sum_s: f64,
    count: u64,
}

impl Lateness {
    fn of(stats: &LoopStats) -> Self {
        let mut buckets: Vec<(f64, u64)> = LATENESS_EDGES_US
            .iter()
            .map(|&us| (us as f64 / 1e6, 0))
            .chain(std::iter::once((f64::INFINITY, 0)))
            .collect();
        for (i, n) in stats.lateness_histogram.iter().enumerate() {
            let upper_us = (i as u64 + 1) * LATENESS_BUCKET_NS / 1000;
            // The first reported edge at or above the fine bucket's upper edge, else +Inf.
            let edge = LATENESS_EDGES_US
                .iter()
                .position(|&e| upper_us <= e)
                .unwrap_or(LATENESS_EDGES_US.len());
            buckets[edge].1 += n;
        }
        Self {
            count: buckets.iter().map(|(_, n)| n).sum(),
            buckets,
            sum_s: stats.lateness_sum_ns as f64 * 1e-9,
        }
    }
}

impl EncodeMetric for Lateness {
    fn encode(&self, mut encoder: MetricEncoder) -> Result<(), std::fmt::Error> {
        encoder.encode_histogram::<NoLabelSet>(self.sum_s, self.count, &self.buckets, None)
    }

    fn metric_type(&self) -> MetricType {
        MetricType::Histogram
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats() -> LoopStats {
        LoopStats {
            ticks: 7,
            deadline_misses: 0,
            ticks_skipped: 0,
            telemetry_dropped: 0,
            pressure_dropped: 0,
            stored_telemetry_dropped: 0,
            stored_pressure_dropped: 0,
            lateness_p50_ns: 0,
            lateness_p99_ns: 0,
            lateness_max_ns: 0,
            lateness_sum_ns: 0,
            lateness_histogram: Vec::new(),
        }
    }

    #[test]
    fn a_route_with_a_quote_or_a_newline_cannot_break_the_page() {
        let m = Metrics::default();
        m.record("http", "/a\"b\nc\\d", 200);
        let page = m.render(&stats(), 1.0);
        assert!(
            page.contains(
                r#"nursebot_requests_total{protocol="http",route="/a\"b\nc\\d",status="200"} 1"#
            ),
            "{page}"
        );
        // Every line is a comment or one sample: the newline did not start a line of its own.
        assert!(
            page.lines()
                .all(|l| l.starts_with('#') || l.starts_with("nursebot_")),
            "{page}"
        );
    }

    #[test]
    fn the_page_keeps_its_names_and_counts() {
        let m = Metrics::default();
        m.record("grpc", "/nursebot.v1.RobotControl/GetState", 0);
        m.record("grpc", "/nursebot.v1.RobotControl/GetState", 0);
        let page = m.render(&stats(), 2.5);
        for line in [
            "# TYPE nursebot_ticks_total counter",
            "nursebot_ticks_total 7",
            "nursebot_uptime_seconds 2.5",
            "# TYPE nursebot_tick_lateness_seconds histogram",
            r#"nursebot_tick_lateness_seconds_bucket{le="+Inf"} 0"#,
            "nursebot_tick_lateness_seconds_count 0",
            r#"nursebot_requests_total{protocol="grpc",route="/nursebot.v1.RobotControl/GetState",status="0"} 2"#,
        ] {
            assert!(page.lines().any(|l| l == line), "{line} in {page}");
        }
        assert_eq!(
            page.matches("nursebot_tick_lateness_seconds_bucket")
                .count(),
            11
        );
    }
}
