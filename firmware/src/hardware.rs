//! The hardware seen by the controller: small traits that the board binary and the
//! mock device implement, so that the logic never touches a HAL.

/// Motor driver (BTS7960 on the board, simulated bridge in the mock).
pub trait MotorDriver {
    /// Apply a signed voltage (positive = forward); the driver turns it into PWM.
    /// Zero volts with the bridge enabled shorts the winding (dynamic braking).
    fn set_voltage(&mut self, volts: f32);
    /// Enable (true) or disable (false, outputs high-impedance / off) the bridge.
    fn set_enabled(&mut self, enabled: bool);
}

/// Quadrature encoder: cumulative signed count since boot, wrapping `i32`.
pub trait Encoder {
    /// The current count (x4 quadrature edges, positive = forward).
    fn count(&mut self) -> i32;
}

/// Current sensor: motor current in amps (offset already removed).
pub trait CurrentSensor {
    /// The latest motor current, A (positive = forward torque).
    fn current_a(&mut self) -> f32;
}

/// Transmit side of the link. Takes whole wire frames only.
pub trait Transmit {
    /// Bytes that can be written now without blocking.
    fn free(&self) -> usize;
    /// Queue one whole frame; returns false (and writes nothing) if it does not fit.
    fn send(&mut self, frame: &[u8]) -> bool;
}
