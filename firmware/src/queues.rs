//! The byte queues between the board's USB interrupt and its control tick.
//!
//! The USB interrupt pushes the host's bytes into one single-producer single-consumer
//! queue and takes the device's frames from another; the tick owns the [`crate::Firmware`]
//! and the other two ends. Neither side ever waits for the other or masks interrupts:
//! [`ByteQueue`] needs only atomic loads and stores, which thumbv6m has, and moves a
//! whole frame with at most two copies and one store of its count. (heapless's SPSC
//! queue moves one byte at a time, with a division by its length and two barriers a
//! byte: a telemetry batch's frame took 9554 instructions to queue on the M0, three
//! times the tick's worst case. ringbuf's slice copies need compare-and-swap, which
//! thumbv6m lacks; bbqueue masks interrupts there.)

use core::cell::UnsafeCell;
use core::sync::atomic::{AtomicUsize, Ordering};

use crate::hardware::Transmit;

/// Bytes handed to [`crate::Firmware::receive`] at a time by [`crate::Firmware::receive_from`]
/// when the link's work is not spread.
pub const RECEIVE_CHUNK: usize = 64;

/// Most received bytes the board's tick hands to the firmware
/// ([`crate::Firmware::receive_from`]'s `max` there): bounds the tick's length; the rest
/// waits in the queue.
pub const RECEIVE_PER_TICK: usize = 256;

/// A single-producer single-consumer queue of bytes, `N` of them (a power of two),
/// lock-free: the producer publishes what it wrote by storing its count after the
/// bytes (release), the consumer frees what it read the same way, and each reads the
/// other's count with acquire. [`ByteQueue::split`] hands out the two ends; with the
/// queue itself (`&mut`) both are one's own.
///
/// As a [`Transmit`], a frame goes in after 0 to 3 `0x00` bytes, so that it lands in
/// the buffer at the same place in a word as it is in its source: the copy then moves
/// words (a telemetry batch's 234 bytes cost the M0 about 1300 instructions to copy
/// byte by byte, misaligned). The protocol's decoder skips repeated delimiters
/// silently, as senders may use `0x00` as a filler.
#[repr(C, align(4))]
pub struct ByteQueue<const N: usize> {
    buf: UnsafeCell<[u8; N]>,
    /// Bytes ever pushed (wrapping); written by the producer only.
    tail: AtomicUsize,
    /// Bytes ever popped (wrapping); written by the consumer only.
    head: AtomicUsize,
}

// SAFETY: the producer writes only bytes the consumer has freed and not yet been told
// of (`tail..head + N`), the consumer reads only bytes the producer has published
// (`head..tail`); each count is stored after its side's copies (release) and loaded
// before the other side's (acquire), and only one end of each kind exists
// (`split` borrows the queue mutably for as long as the ends live).
unsafe impl<const N: usize> Sync for ByteQueue<N> {}

impl<const N: usize> Default for ByteQueue<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> ByteQueue<N> {
    const MASK: usize = {
        assert!(
            N.is_power_of_two(),
            "a ByteQueue's length is a power of two"
        );
        N - 1
    };

    /// Empty.
    pub const fn new() -> Self {
        Self {
            buf: UnsafeCell::new([0; N]),
            tail: AtomicUsize::new(0),
            head: AtomicUsize::new(0),
        }
    }

    /// The producer and consumer ends, for two contexts (the tick and the USB interrupt).
    pub fn split(&mut self) -> (Producer<'_, N>, Consumer<'_, N>) {
        (Producer(self), Consumer(self))
    }

    /// Bytes waiting.
    pub fn len(&self) -> usize {
        let tail = self.tail.load(Ordering::Acquire);
        tail.wrapping_sub(self.head.load(Ordering::Acquire))
    }

    /// Whether no byte waits.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes that can be pushed now.
    pub fn room(&self) -> usize {
        N - self.len()
    }

    /// Appends all of `bytes`, or nothing if they do not fit; true if they went in.
    pub fn push(&mut self, bytes: &[u8]) -> bool {
        // SAFETY: `&mut self`: no other end exists.
        unsafe { self.push_shared(bytes, false) }
    }

    /// Takes up to `out.len()` bytes, oldest first; returns how many.
    pub fn pop_into(&mut self, out: &mut [u8]) -> usize {
        // SAFETY: `&mut self`: no other end exists.
        unsafe { self.pop_shared(out) }
    }

    /// [`ByteQueue::push`] through a shared reference; with `aligned`, after the
    /// `0x00` bytes that put `bytes` at their source's place in a word (the
    /// [`Transmit`] frames), all or nothing.
    ///
    /// # Safety
    /// No other context pushes at the same time (the single producer).
    unsafe fn push_shared(&self, bytes: &[u8], aligned: bool) -> bool {
        let mut tail = self.tail.load(Ordering::Relaxed);
        let head = self.head.load(Ordering::Acquire);
        let n = bytes.len();
        let buf = self.buf.get().cast::<u8>();
        let fill = if aligned {
            (bytes.as_ptr() as usize).wrapping_sub(buf as usize + (tail & Self::MASK)) & 3
        } else {
            0
        };
        if n + fill > N - tail.wrapping_sub(head) {
            return false;
        }
        for _ in 0..fill {
            // SAFETY: in the buffer (masked), in room the consumer has freed.
            unsafe { buf.add(tail & Self::MASK).write(0) };
            tail = tail.wrapping_add(1);
        }
        let at = tail & Self::MASK;
        let first = n.min(N - at);
        // SAFETY: `at + first <= N` and `n - first <= at`: both copies stay in the
        // buffer, in bytes the consumer has freed (`n` fits the room) and reads only
        // once the count below is stored; `bytes` is not in the buffer (only the
        // producer writes it, and it holds `&self` alone).
        unsafe {
            core::ptr::copy_nonoverlapping(bytes.as_ptr(), buf.add(at), first);
            if n > first {
                core::ptr::copy_nonoverlapping(bytes.as_ptr().add(first), buf, n - first);
            }
        }
        self.tail.store(tail.wrapping_add(n), Ordering::Release);
        true
    }

    /// [`ByteQueue::pop_into`] through a shared reference.
    ///
    /// # Safety
    /// No other context pops at the same time (the single consumer).
    unsafe fn pop_shared(&self, out: &mut [u8]) -> usize {
        let head = self.head.load(Ordering::Relaxed);
        let tail = self.tail.load(Ordering::Acquire);
        let n = out.len().min(tail.wrapping_sub(head));
        if n == 0 {
            return 0;
        }
        let at = head & Self::MASK;
        let first = n.min(N - at);
        let buf = self.buf.get().cast::<u8>().cast_const();
        // SAFETY: both copies stay in the buffer (as in `push_shared`), in bytes the
        // producer published (the count loaded above) and does not write again until
        // the count below frees them; `out` is not in the buffer.
        unsafe {
            core::ptr::copy_nonoverlapping(buf.add(at), out.as_mut_ptr(), first);
            if n > first {
                core::ptr::copy_nonoverlapping(buf, out.as_mut_ptr().add(first), n - first);
            }
        }
        self.head.store(head.wrapping_add(n), Ordering::Release);
        n
    }
}

/// The producer end of a [`ByteQueue`]: the tick's transmitter (a frame goes in whole
/// or not at all, so the consumer only ever sees whole frames after each other), or
/// the USB interrupt's end of the receive queue.
pub struct Producer<'q, const N: usize>(&'q ByteQueue<N>);

impl<const N: usize> Producer<'_, N> {
    /// Appends all of `bytes`, or nothing if they do not fit; true if they went in.
    pub fn push(&mut self, bytes: &[u8]) -> bool {
        // SAFETY: this is the queue's only producer (`ByteQueue::split`).
        unsafe { self.0.push_shared(bytes, false) }
    }

    /// Bytes that can be pushed now (at least; the consumer may free more).
    pub fn room(&self) -> usize {
        self.0.room()
    }

    /// Bytes waiting (at most; the consumer may take some).
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether no byte waits.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// The consumer end of a [`ByteQueue`].
pub struct Consumer<'q, const N: usize>(&'q ByteQueue<N>);

impl<const N: usize> Consumer<'_, N> {
    /// Takes up to `out.len()` bytes, oldest first; returns how many.
    pub fn pop_into(&mut self, out: &mut [u8]) -> usize {
        // SAFETY: this is the queue's only consumer (`ByteQueue::split`).
        unsafe { self.0.pop_shared(out) }
    }

    /// Bytes waiting (at least; the producer may add some).
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether no byte waits.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// The most `0x00` bytes a [`Transmit`] frame goes in after (see [`ByteQueue`]).
const FILL_MAX: usize = 3;

impl<const N: usize> Transmit for Producer<'_, N> {
    fn free(&self) -> usize {
        self.room().saturating_sub(FILL_MAX)
    }

    fn send(&mut self, frame: &[u8]) -> bool {
        // SAFETY: this is the queue's only producer (`ByteQueue::split`).
        unsafe { self.0.push_shared(frame, true) }
    }
}

impl<const N: usize> Transmit for ByteQueue<N> {
    fn free(&self) -> usize {
        self.room().saturating_sub(FILL_MAX)
    }

    fn send(&mut self, frame: &[u8]) -> bool {
        // SAFETY: `&mut self`: no other end exists.
        unsafe { self.push_shared(frame, true) }
    }
}

/// Where [`crate::Firmware::receive_from`] takes the host's bytes from: a [`ByteQueue`]'s consumer
/// end, or the queue itself.
pub trait ByteSource {
    /// Takes up to `out.len()` bytes, oldest first; returns how many.
    fn pop_into(&mut self, out: &mut [u8]) -> usize;
    /// Whether no byte waits.
    fn is_empty(&self) -> bool;
}

impl<const N: usize> ByteSource for Consumer<'_, N> {
    fn pop_into(&mut self, out: &mut [u8]) -> usize {
        Consumer::pop_into(self, out)
    }
    fn is_empty(&self) -> bool {
        Consumer::is_empty(self)
    }
}

impl<const N: usize> ByteSource for ByteQueue<N> {
    fn pop_into(&mut self, out: &mut [u8]) -> usize {
        ByteQueue::pop_into(self, out)
    }
    fn is_empty(&self) -> bool {
        ByteQueue::is_empty(self)
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use proptest::prelude::*;
    use std::collections::VecDeque;
    use std::vec::Vec;

    /// A frame sent lands at its source's place in a word, after at most three
    /// zeros, whatever the queue's position and the source's offset, across the
    /// buffer's end too.
    #[test]
    fn a_sent_frame_lands_at_its_sources_place_in_a_word() {
        let src: Vec<u8> = (1..=40).collect();
        for start in 0..40usize {
            for off in 0..4 {
                let mut q: ByteQueue<32> = ByteQueue::new();
                q.tail = AtomicUsize::new(start);
                q.head = AtomicUsize::new(start);
                let frame = &src[off..off + 20];
                assert!(q.send(frame));
                let tail = q.tail.load(Ordering::Relaxed);
                let fill = tail.wrapping_sub(start) - frame.len();
                assert!(fill <= FILL_MAX);
                let at = tail.wrapping_sub(frame.len()) & 31;
                let buf = q.buf.get().cast::<u8>() as usize;
                assert_eq!(
                    (buf + at) % 4,
                    frame.as_ptr() as usize % 4,
                    "start {start}, offset {off}"
                );
                let mut out = [0u8; 32];
                let n = q.pop_into(&mut out);
                assert!(out[..fill].iter().all(|&b| b == 0));
                assert_eq!(&out[fill..n], frame);
            }
        }
    }

    proptest! {
        /// Any sequence of pushes and pops, across the buffer's end and, from counters
        /// started near it, the counters' wrap, gives what a double-ended queue gives:
        /// whole pushes or none, pops oldest first, the room and the length exact.
        #[test]
        fn a_byte_queue_is_a_fifo_of_whole_pushes(
            start in prop_oneof![Just(0usize), (usize::MAX - 64)..=usize::MAX],
            ops in prop::collection::vec((any::<bool>(), 0usize..40), 1..200),
        ) {
            let mut q: ByteQueue<32> = ByteQueue::new();
            // As on a board that ran long enough for its counters to wrap.
            q.tail = AtomicUsize::new(start);
            q.head = AtomicUsize::new(start);
            let mut model = VecDeque::new();
            let mut next = 0u8;
            for (push, n) in ops {
                if push {
                    let bytes: Vec<u8> = (0..n).map(|k| next.wrapping_add(k as u8)).collect();
                    let fits = n <= 32 - model.len();
                    prop_assert_eq!(q.push(&bytes), fits);
                    if fits {
                        model.extend(bytes);
                        next = next.wrapping_add(n as u8);
                    }
                } else {
                    let mut out = std::vec![0u8; n];
                    let want: Vec<u8> = (0..n.min(model.len()))
                        .filter_map(|_| model.pop_front())
                        .collect();
                    prop_assert_eq!(q.pop_into(&mut out), want.len());
                    prop_assert_eq!(&out[..want.len()], &want[..]);
                }
                prop_assert_eq!(q.len(), model.len());
                prop_assert_eq!(q.room(), 32 - model.len());
            }
        }
    }
}
