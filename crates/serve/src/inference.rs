//! The model runs on one dedicated thread, never on the async workers (issue 13: a model lock
//! taken on a worker made `/healthz` wait ~570 ms behind a long request).
//!
//! Connections hand their decoded request and episode to [`InferenceThread::submit`]
//! and await the reply; at most `max_queued` requests wait behind the one running, and a
//! request beyond that is refused at once ([`Busy`]) instead of growing a queue without bound.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::sync::Arc;

use tokio::sync::oneshot;

use crate::episode::{Episode, EpisodeKey};
use crate::error::RequestError;
use crate::msgpack::Value;
use crate::server::{new_cache, Runner};

/// What one request gives back: the reply (or an error message for the client) and the
/// connection's episode (with a fresh cache when inference panicked).
pub type Outcome = (Result<Value, RequestError>, Episode);

struct Job {
    obs: Value,
    episode: Episode,
    reply: oneshot::Sender<Outcome>,
}

/// The queue is full: `max_queued` requests already wait for the model.
#[derive(Debug)]
pub struct Busy {
    pub max_queued: usize,
}

/// Handle to the inference thread (the thread ends when the handle drops).
pub struct InferenceThread {
    jobs: SyncSender<Job>,
    waiting: Arc<AtomicUsize>,
    max_queued: usize,
    /// Each episode's geometry cache (`None`: `--no-cache`).
    cache: Option<crate::server::CacheSpec>,
    /// `--noise-seed` of each episode's noise.
    seed: u64,
}

impl InferenceThread {
    /// Moves `runner` onto its own thread; `max_queued` requests may wait behind the running
    /// one.
    pub fn spawn(runner: Runner, max_queued: usize) -> std::io::Result<Self> {
        let (spec, seed) = (runner.cache_spec(), runner.noise_seed());
        let (jobs, rx) = sync_channel::<Job>(max_queued);
        let waiting = Arc::new(AtomicUsize::new(0));
        let w = waiting.clone();
        std::thread::Builder::new()
            .name("strata-inference".into())
            .spawn(move || {
                let mut runner = runner;
                while let Ok(Job {
                    obs,
                    mut episode,
                    reply,
                }) = rx.recv()
                {
                    w.fetch_sub(1, Ordering::AcqRel);
                    // The runner keeps no per-request state a panic could leave half-updated
                    // (episodes belong to connections), so the thread keeps serving.
                    let out = catch_unwind(AssertUnwindSafe(|| runner.infer(&mut episode, &obs)));
                    let outcome = match out {
                        Ok(r) => (r, episode),
                        Err(panic) => {
                            let what = panic
                                .downcast_ref::<String>()
                                .map(String::as_str)
                                .or_else(|| panic.downcast_ref::<&str>().copied())
                                .unwrap_or("a panic");
                            tracing::error!(event = "inference panicked", error = %what);
                            // The cache may be half-updated; the noise generator is one word.
                            episode.cache = new_cache(spec);
                            (
                                Err(RequestError::Internal(format!("inference failed: {what}"))),
                                episode,
                            )
                        }
                    };
                    // A client gone meanwhile is not an error.
                    let _ = reply.send(outcome);
                }
            })?;
        Ok(Self {
            jobs,
            waiting,
            max_queued,
            cache: spec,
            seed,
        })
    }

    /// A fresh episode for a connection (no model access).
    pub fn new_episode(&self, key: EpisodeKey) -> Episode {
        Episode::new(self.cache, self.seed, key)
    }

    /// Requests waiting for the model now (not counting the one running).
    pub fn waiting(&self) -> usize {
        self.waiting.load(Ordering::Relaxed)
    }

    /// Queues one request; the receiver yields its outcome. Refused when the queue is full
    /// (the episode comes back with the error).
    pub fn submit(
        &self,
        obs: Value,
        episode: Episode,
    ) -> Result<oneshot::Receiver<Outcome>, (Busy, Episode)> {
        let (reply, rx) = oneshot::channel();
        self.waiting.fetch_add(1, Ordering::AcqRel);
        match self.jobs.try_send(Job {
            obs,
            episode,
            reply,
        }) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(job) | TrySendError::Disconnected(job)) => {
                self.waiting.fetch_sub(1, Ordering::AcqRel);
                Err((
                    Busy {
                        max_queued: self.max_queued,
                    },
                    job.episode,
                ))
            }
        }
    }
}
