//! Quadrature decoding of the encoder's A/B channels, one pin change at a time.
//!
//! The board calls [`QuadDecoder::update`] from its pin-change interrupt with the
//! pins' state. A change of both channels at once cannot come from one edge: edges
//! were lost (the interrupt came too late or two merged), the count is left alone and
//! the transition is counted in [`QuadDecoder::illegal`].

/// Count change for (previous AB << 2 | new AB), AB = A << 1 | B; 0 for no change or
/// an illegal (two-channel) change. Forward is 00 -> 01 -> 11 -> 10 (B changes first).
const STEP: [i8; 16] = [0, 1, -1, 0, -1, 0, 0, 1, 1, 0, 0, -1, 0, -1, 1, 0];

/// Packs the two channel levels as the decoder expects them (A << 1 | B).
pub const fn ab(a: bool, b: bool) -> u8 {
    ((a as u8) << 1) | (b as u8)
}

/// The decoder state: the last AB state seen, the count and the illegal changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QuadDecoder {
    prev: u8,
    count: i32,
    illegal: u32,
}

impl QuadDecoder {
    /// A decoder starting from the pins' present state `ab` (so the first edge is not
    /// taken against an assumed 00), with the count at 0.
    pub const fn new(ab: u8) -> Self {
        Self {
            prev: ab & 3,
            count: 0,
            illegal: 0,
        }
    }

    /// Takes the pins' new state; returns the count change (-1, 0 or +1).
    pub fn update(&mut self, ab: u8) -> i8 {
        let ab = ab & 3;
        let changed = self.prev ^ ab;
        let step = STEP[usize::from((self.prev << 2) | ab)];
        if changed == 3 {
            self.illegal = self.illegal.wrapping_add(1);
        }
        self.prev = ab;
        self.count = self.count.wrapping_add(i32::from(step));
        step
    }

    /// Cumulative count (wrapping, positive = forward).
    pub fn count(&self) -> i32 {
        self.count
    }

    /// Changes of both channels at once seen so far (each means lost edges).
    pub fn illegal(&self) -> u32 {
        self.illegal
    }

    /// The last AB state seen.
    pub fn state(&self) -> u8 {
        self.prev
    }
}
