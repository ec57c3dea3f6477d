//! The live telemetry feed: a bounded, lossy broadcast to any number of subscribers.
//!
//! The experiment publishes into a ring of fixed size ([`tokio::sync::broadcast`]);
//! publishing never waits. A subscriber that falls more than the ring behind loses the
//! oldest messages and is told how many (a [`LiveMessage::Lagged`]), so a slow or
//! stuck client never delays control or recording and never makes the daemon grow.
//!
//! Each message of a device travels with its log time: the time the recording of
//! the same experiment logs it at (`epoch_ns + time_us * 1000`, device time on the
//! session's host-aligned epoch), so that the Foxglove view places it where the
//! recording does, whenever it is sent and to whichever client.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use tokio::sync::broadcast;

use super::api::{LiveMessage, LiveStatus};

/// Messages buffered per subscriber before the oldest are dropped.
pub const DEFAULT_CAPACITY: usize = 4096;

/// A live message with its log time.
#[derive(Debug, Clone, PartialEq)]
pub struct Stamped {
    /// Log time, ns since the Unix epoch, as the recording logs the message; `None`
    /// for messages that are not the device's (job changes).
    pub log_time_ns: Option<u64>,
    /// The message.
    pub message: LiveMessage,
}

/// The publishing side; cheap to clone.
#[derive(Debug, Clone)]
pub struct LiveFeed {
    tx: broadcast::Sender<Stamped>,
    dropped: Arc<AtomicU64>,
    capacity: usize,
}

impl LiveFeed {
    /// A feed keeping `capacity` messages for the slowest subscriber.
    pub fn new(capacity: usize) -> Self {
        let (tx, _) = broadcast::channel(capacity.max(1));
        Self {
            tx,
            dropped: Arc::new(AtomicU64::new(0)),
            capacity: capacity.max(1),
        }
    }

    /// Publishes a message without a log time; never waits.
    pub fn publish(&self, msg: LiveMessage) {
        self.publish_at(None, msg);
    }

    /// Publishes a message logged at `log_time_ns` (see [`Stamped`]); never waits,
    /// and costs almost nothing with no subscriber.
    pub fn publish_at(&self, log_time_ns: Option<u64>, msg: LiveMessage) {
        if self.tx.receiver_count() > 0 {
            // The ring is full: this message overwrites the oldest one, which the
            // slowest subscriber has not read (counted here, since a stuck
            // subscriber never comes to read its lag).
            if self.tx.len() >= self.capacity {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
            // An error only means that every subscriber left meanwhile.
            let _ = self.tx.send(Stamped {
                log_time_ns,
                message: msg,
            });
        }
    }

    /// Whether anyone subscribes now: a publisher with nothing to send to skips
    /// building its messages.
    pub fn has_subscribers(&self) -> bool {
        self.tx.receiver_count() > 0
    }

    /// A new subscriber, seeing messages published from now on.
    pub fn subscribe(&self) -> Subscriber {
        Subscriber {
            rx: self.tx.subscribe(),
        }
    }

    /// Messages kept per subscriber.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Subscribers now, and messages overwritten before the slowest subscriber read
    /// them so far.
    pub fn status(&self) -> LiveStatus {
        LiveStatus {
            subscribers: self.tx.receiver_count() as u64,
            dropped: self.dropped.load(Ordering::Relaxed),
        }
    }
}

/// One subscriber's end of the feed.
#[derive(Debug)]
pub struct Subscriber {
    rx: broadcast::Receiver<Stamped>,
}

impl Subscriber {
    /// The next message, or a [`LiveMessage::Lagged`] saying how many were skipped
    /// because this subscriber was too slow; `None` once the feed is closed.
    pub async fn next(&mut self) -> Option<LiveMessage> {
        self.next_stamped().await.map(|s| s.message)
    }

    /// As [`Subscriber::next`], with the message's log time (a `Lagged` has none).
    pub async fn next_stamped(&mut self) -> Option<Stamped> {
        match self.rx.recv().await {
            Ok(m) => Some(m),
            Err(broadcast::error::RecvError::Lagged(n)) => Some(Stamped {
                log_time_ns: None,
                message: LiveMessage::Lagged { missed: n },
            }),
            Err(broadcast::error::RecvError::Closed) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hopbench_recording::LinkRecord;

    fn link(t: u64) -> LiveMessage {
        LiveMessage::Link(LinkRecord {
            time_us: t,
            ..LinkRecord::default()
        })
    }

    #[tokio::test]
    async fn a_stuck_subscriber_loses_the_oldest_and_is_told_how_many() {
        let feed = LiveFeed::new(8);
        let mut slow = feed.subscribe();
        // Publishing far more than the ring holds never waits for the subscriber.
        for t in 0..1000 {
            feed.publish(link(t));
        }
        // Counted at once, though the subscriber has read nothing yet.
        assert_eq!(feed.status().dropped, 992);
        assert_eq!(slow.next().await, Some(LiveMessage::Lagged { missed: 992 }));
        // Then the newest eight, in order.
        for t in 992..1000 {
            assert_eq!(slow.next().await, Some(link(t)));
        }
        assert_eq!(feed.status().dropped, 992);
        assert_eq!(feed.status().subscribers, 1);
    }

    #[tokio::test]
    async fn a_fast_subscriber_sees_everything_despite_a_slow_one() {
        let feed = LiveFeed::new(4);
        let _stuck = feed.subscribe();
        let mut fast = feed.subscribe();
        for t in 0..100 {
            feed.publish(link(t));
            assert_eq!(fast.next().await, Some(link(t)));
        }
        // Only the stuck one lost messages: all but the last four.
        assert_eq!(feed.status().dropped, 96);
    }

    #[tokio::test]
    async fn the_feed_ends_when_the_publisher_goes() {
        let feed = LiveFeed::new(4);
        let mut s = feed.subscribe();
        feed.publish(link(1));
        drop(feed);
        assert_eq!(s.next().await, Some(link(1)));
        assert_eq!(s.next().await, None);
    }
}
