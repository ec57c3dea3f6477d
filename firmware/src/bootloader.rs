//! The "1200-baud touch" that sends an Arduino SAMD board to its SAM-BA bootloader.
//!
//! A host that opens the board's CDC port at 1200 baud and closes it (line coding
//! 1200 baud, then DTR dropped) asks for the bootloader. The board then puts the
//! bridge in its safe state, writes [`DOUBLE_TAP_MAGIC`] at [`DOUBLE_TAP_ADDRESS`]
//! (the word the Arduino SAMD bootloader checks at start, as after a double tap of
//! RESET) and resets.

/// Line-coding rate that asks for the bootloader, baud.
pub const TOUCH_BAUD: u32 = 1200;
/// RAM word the bootloader checks after a reset: the last word of the SAMD21G18's
/// 32 KiB RAM. The board's linker script keeps its stack below it.
pub const DOUBLE_TAP_ADDRESS: u32 = 0x2000_7ffc;
/// Value that makes the bootloader stay in SAM-BA instead of starting the application.
pub const DOUBLE_TAP_MAGIC: u32 = 0x0773_8135;

/// Whether the CDC port's state asks for the bootloader: line coding at
/// [`TOUCH_BAUD`] with DTR low (the host closed the port it opened at 1200 baud).
pub fn touch_requested(data_rate: u32, dtr: bool) -> bool {
    data_rate == TOUCH_BAUD && !dtr
}
