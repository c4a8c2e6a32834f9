//! The one progress trait of the pipeline's stages.
//!
//! A stage reports how far it is through `&dyn Progress`; the binary draws bars from it, tests and
//! benchmarks pass [`NoProgress`] or their own recorder. It lives in its own crate, without
//! dependencies, so that every stage crate can take it without taking a progress-bar library.
#![deny(missing_docs)]

/// What a stage reports as it runs; every method has a no-op default. `Sync`, so that a stage may
/// report from worker threads.
pub trait Progress: Sync {
    /// The number of steps became known (or changed).
    fn set_total(&self, _total: u64) {}
    /// `done` steps are done so far (a count, not an increment).
    fn set_done(&self, _done: u64) {}
    /// A short note on the current state, shown beside the count.
    fn set_note(&self, _note: &str) {}
}

/// Progress that goes nowhere.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoProgress;

impl Progress for NoProgress {}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Mutex;

    #[derive(Default)]
    struct Recorder(Mutex<Vec<String>>);

    impl Progress for Recorder {
        fn set_total(&self, total: u64) {
            self.0.lock().unwrap().push(format!("total {total}"));
        }
        fn set_done(&self, done: u64) {
            self.0.lock().unwrap().push(format!("done {done}"));
        }
    }

    fn stage(progress: &dyn Progress) {
        progress.set_total(2);
        progress.set_done(1);
        progress.set_note("half way");
        progress.set_done(2);
    }

    #[test]
    fn reports_reach_the_sink_and_defaults_ignore_the_rest() {
        let r = Recorder::default();
        stage(&r);
        assert_eq!(
            *r.0.lock().unwrap(),
            ["total 2", "done 1", "done 2"].map(String::from)
        );
        stage(&NoProgress);
    }
}
