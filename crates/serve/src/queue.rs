//! The bounded queue between the HTTP handlers and the inference worker, and how it forms batches.
//!
//! A handler [`Queue::submit`]s a [`Job`] (one decoded image) and awaits its answer; when `capacity`
//! jobs already wait it is refused at once (the handler answers 503). The worker takes
//! [`Queue::next_batch`]: the oldest job, then every waiting job of the same [`BatchKey`] (network
//! input size and test-time mirrors) up to `max_batch`, waiting for more until `batch_wait` after
//! the oldest job arrived. A job that waited while the worker was busy therefore waits no longer, and
//! under load batches fill from the backlog. Jobs of one key share a network input size, so a batch
//! holds no padding and each image's predictions are those it would get alone (up to the float
//! rounding of a larger matrix product).

use std::collections::VecDeque;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use detr_pose_dataset::image::RgbImage;
use detr_pose_model::infer::flip_tta::TestTimeAugmentation;
use detr_pose_model::infer::postprocess::RawPredictions;
use tokio::sync::oneshot;

use crate::error::ApiError;

/// What jobs must share to run in one batch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BatchKey {
    /// `[height, width]` the network sees the image at.
    pub network_size: [usize; 2],
    /// The test-time mirrors asked for.
    pub tta: TestTimeAugmentation,
}

/// The worker's answer to one job.
#[derive(Clone, Debug)]
pub struct Inference {
    /// The network's merged raw predictions for the image.
    pub raw: RawPredictions,
    /// Images in the batch it ran in.
    pub batch_size: usize,
    /// Seconds from joining the queue to the start of its batch.
    pub queue_seconds: f64,
    /// Seconds the batch took in the network.
    pub inference_seconds: f64,
}

/// One image waiting for the network.
#[derive(Debug)]
pub struct Job {
    /// The decoded image.
    pub image: RgbImage,
    /// Which batches it may join.
    pub key: BatchKey,
    /// When it joined the queue.
    pub enqueued: Instant,
    /// When its caller stops waiting.
    pub deadline: Instant,
    /// Where its answer goes.
    pub reply: oneshot::Sender<Result<Inference, ApiError>>,
}

impl Job {
    /// Whether anybody still waits for it: its caller is there and its deadline is ahead.
    pub fn is_wanted(&self, now: Instant) -> bool {
        !self.reply.is_closed() && now < self.deadline
    }
}

/// Why a job was not queued.
#[derive(Debug)]
pub enum Refused {
    /// `capacity` jobs already wait.
    Full(Job),
    /// The service is shutting down.
    Closed(Job),
}

struct State {
    jobs: VecDeque<Job>,
    closed: bool,
}

struct Shared {
    state: Mutex<State>,
    changed: Condvar,
    capacity: usize,
}

/// The queue; cloning gives another handle to the same one.
#[derive(Clone)]
pub struct Queue {
    shared: Arc<Shared>,
}

impl Queue {
    /// An empty queue holding at most `capacity` waiting jobs.
    pub fn new(capacity: usize) -> Self {
        Self {
            shared: Arc::new(Shared {
                state: Mutex::new(State {
                    jobs: VecDeque::new(),
                    closed: false,
                }),
                changed: Condvar::new(),
                capacity,
            }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A handler that panicked while holding the lock left the queue consistent (every change
        // is one push or remove), so a poisoned lock is used as is.
        self.shared
            .state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Queues `job`, returning how many now wait; refuses it when the queue is full or closed.
    pub fn submit(&self, job: Job) -> Result<usize, Refused> {
        let mut state = self.lock();
        if state.closed {
            return Err(Refused::Closed(job));
        }
        if state.jobs.len() >= self.shared.capacity {
            return Err(Refused::Full(job));
        }
        state.jobs.push_back(job);
        let depth = state.jobs.len();
        drop(state);
        self.shared.changed.notify_all();
        Ok(depth)
    }

    /// Jobs waiting now.
    pub fn depth(&self) -> usize {
        self.lock().jobs.len()
    }

    /// Refuses new jobs from now on; the worker still gets those already waiting.
    pub fn close(&self) {
        self.lock().closed = true;
        self.shared.changed.notify_all();
    }

    /// The next batch (module doc), blocking until there is a job; `None` once the queue is
    /// closed and empty.
    pub fn next_batch(&self, max_batch: usize, batch_wait: Duration) -> Option<Vec<Job>> {
        let mut state = self.lock();
        let first = loop {
            if let Some(job) = state.jobs.pop_front() {
                break job;
            }
            if state.closed {
                return None;
            }
            state = self
                .shared
                .changed
                .wait(state)
                .unwrap_or_else(|poisoned| poisoned.into_inner());
        };
        let key = first.key;
        let gather_until = first.enqueued + batch_wait;
        let mut batch = vec![first];
        loop {
            let mut index = 0;
            while index < state.jobs.len() && batch.len() < max_batch {
                if state.jobs[index].key == key {
                    batch.extend(state.jobs.remove(index));
                } else {
                    index += 1;
                }
            }
            let now = Instant::now();
            if batch.len() >= max_batch || state.closed || now >= gather_until {
                return Some(batch);
            }
            state = self
                .shared
                .changed
                .wait_timeout(state, gather_until - now)
                .unwrap_or_else(|poisoned| poisoned.into_inner())
                .0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(
        size: usize,
        tta: TestTimeAugmentation,
    ) -> (Job, oneshot::Receiver<Result<Inference, ApiError>>) {
        let (reply, receiver) = oneshot::channel();
        let now = Instant::now();
        let job = Job {
            image: RgbImage::new(1, 1),
            key: BatchKey {
                network_size: [size, size],
                tta,
            },
            enqueued: now,
            deadline: now + Duration::from_secs(60),
            reply,
        };
        (job, receiver)
    }

    #[test]
    fn refuses_beyond_capacity_and_after_close() {
        let queue = Queue::new(2);
        let mut receivers = Vec::new();
        for expected in 1..=2 {
            let (j, r) = job(8, TestTimeAugmentation::None);
            receivers.push(r);
            assert_eq!(queue.submit(j).unwrap(), expected);
        }
        assert!(matches!(
            queue.submit(job(8, TestTimeAugmentation::None).0),
            Err(Refused::Full(_))
        ));
        queue.close();
        assert!(matches!(
            queue.submit(job(8, TestTimeAugmentation::None).0),
            Err(Refused::Closed(_))
        ));
        // Closed, the waiting jobs still come out, then the end.
        assert_eq!(queue.next_batch(4, Duration::ZERO).unwrap().len(), 2);
        assert!(queue.next_batch(4, Duration::ZERO).is_none());
    }

    #[test]
    fn batches_only_jobs_of_one_key_in_arrival_order() {
        let queue = Queue::new(16);
        let mut receivers = Vec::new();
        for (size, tta) in [
            (8, TestTimeAugmentation::None),
            (9, TestTimeAugmentation::None),
            (8, TestTimeAugmentation::Flip),
            (8, TestTimeAugmentation::None),
            (8, TestTimeAugmentation::None),
            (8, TestTimeAugmentation::None),
        ] {
            let (j, r) = job(size, tta);
            receivers.push(r);
            queue.submit(j).unwrap();
        }
        let sizes = |batch: &[Job]| {
            batch
                .iter()
                .map(|j| (j.key.network_size[0], j.key.tta))
                .collect::<Vec<_>>()
        };
        let first = queue.next_batch(3, Duration::ZERO).unwrap();
        assert_eq!(sizes(&first), vec![(8, TestTimeAugmentation::None); 3]);
        // The oldest waiting job leads the next batch, whatever its key.
        let second = queue.next_batch(3, Duration::ZERO).unwrap();
        assert_eq!(sizes(&second), vec![(9, TestTimeAugmentation::None)]);
        let third = queue.next_batch(3, Duration::ZERO).unwrap();
        assert_eq!(sizes(&third), vec![(8, TestTimeAugmentation::Flip)]);
        let fourth = queue.next_batch(3, Duration::ZERO).unwrap();
        assert_eq!(sizes(&fourth), vec![(8, TestTimeAugmentation::None)]);
        assert_eq!(queue.depth(), 0);
    }

    #[test]
    fn waits_for_company_until_the_batch_wait_ends() {
        let queue = Queue::new(16);
        let (j, _r) = job(8, TestTimeAugmentation::None);
        queue.submit(j).unwrap();
        let producer = queue.clone();
        let late = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            let (j, r) = job(8, TestTimeAugmentation::None);
            producer.submit(j).unwrap();
            r
        });
        // A generous wait: the second job joins the first one's batch, which leaves full.
        let batch = queue.next_batch(2, Duration::from_secs(30)).unwrap();
        let _r2 = late.join().unwrap();
        assert_eq!(batch.len(), 2, "the late job joined");
        // No wait: a lone job leaves at once.
        let (j, _r3) = job(8, TestTimeAugmentation::None);
        queue.submit(j).unwrap();
        let start = Instant::now();
        assert_eq!(queue.next_batch(4, Duration::ZERO).unwrap().len(), 1);
        assert!(start.elapsed() < Duration::from_secs(1));
    }

    #[test]
    fn a_job_nobody_waits_for_is_not_wanted() {
        let (j, receiver) = job(8, TestTimeAugmentation::None);
        assert!(j.is_wanted(Instant::now()));
        assert!(!j.is_wanted(j.deadline));
        drop(receiver);
        assert!(!j.is_wanted(Instant::now()));
    }
}
