//! `/metrics` in the Prometheus text format: the control loop's tick-lateness histogram, deadline
//! misses, telemetry drops, and requests by protocol, route and status.

use robot_core::control::{LATENESS_BUCKET_US, LoopStats};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Mutex;

/// Histogram bucket edges reported for tick lateness, µs.
const LATENESS_EDGES_US: [u64; 10] = [5, 10, 25, 50, 100, 200, 500, 1000, 2000, 5000];

/// Request counters.
#[derive(Debug, Default)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(&'static str, String, u16), u64>>,
}

impl Metrics {
    /// Counts one request (`protocol` is "http" or "grpc"; `route` a route template or method).
    pub fn record(&self, protocol: &'static str, route: &str, status: u16) {
        let mut m = self.requests.lock().unwrap_or_else(|e| e.into_inner());
        *m.entry((protocol, route.to_string(), status)).or_insert(0) += 1;
    }

    /// The metrics page.
    pub fn render(&self, loop_stats: &LoopStats, uptime_s: f64) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "# HELP nursebot_uptime_seconds Seconds since the server started.\n# TYPE nursebot_uptime_seconds gauge\nnursebot_uptime_seconds {uptime_s}"
        );
        let _ = writeln!(
            out,
            "# HELP nursebot_ticks_total Control-loop ticks run.\n# TYPE nursebot_ticks_total counter\nnursebot_ticks_total {}",
            loop_stats.ticks
        );
        let _ = writeln!(
            out,
            "# HELP nursebot_deadline_misses_total Ticks that ended after the next tick's deadline.\n# TYPE nursebot_deadline_misses_total counter\nnursebot_deadline_misses_total {}",
            loop_stats.deadline_misses
        );
        let _ = writeln!(
            out,
            "# HELP nursebot_telemetry_dropped_total Live telemetry samples the streams' queue could not take (the stored path has its own).\n# TYPE nursebot_telemetry_dropped_total counter\nnursebot_telemetry_dropped_total {}",
            loop_stats.telemetry_dropped
        );
        let _ = writeln!(
            out,
            "# HELP nursebot_pressure_frames_dropped_total Pressure frames dropped because the queue was full.\n# TYPE nursebot_pressure_frames_dropped_total counter\nnursebot_pressure_frames_dropped_total {}",
            loop_stats.pressure_dropped
        );
        let _ = writeln!(
            out,
            "# HELP nursebot_stored_telemetry_dropped_total Stored telemetry samples the stored queue could not take (each run is a record_gap of its transfer).\n# TYPE nursebot_stored_telemetry_dropped_total counter\nnursebot_stored_telemetry_dropped_total {}",
            loop_stats.stored_telemetry_dropped
        );
        let _ = writeln!(
            out,
            "# HELP nursebot_stored_pressure_maps_dropped_total Stored pressure maps the stored queue could not take.\n# TYPE nursebot_stored_pressure_maps_dropped_total counter\nnursebot_stored_pressure_maps_dropped_total {}",
            loop_stats.stored_pressure_dropped
        );
        let _ = writeln!(
            out,
            "# HELP nursebot_tick_lateness_seconds How late each control-loop tick started.\n# TYPE nursebot_tick_lateness_seconds histogram"
        );
        let mut cumulative = 0u64;
        let mut edge = 0;
        for (i, count) in loop_stats.lateness_histogram.iter().enumerate() {
            let upper_us = (i as u64 + 1) * LATENESS_BUCKET_US;
            while edge < LATENESS_EDGES_US.len() && upper_us > LATENESS_EDGES_US[edge] {
                let _ = writeln!(
                    out,
                    "nursebot_tick_lateness_seconds_bucket{{le=\"{}\"}} {cumulative}",
                    LATENESS_EDGES_US[edge] as f64 / 1e6
                );
                edge += 1;
            }
            cumulative += count;
        }
        while edge < LATENESS_EDGES_US.len() {
            let _ = writeln!(
                out,
                "nursebot_tick_lateness_seconds_bucket{{le=\"{}\"}} {cumulative}",
                LATENESS_EDGES_US[edge] as f64 / 1e6
            );
            edge += 1;
        }
        let _ = writeln!(
            out,
            "nursebot_tick_lateness_seconds_bucket{{le=\"+Inf\"}} {cumulative}\nnursebot_tick_lateness_seconds_sum {}\nnursebot_tick_lateness_seconds_count {cumulative}",
            loop_stats.lateness_sum_s
        );
        let _ = writeln!(
            out,
            "# HELP nursebot_requests_total Requests by protocol, route and status.\n# TYPE nursebot_requests_total counter"
        );
        let m = self.requests.lock().unwrap_or_else(|e| e.into_inner());
        for ((protocol, route, status), n) in m.iter() {
            let _ = writeln!(
                out,
                "nursebot_requests_total{{protocol=\"{protocol}\",route=\"{route}\",status=\"{status}\"}} {n}"
            );
        }
        out
    }
}
