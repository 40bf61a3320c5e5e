//! Writing a recording on a thread of its own, so that encoding, CRCs and zstd compression (40 %
//! of `ldvnav run` and most of `ldvnav sim` on one thread: BENCHMARKS.md) run on the second
//! core while this one navigates or simulates.
//!
//! The producer hands items over in batches through a bounded channel (a few batches in flight,
//! so a slow disk holds the producer back instead of filling memory); the thread writes them in
//! the order given, with the same [`ldvnav_record::Writer`] calls the producer would have made,
//! so the file is byte for byte the one a single thread writes. Emptied batches go back to the
//! producer for reuse: a fresh batch per hand-over would page-fault its memory in each time.

use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, sync_channel};
use std::thread::JoinHandle;

use anyhow::{Result, anyhow};

/// Items per batch: large enough that the channel costs nothing per item, small enough that
/// the batches in flight stay in the cache-sized megabytes.
pub const BATCH_ITEMS: usize = 4096;

/// Batches in flight between the producer and the writing thread.
const IN_FLIGHT: usize = 4;

/// The producer's end (see the module documentation).
pub struct WriteThread<T: Send + 'static> {
    tx: Option<SyncSender<Vec<T>>>,
    recycled: Receiver<Vec<T>>,
    batch: Vec<T>,
    thread: Option<JoinHandle<Result<()>>>,
}

/// The writing thread's end: the batches in the order they were sent.
pub struct Feed<T> {
    rx: Receiver<Vec<T>>,
    back: SyncSender<Vec<T>>,
}

impl<T> Feed<T> {
    /// The next batch, `None` once the producer finished. Give each batch back with
    /// [`Feed::recycle`] once written.
    pub fn next_batch(&mut self) -> Option<Vec<T>> {
        self.rx.recv().ok()
    }

    /// Returns an emptied batch to the producer (dropped when the producer has enough).
    pub fn recycle(&self, mut batch: Vec<T>) {
        batch.clear();
        let _ = self.back.try_send(batch);
    }
}

impl<T: Send + 'static> WriteThread<T> {
    /// Starts `body` on a new thread; it consumes the batches until the producer finishes.
    pub fn spawn(body: impl FnOnce(Feed<T>) -> Result<()> + Send + 'static) -> Result<Self> {
        let (tx, rx) = sync_channel(IN_FLIGHT);
        let (back, recycled) = sync_channel(IN_FLIGHT + 1);
        let thread = std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || body(Feed { rx, back }))?;
        Ok(Self {
            tx: Some(tx),
            recycled,
            batch: Vec::with_capacity(BATCH_ITEMS),
            thread: Some(thread),
        })
    }

    /// Queues one item (handed over with its batch).
    pub fn push(&mut self, item: T) {
        self.batch.push(item);
        if self.batch.len() >= BATCH_ITEMS {
            self.hand_over();
        }
    }

    /// Hands the current batch over now (if it holds anything).
    pub fn hand_over(&mut self) {
        if self.batch.is_empty() {
            return;
        }
        let next = match self.recycled.try_recv() {
            Ok(b) => b,
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => {
                Vec::with_capacity(BATCH_ITEMS)
            }
        };
        let full = std::mem::replace(&mut self.batch, next);
        if let Some(tx) = &self.tx
            && tx.send(full).is_err()
        {
            // The thread stopped on an error: stop sending; `finish` reports it.
            self.tx = None;
        }
    }

    /// Hands over the last batch, waits for the thread to write everything and returns its
    /// result.
    pub fn finish(mut self) -> Result<()> {
        self.hand_over();
        self.tx = None;
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(anyhow!("the MCAP writing thread panicked")),
            None => Ok(()),
        }
    }
}

impl<T: Send + 'static> Drop for WriteThread<T> {
    fn drop(&mut self) {
        // Unfinished (an error on the producer's side): close the channel so the thread ends,
        // and wait for it, so no thread outlives the file it writes.
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[test]
    fn items_arrive_in_order_across_batches_and_errors_are_returned() {
        let seen = Arc::new(Mutex::new(Vec::new()));
        let s = Arc::clone(&seen);
        let mut w = WriteThread::spawn(move |mut feed: Feed<u64>| {
            while let Some(b) = feed.next_batch() {
                s.lock().unwrap().extend_from_slice(&b);
                feed.recycle(b);
            }
            Ok(())
        })
        .unwrap();
        let n = 3 * BATCH_ITEMS as u64 + 17;
        for k in 0..n {
            w.push(k);
        }
        w.finish().unwrap();
        assert_eq!(*seen.lock().unwrap(), (0..n).collect::<Vec<_>>());

        // A thread that fails after its first batch: the producer goes on unharmed and the
        // error comes back from `finish`.
        let mut w = WriteThread::spawn(|mut feed: Feed<u64>| {
            feed.next_batch();
            Err(anyhow!("disk full"))
        })
        .unwrap();
        for k in 0..n {
            w.push(k);
        }
        assert_eq!(w.finish().unwrap_err().to_string(), "disk full");
    }
}
