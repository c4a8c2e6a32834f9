//! Progress bars (indicatif) shared by every stage, and a log writer that does not tear them.
//!
//! Bars are hidden when stderr is not a terminal or with `--quiet`, so logs and CI output stay clean.

use std::io::{IsTerminal, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

static QUIET: AtomicBool = AtomicBool::new(false);
static MULTI: OnceLock<MultiProgress> = OnceLock::new();

pub fn set_quiet(quiet: bool) {
    QUIET.store(quiet, Ordering::Relaxed);
}

fn multi() -> &'static MultiProgress {
    MULTI.get_or_init(|| {
        let visible = std::io::stderr().is_terminal() && !QUIET.load(Ordering::Relaxed);
        let target = if visible {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        };
        MultiProgress::with_draw_target(target)
    })
}

/// A bar for a stage with a known number of steps.
#[allow(dead_code)]
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let bar = multi().add(ProgressBar::new(len));
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>12.bold} [{bar:40}] {pos}/{len} {per_sec} eta {eta} {msg}",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    bar.set_prefix(what.to_string());
    bar
}

/// A spinner for a stage whose length is unknown (e.g. a video stream).
#[allow(dead_code)]
pub fn spinner(what: &str) -> ProgressBar {
    let bar = multi().add(ProgressBar::new_spinner());
    bar.set_style(
        ProgressStyle::with_template("{prefix:>12.bold} {spinner} {pos} {per_sec} {msg}")
            .expect("static template"),
    );
    bar.set_prefix(what.to_string());
    bar
}

/// A bar (or spinner) that a stage reports to through [`endosfm_progress::Progress`].
pub struct StageBar(ProgressBar);

impl StageBar {
    /// A bar whose length the stage sets.
    pub fn bar(what: &str) -> Self {
        Self(bar(0, what))
    }

    /// A spinner, for a stage that never knows its length.
    pub fn spinner(what: &str) -> Self {
        Self(spinner(what))
    }

    /// Removes the bar once the stage is over.
    pub fn finish(&self) {
        self.0.finish_and_clear();
    }
}

impl endosfm_progress::Progress for StageBar {
    fn set_total(&self, total: u64) {
        self.0.set_length(total);
    }
    fn set_done(&self, done: u64) {
        self.0.set_position(done);
    }
    fn set_note(&self, note: &str) {
        self.0.set_message(note.to_string());
    }
}

/// Log output goes through the MultiProgress so that bars are redrawn below it, not torn.
#[derive(Default)]
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let m = multi();
        if m.is_hidden() {
            std::io::stderr().write_all(buf)?;
        } else {
            let text = String::from_utf8_lossy(buf);
            m.suspend(|| std::io::stderr().write_all(text.as_bytes()))?;
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}
