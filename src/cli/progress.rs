//! Progress bars: shown on a terminal, hidden with `-q` or when stderr is not a terminal.
//!
//! The library reports progress through a plain callback `(stage, done, total)`; the
//! [`StageBars`] adapter turns it into one indicatif bar per stage.

use std::io::IsTerminal;
use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// One bar per stage, created when the stage first reports and finished when the next
/// stage starts (or when the adapter is dropped).
pub struct StageBars {
    enabled: bool,
    current: Mutex<Option<(String, ProgressBar)>>,
}

impl StageBars {
    /// Bars are drawn only when not quiet and stderr is a terminal.
    pub fn new(quiet: bool) -> Self {
        StageBars {
            enabled: !quiet && std::io::stderr().is_terminal(),
            current: Mutex::new(None),
        }
    }

    /// The callback to hand to the library.
    pub fn report(&self, stage: &str, done: u64, total: u64) {
        if !self.enabled {
            return;
        }
        let Ok(mut cur) = self.current.lock() else {
            return;
        };
        let same = cur.as_ref().is_some_and(|(s, _)| s == stage);
        if !same {
            if let Some((_, pb)) = cur.take() {
                pb.finish();
            }
            let pb = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            pb.set_style(
                ProgressStyle::with_template("{prefix:>12} [{bar:30}] {pos}/{len} ({elapsed})")
                    .unwrap_or_else(|_| ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            pb.set_prefix(stage.to_string());
            *cur = Some((stage.to_string(), pb));
        }
        if let Some((_, pb)) = cur.as_ref() {
            pb.set_length(total);
            pb.set_position(done);
        }
    }
}

impl Drop for StageBars {
    fn drop(&mut self) {
        if let Ok(mut cur) = self.current.lock() {
            if let Some((_, pb)) = cur.take() {
                pb.finish();
            }
        }
    }
}
