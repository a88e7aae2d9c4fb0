//! Limits on concurrent views (issue 37): each viewer runs at most [`PER_VIEWER`] of their
//! project views at once (the rest wait their turn, and past [`MAX_WAITING`] waiting are
//! refused), and all viewers together at most one per core, so that however many researchers
//! open the label browser or the dashboard at once, the annotators' routes keep a core and
//! their own connections ([`for_annotators`]).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// Views one viewer runs at once.
pub const PER_VIEWER: usize = 2;
/// Views one viewer may have waiting beyond those; more are refused (429).
pub const MAX_WAITING: usize = 8;

/// The semaphores, per viewer and for all.
#[derive(Debug)]
pub struct ViewLimits {
    all: Arc<Semaphore>,
    viewers: Mutex<HashMap<i64, Arc<Viewer>>>,
}

#[derive(Debug)]
struct Viewer {
    running: Arc<Semaphore>,
    waiting: Arc<Semaphore>,
}

/// Held while a view runs.
#[derive(Debug)]
pub struct ViewPermit {
    _all: OwnedSemaphorePermit,
    _own: OwnedSemaphorePermit,
    // Held while running too: the waiting semaphore counts running and waiting views.
    _queued: OwnedSemaphorePermit,
}

impl ViewLimits {
    /// At most `all` views at once (at least 1).
    pub fn new(all: usize) -> ViewLimits {
        ViewLimits { all: Arc::new(Semaphore::new(all.max(1))), viewers: Mutex::new(HashMap::new()) }
    }

    /// Waits for viewer `user_id`'s turn; `None` when they already have [`MAX_WAITING`]
    /// views waiting.
    pub async fn enter(&self, user_id: i64) -> Option<ViewPermit> {
        let viewer = {
            let mut map = self.viewers.lock().expect("view limits lock");
            // Forget viewers with nothing running or waiting (the map stays as small as the
            // set of people viewing now).
            if map.len() > 64 {
                map.retain(|_, v| Arc::strong_count(v) > 1);
            }
            map.entry(user_id)
                .or_insert_with(|| {
                    Arc::new(Viewer {
                        running: Arc::new(Semaphore::new(PER_VIEWER)),
                        waiting: Arc::new(Semaphore::new(PER_VIEWER + MAX_WAITING)),
                    })
                })
                .clone()
        };
        let queued = viewer.waiting.clone().try_acquire_owned().ok()?;
        let own = viewer.running.clone().acquire_owned().await.ok()?;
        let all = self.all.clone().acquire_owned().await.ok()?;
        Some(ViewPermit { _all: all, _own: own, _queued: queued })
    }
}

/// Runs `f` (an annotator's request, or the health check) on the annotators' own database
/// connections, which no researcher's view can hold.
pub async fn for_annotators<F: std::future::Future>(f: F) -> F::Output {
    crate::store::in_lane(crate::store::Lane::Annotators, f).await
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn a_viewer_runs_two_at_once_and_is_refused_past_the_queue() {
        let limits = Arc::new(ViewLimits::new(8));
        let first = limits.enter(1).await.unwrap();
        let _second = limits.enter(1).await.unwrap();
        // The third waits: it gets no permit while the first two run.
        let l = limits.clone();
        let third = tokio::spawn(async move { l.enter(1).await.map(|_| ()) });
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(!third.is_finished());
        // Another viewer is not held up by the first.
        assert!(tokio::time::timeout(Duration::from_secs(1), limits.enter(2)).await.unwrap().is_some());
        drop(first);
        assert!(tokio::time::timeout(Duration::from_secs(1), third).await.unwrap().unwrap().is_some());
        // With two running and MAX_WAITING waiting, one more is refused at once.
        let _a = limits.enter(3).await.unwrap();
        let _b = limits.enter(3).await.unwrap();
        let waiters: Vec<_> = (0..MAX_WAITING)
            .map(|_| {
                let l = limits.clone();
                tokio::spawn(async move { l.enter(3).await.map(|_| ()) })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(50)).await;
        let refused = tokio::time::timeout(Duration::from_secs(1), limits.enter(3)).await;
        assert!(refused.expect("refused at once, not queued").is_none());
        for w in waiters {
            w.abort();
        }
    }

    #[tokio::test]
    async fn all_viewers_together_are_bounded() {
        let limits = Arc::new(ViewLimits::new(2));
        let _a = limits.enter(1).await.unwrap();
        let _b = limits.enter(2).await.unwrap();
        assert!(tokio::time::timeout(Duration::from_millis(50), limits.enter(3)).await.is_err());
    }
}
