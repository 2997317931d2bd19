//! A worker thread with a stop flag: set and joined on `stop`, `join` or drop.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

pub struct StoppableThread<T> {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<T>>,
}

impl<T: Send + 'static> StoppableThread<T> {
    /// Runs `work(stop_flag)` on a thread called `name`.
    pub fn spawn(name: String, work: impl FnOnce(&AtomicBool) -> T + Send + 'static) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let handle = std::thread::Builder::new()
            .name(name)
            .spawn(move || work(&s))
            .expect("spawning a thread");
        Self {
            stop,
            handle: Some(handle),
        }
    }

    /// Raises the stop flag and waits; `None` if the thread panicked.
    pub fn stop(self) -> Option<T> {
        self.stop.store(true, Ordering::Relaxed);
        self.join()
    }

    /// Waits for the thread to end by itself; `None` if it panicked.
    pub fn join(mut self) -> Option<T> {
        self.handle.take().and_then(|h| h.join().ok())
    }
}

impl<T> Drop for StoppableThread<T> {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
