//! Progress of a long stage on stderr. In a terminal, indicatif's bar; in a log (stderr is a
//! file, `nohup`, CI), where a bar prints nothing, one line at a steady interval with the same
//! facts: step, message (e.g. the loss), rate and time left.

use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Seconds between log lines, unless `ADAPLAN_PROGRESS_SECS` says otherwise.
const DEFAULT_EVERY_S: u64 = 30;

struct LogState {
    pos: u64,
    msg: String,
    last: Instant,
    sink: Box<dyn Write + Send>,
}

pub struct Progress {
    bar: Option<indicatif::ProgressBar>,
    what: String,
    len: u64,
    start: Instant,
    every: Duration,
    log: Mutex<LogState>,
}

/// `what pos/len (pct) msg | rate/s | elapsed, ~left` for one log line.
fn line(what: &str, pos: u64, len: u64, msg: &str, elapsed: Duration) -> String {
    let secs = elapsed.as_secs_f64();
    let rate = if secs > 0.0 { pos as f64 / secs } else { 0.0 };
    let pct = if len > 0 {
        100.0 * pos as f64 / len as f64
    } else {
        0.0
    };
    let left = if rate > 0.0 && len >= pos {
        format!(", ~{} left", clock((len - pos) as f64 / rate))
    } else {
        String::new()
    };
    let msg = if msg.is_empty() {
        String::new()
    } else {
        format!(" {msg} |")
    };
    format!(
        "[{what}] {pos}/{len} ({pct:.0}%){msg} {rate:.2}/s | {} elapsed{left}",
        clock(secs)
    )
}

/// 75 -> "1m15s", 4000 -> "1h06m40s".
fn clock(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    match (s / 3600, s % 3600 / 60, s % 60) {
        (0, 0, sec) => format!("{sec}s"),
        (0, m, sec) => format!("{m}m{sec:02}s"),
        (h, m, sec) => format!("{h}h{m:02}m{sec:02}s"),
    }
}

impl Progress {
    /// A bar when stderr is a terminal, log lines every `ADAPLAN_PROGRESS_SECS` (30) otherwise.
    pub fn new(len: u64, what: &str) -> Progress {
        if std::io::stderr().is_terminal() {
            // one screen area for every bar, so stages running at once each keep a line
            static BARS: std::sync::OnceLock<indicatif::MultiProgress> = std::sync::OnceLock::new();
            let bar = BARS
                .get_or_init(indicatif::MultiProgress::new)
                .add(indicatif::ProgressBar::new(len));
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix:>10} [{bar:30}] {pos}/{len} {elapsed_precise} {msg}",
                )
                .expect("a valid template")
                .progress_chars("=> "),
            );
            bar.set_prefix(what.to_string());
            let mut p = Self::to_log(len, what, Duration::MAX, Box::new(std::io::sink()));
            p.bar = Some(bar);
            return p;
        }
        let every = std::env::var("ADAPLAN_PROGRESS_SECS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(DEFAULT_EVERY_S);
        Self::to_log(
            len,
            what,
            Duration::from_secs(every),
            Box::new(std::io::stderr()),
        )
    }

    /// Log lines into `sink` at most every `every` (and at the end).
    pub fn to_log(len: u64, what: &str, every: Duration, sink: Box<dyn Write + Send>) -> Progress {
        let now = Instant::now();
        Progress {
            bar: None,
            what: what.to_string(),
            len,
            start: now,
            every,
            log: Mutex::new(LogState {
                pos: 0,
                msg: String::new(),
                last: now,
                sink,
            }),
        }
    }

    fn update(&self, f: impl FnOnce(&mut LogState)) {
        let mut s = self.log.lock().unwrap();
        f(&mut s);
        if self.bar.is_none() && s.last.elapsed() >= self.every {
            s.last = Instant::now();
            self.emit(&mut s);
        }
    }

    fn emit(&self, s: &mut LogState) {
        let l = line(&self.what, s.pos, self.len, &s.msg, self.start.elapsed());
        let _ = writeln!(s.sink, "{l}");
    }

    pub fn set_position(&self, pos: u64) {
        if let Some(b) = &self.bar {
            b.set_position(pos);
        }
        self.update(|s| s.pos = pos);
    }

    pub fn inc(&self, n: u64) {
        if let Some(b) = &self.bar {
            b.inc(n);
        }
        self.update(|s| s.pos += n);
    }

    pub fn position(&self) -> u64 {
        self.log.lock().unwrap().pos
    }

    pub fn set_message(&self, msg: String) {
        if let Some(b) = &self.bar {
            b.set_message(msg.clone());
        }
        // the message goes out with the next position line
        self.log.lock().unwrap().msg = msg;
    }

    /// A line of its own: above the bar, or to the log.
    pub fn println(&self, msg: String) {
        match &self.bar {
            Some(b) => b.println(msg),
            None => {
                let _ = writeln!(self.log.lock().unwrap().sink, "{msg}");
            }
        }
    }

    /// Ends the bar (left on screen) or writes the last log line.
    pub fn finish(&self) {
        match &self.bar {
            Some(b) => b.finish(),
            None => self.emit(&mut self.log.lock().unwrap()),
        }
    }

    /// Ends the bar and clears it, or writes the last log line.
    pub fn finish_and_clear(&self) {
        match &self.bar {
            Some(b) => b.finish_and_clear(),
            None => self.emit(&mut self.log.lock().unwrap()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    /// A sink the test can read back.
    #[derive(Clone, Default)]
    struct Shared(Arc<Mutex<Vec<u8>>>);

    impl Write for Shared {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn log_lines_carry_step_message_rate_and_time_left() {
        let l = line(
            "diffusion",
            1000,
            4000,
            "loss 0.7421",
            Duration::from_secs(500),
        );
        assert_eq!(
            l,
            "[diffusion] 1000/4000 (25%) loss 0.7421 | 2.00/s | 8m20s elapsed, ~25m00s left"
        );
        assert_eq!(clock(4000.0), "1h06m40s");
        assert_eq!(clock(7.4), "7s");
    }

    #[test]
    fn a_log_gets_a_line_per_interval_and_one_at_the_end() {
        let out = Shared::default();
        // interval 0: every update is due
        let p = Progress::to_log(3, "eval", Duration::ZERO, Box::new(out.clone()));
        p.set_message("continuous".into());
        p.inc(1);
        p.set_position(3);
        p.finish_and_clear();
        let text = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3, "{text}");
        assert!(
            lines[0].starts_with("[eval] 1/3 (33%) continuous |"),
            "{text}"
        );
        assert!(lines[2].starts_with("[eval] 3/3 (100%)"), "{text}");
        // a long interval: only the closing line
        let out = Shared::default();
        let p = Progress::to_log(10, "ppo", Duration::from_secs(3600), Box::new(out.clone()));
        for _ in 0..10 {
            p.inc(1);
        }
        p.finish();
        let text = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
        assert_eq!(text.lines().count(), 1, "{text}");
        assert_eq!(p.position(), 10);
    }
}
