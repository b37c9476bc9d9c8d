//! Chrome / Perfetto trace JSON ("traceEvents" of complete events), loadable in
//! ui.perfetto.dev or chrome://tracing.

use serde::Serialize;
use std::time::Instant;

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Span {
    pub name: String,
    pub cat: String,
    /// Start and duration in microseconds since the trace began.
    pub ts: f64,
    pub dur: f64,
}

/// Collects spans up to a bound (so a long run cannot grow it without limit).
pub struct Tracer {
    start: Instant,
    pub spans: Vec<Span>,
    pub limit: usize,
}

impl Tracer {
    pub fn new(limit: usize) -> Tracer {
        Tracer {
            start: Instant::now(),
            spans: Vec::new(),
            limit,
        }
    }

    /// Records a span that began at `t0` and ends now.
    pub fn span(&mut self, name: &str, cat: &str, t0: Instant) {
        if self.spans.len() < self.limit {
            let ts = (t0 - self.start).as_secs_f64() * 1e6;
            self.spans.push(Span {
                name: name.into(),
                cat: cat.into(),
                ts,
                dur: t0.elapsed().as_secs_f64() * 1e6,
            });
        }
    }

    pub fn to_json(&self) -> String {
        let events: Vec<serde_json::Value> = self
            .spans
            .iter()
            .map(|s| {
                serde_json::json!({"name": s.name, "cat": s.cat, "ph": "X", "ts": s.ts, "dur": s.dur, "pid": 1, "tid": 1})
            })
            .collect();
        serde_json::json!({ "traceEvents": events, "displayTimeUnit": "ms" }).to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_become_complete_events_and_stop_at_the_limit() {
        let mut t = Tracer::new(2);
        for _ in 0..3 {
            let t0 = Instant::now();
            t.span("sim", "step", t0);
        }
        assert_eq!(t.spans.len(), 2);
        let v: serde_json::Value = serde_json::from_str(&t.to_json()).unwrap();
        assert_eq!(v["traceEvents"][0]["ph"], "X");
        assert_eq!(v["traceEvents"].as_array().unwrap().len(), 2);
    }
}
