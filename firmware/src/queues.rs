//! The byte queues between the board's USB interrupt and its control tick.
//!
//! The USB interrupt pushes the host's bytes into one single-producer single-consumer
//! queue and takes the device's frames from another; the tick owns the [`Firmware`]
//! and the other two ends. Neither side ever waits for the other or masks interrupts:
//! heapless's SPSC queues need only atomic loads and stores, which thumbv6m has.

use heapless::spsc::{Consumer, Producer};

use crate::hardware::Transmit;
use crate::Firmware;

/// Bytes handed to [`Firmware::receive`] at a time by [`receive_queued`].
pub const RECEIVE_CHUNK: usize = 64;

/// [`Transmit`] over the producer end of a byte queue: a frame goes in whole or not
/// at all (the consumer may only ever see whole frames after each other).
pub struct QueueTx<'q, 'p, const N: usize>(pub &'q mut Producer<'p, u8, N>);

impl<const N: usize> Transmit for QueueTx<'_, '_, N> {
    fn free(&self) -> usize {
        self.0.capacity() - self.0.len()
    }

    fn send(&mut self, frame: &[u8]) -> bool {
        if frame.len() > self.free() {
            return false;
        }
        // Cannot fail: the room was checked and only this end adds bytes.
        for &b in frame {
            let _ = self.0.enqueue(b);
        }
        true
    }
}

/// Hands at most `max` bytes waiting in `rx` to `fw.receive` (in chunks of
/// [`RECEIVE_CHUNK`]), and never more than it can keep ([`Firmware::receive_room`]),
/// answering through `tx`; returns the bytes handed. The bound keeps one tick's work
/// bounded: the rest waits in the queue for the next tick.
pub fn receive_queued<const N: usize>(
    fw: &mut Firmware,
    rx: &mut Consumer<'_, u8, N>,
    max: usize,
    tx: &mut impl Transmit,
) -> usize {
    let max = max.min(fw.receive_room());
    let mut handed = 0;
    let mut buf = [0u8; RECEIVE_CHUNK];
    while handed < max {
        let want = (max - handed).min(RECEIVE_CHUNK);
        let mut n = 0;
        while n < want {
            match rx.dequeue() {
                Some(b) => {
                    buf[n] = b;
                    n += 1;
                }
                None => break,
            }
        }
        if n == 0 {
            break;
        }
        fw.receive(&buf[..n], tx);
        handed += n;
    }
    handed
}
