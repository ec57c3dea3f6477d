//! hopbench flywheel controller on the Arduino MKR1000 (SAMD21G18A).
//!
//! Thin board layer: it implements the `hopbench-firmware` hardware traits and wires
//! them to the chip; every decision is made by the library.
//! - First thing at boot, and from the panic, HardFault and unexpected-interrupt
//!   handlers: the library's safe state through raw port and timer registers
//!   (R_EN/L_EN low, RPWM/LPWM off the timer and low, TCC0 stopped), then a reset.
//! - TC4 overflow at 2 kHz runs the tick: bytes the USB interrupt queued go to
//!   `Firmware::receive()`, then `Firmware::tick()`, then `Firmware::end_tick()`
//!   measures it against TC4's count (overruns, longest tick, in Status). D7 (PA21)
//!   is high while the tick runs, for a scope.
//! - TCC0 PWM at 20 kHz (2400 steps) on D2 (PA10, WO[2] -> RPWM) and D3 (PA11, WO[3]
//!   -> LPWM), duty written to the buffered CCB registers (applied at the period's
//!   end); D4 (PB10) = R_EN, D5 (PB11) = L_EN of the BTS7960.
//! - Quadrature encoder A on D0 (PA22, EXTINT6), B on D1 (PA23, EXTINT7), both edges,
//!   decoded by the library's `QuadDecoder` in the EIC interrupt, the highest priority.
//! - ACS712 on A1 (PB02, AIN10) through a 2/3 divider: the ADC (factory calibration
//!   loaded, 4 samples averaged in hardware) is started by TCC0's overflow event, at
//!   the same PWM phase every period; the tick reads the latest result.
//! - Native USB CDC (usb-device + usbd-serial) in the USB interrupt, the lowest
//!   priority; bytes cross to and from the tick through lock-free SPSC queues, and
//!   the tick pends the USB interrupt when it queued bytes. A 1200-baud touch sends
//!   the board to the SAM-BA bootloader.
//! - The SAMD21 WDT (about 30 ms) is fed from the main loop, only when the tick
//!   counter advanced (the library's `FeedRule`).
//!
//! No interrupt handler takes a global critical section: each piece of state belongs
//! to one handler, or is a single word read and written whole (thumbv6m has no CAS
//! atomics, but 32-bit loads and stores are atomic). Only the HAL's USB bus masks
//! interrupts, for the few microseconds of one endpoint access.
#![no_std]
#![no_main]

use core::mem::MaybeUninit;
use core::panic::PanicInfo;
use core::ptr::addr_of_mut;
use core::sync::atomic::{AtomicBool, AtomicI32, AtomicU32, Ordering};

use atsamd_hal as hal;
use cortex_m::peripheral::{NVIC, SCB};
use cortex_m_rt::{entry, exception, ExceptionFrame};
use hal::clock::{ClockGenId, ClockSource, GenericClockController};
use hal::gpio::{AlternateB, AlternateF, Pins, PullUpInterrupt, PushPullOutput};
use hal::pac::{self, interrupt, CorePeripherals, Peripherals};
use hal::prelude::*;
use hal::pwm::{Channel, Pwm0};
use hal::timer::TimerCounter4;
use hal::timer_traits::InterruptDrivenTimer;
use hal::usb::UsbBus;
use hal::watchdog::WatchdogTimeout;
use hopbench_firmware::bootloader::{touch_requested, DOUBLE_TAP_ADDRESS, DOUBLE_TAP_MAGIC};
use hopbench_firmware::hw_watchdog::FeedRule;
use hopbench_firmware::pwm::bridge_duty;
use hopbench_firmware::quadrature::{ab, QuadDecoder};
use hopbench_firmware::queues::{ByteQueue, Consumer, Producer, RECEIVE_PER_TICK};
use hopbench_firmware::{
    enter_safe_state, CurrentSensor, DeviceParams, Encoder, Firmware, MotorDriver,
    SafeStateOutputs, TickClock,
};
use usb_device::bus::UsbBusAllocator;
use usb_device::prelude::*;
use usbd_serial::{SerialPort, USB_CLASS_CDC};

/// Transmit queue between the tick and the USB interrupt, bytes (a power of two).
const TX_QUEUE: usize = 2048;
/// Receive queue between the USB interrupt and the tick, bytes (a power of two).
const RX_QUEUE: usize = 512;
/// One USB full-speed bulk packet, bytes.
const USB_PACKET: usize = 64;
/// Amperes per ADC count: 3.3 V / 4096 at the pin, times 1.5 for the 2/3 divider,
/// over the ACS712-05B's 185 mV/A: 6.53 mA (the mock's `current_lsb_a` is the same).
const AMPS_PER_COUNT: f32 = 3.3 / 4096.0 * 1.5 / 0.185;
/// Gain correction of the current reading, from a calibration against a known
/// current (README, bring-up step 4); 1.0 until measured on the bench.
const CURRENT_GAIN_CAL: f32 = 1.0;
/// Averaged ADC results for the zero-current offset at start.
const OFFSET_SAMPLES: u32 = 256;
/// Polls of RESRDY per offset sample before giving up (a result is due every 50 µs;
/// this is about 2 ms at 48 MHz).
const ADC_WAIT_POLLS: u32 = 20_000;
/// EVSYS generator: TCC0 overflow (SAMD21 datasheet, EVSYS CHANNEL.EVGEN table).
const EVGEN_TCC0_OVF: u8 = 0x22;
/// EVSYS user: ADC start conversion (SAMD21 datasheet, EVSYS USER.USER table).
const EVUSER_ADC_START: u8 = 0x17;
/// Ticks between the 1200-baud touch and the reset, so the USB request completes
/// (50 ms).
const BOOTLOADER_DELAY_TICKS: u32 = 100;

// Pins, as PORT group and bit.
const PORT_A: usize = 0;
const PORT_B: usize = 1;
const R_EN: u32 = 10; // PB10
const L_EN: u32 = 11; // PB11
const RPWM: usize = 10; // PA10
const LPWM: usize = 11; // PA11
const ENC_A: u32 = 22; // PA22
const ENC_B: u32 = 23; // PA23
const SCOPE: u32 = 21; // PA21, D7

/// Control ticks run; written by the tick only, read by the main loop.
static TICKS: AtomicU32 = AtomicU32::new(0);
/// Encoder count; written by the EIC interrupt only.
static ENC_COUNT: AtomicI32 = AtomicI32::new(0);
/// Two-channel encoder changes (lost edges), written by the EIC interrupt only, for a
/// debug probe: unmangled, so it is `ENC_ILLEGAL` in the symbol table, and written
/// with volatile stores, which optimisation keeps although nothing here reads it.
#[no_mangle]
static mut ENC_ILLEGAL: u32 = 0;
/// Set by the USB interrupt on a 1200-baud touch; from then on the tick holds the
/// safe state and the main loop resets into the bootloader.
static BOOTLOADER: AtomicBool = AtomicBool::new(false);

/// The safe state at register level: usable from any handler, in any chip state.
struct RawBridge;

impl SafeStateOutputs for RawBridge {
    fn disable_bridge(&mut self) {
        // SAFETY: PORT is clocked from reset; these writes touch only PB10/PB11
        // (OUTCLR/DIRSET set or clear just the bits written).
        let port = unsafe { &*pac::Port::ptr() };
        let bits = (1 << R_EN) | (1 << L_EN);
        port.outclr(PORT_B).write(|w| unsafe { w.bits(bits) });
        port.dirset(PORT_B).write(|w| unsafe { w.bits(bits) });
        port.pincfg1_0(R_EN as usize).write(|w| w);
        port.pincfg1_0(L_EN as usize).write(|w| w);
    }

    fn pwm_pins_low(&mut self) {
        // SAFETY: as above, PA10/PA11 only; PINCFG written to 0 takes them off the
        // peripheral multiplexer, so they follow OUT (low).
        let port = unsafe { &*pac::Port::ptr() };
        let bits = (1 << RPWM) | (1 << LPWM);
        port.outclr(PORT_A).write(|w| unsafe { w.bits(bits) });
        port.dirset(PORT_A).write(|w| unsafe { w.bits(bits) });
        port.pincfg0_(RPWM).write(|w| w);
        port.pincfg0_(LPWM).write(|w| w);
    }

    fn stop_pwm_timer(&mut self) {
        // SAFETY: PM is always clocked; TCC0 is touched only when its bus clock is on
        // (at boot it is off and TCC0 is in its reset state, stopped).
        let pm = unsafe { &*pac::Pm::ptr() };
        if pm.apbcmask().read().tcc0_().bit_is_clear() {
            return;
        }
        let tcc = unsafe { &*pac::Tcc0::ptr() };
        tcc.ctrla().modify(|_, w| w.enable().clear_bit());
        // Bounded: the handlers calling this must reach their reset.
        for _ in 0..1000 {
            if tcc.syncbusy().read().enable().bit_is_clear() {
                break;
            }
        }
    }
}

/// Safe state, then a system reset: the end of every fatal path.
fn safe_state_and_reset() -> ! {
    cortex_m::interrupt::disable();
    enter_safe_state(&mut RawBridge);
    SCB::sys_reset()
}

#[panic_handler]
fn panic(_info: &PanicInfo) -> ! {
    safe_state_and_reset()
}

#[exception]
unsafe fn HardFault(_frame: &ExceptionFrame) -> ! {
    safe_state_and_reset()
}

#[exception]
unsafe fn DefaultHandler(_irqn: i16) {
    safe_state_and_reset()
}

/// Safe state, the SAM-BA double-tap word, reset: the board restarts in its
/// bootloader.
fn reset_into_bootloader() -> ! {
    cortex_m::interrupt::disable();
    enter_safe_state(&mut RawBridge);
    // SAFETY: memory.x keeps the last 8 bytes of RAM, this word included, out of the
    // stack and of every section; nothing runs after the write but the reset.
    unsafe { core::ptr::write_volatile(DOUBLE_TAP_ADDRESS as *mut u32, DOUBLE_TAP_MAGIC) };
    SCB::sys_reset()
}

/// BTS7960 on TCC0: positive voltage on RPWM (CC2), negative on LPWM (CC3).
struct Bridge {
    r_en: hal::gpio::Pin<hal::gpio::PB10, PushPullOutput>,
    l_en: hal::gpio::Pin<hal::gpio::PB11, PushPullOutput>,
    supply_v: f32,
    /// Counts of one PWM period (PER + 1): duty 0 to this value is 0 to 100 %.
    max_duty: u32,
}

impl MotorDriver for Bridge {
    fn set_voltage(&mut self, volts: f32) {
        // Rounded to the nearest step, as the mock's PWM does.
        let (r, l) = bridge_duty(volts, self.supply_v, self.max_duty);
        // SAFETY: only the tick writes TCC0's CCB registers. CCB is buffered: the
        // new duty takes effect at the end of the running period, never mid-period.
        let tcc = unsafe { &*pac::Tcc0::ptr() };
        tcc.ccb(2).write(|w| unsafe { w.ccb().bits(r) });
        tcc.ccb(3).write(|w| unsafe { w.ccb().bits(l) });
    }

    fn set_enabled(&mut self, enabled: bool) {
        if enabled {
            let _ = self.r_en.set_high();
            let _ = self.l_en.set_high();
        } else {
            let _ = self.r_en.set_low();
            let _ = self.l_en.set_low();
        }
    }
}

/// The count kept by the EIC interrupt.
struct QuadEncoder;

impl Encoder for QuadEncoder {
    fn count(&mut self) -> i32 {
        ENC_COUNT.load(Ordering::Relaxed)
    }
}

/// ACS712 on AIN10: the ADC result of the latest TCC0-triggered, averaged conversion.
struct Acs712 {
    offset_counts: f32,
}

/// Waits for the next ADC result; None if none arrives (the trigger is not running).
fn adc_next_result() -> Option<u16> {
    // SAFETY: the ADC is read only at start (here) and by the tick.
    let adc = unsafe { &*pac::Adc::ptr() };
    adc.intflag().write(|w| w.resrdy().set_bit());
    for _ in 0..ADC_WAIT_POLLS {
        if adc.intflag().read().resrdy().bit_is_set() {
            return Some(adc.result().read().result().bits());
        }
    }
    None
}

impl CurrentSensor for Acs712 {
    /// NaN when no conversion finished since the last tick (the PWM trigger stopped):
    /// the library's sensor check then latches a Sensor fault.
    fn current_a(&mut self) -> f32 {
        // SAFETY: only the tick reads the ADC once the tick runs.
        let adc = unsafe { &*pac::Adc::ptr() };
        if adc.intflag().read().resrdy().bit_is_clear() {
            return f32::NAN;
        }
        let counts = adc.result().read().result().bits();
        adc.intflag().write(|w| w.resrdy().set_bit());
        (f32::from(counts) - self.offset_counts) * AMPS_PER_COUNT * CURRENT_GAIN_CAL
    }
}

/// TC4 as the period timer: counts at 48 MHz from 0 at each overflow (MFRQ mode).
struct Tc4Clock {
    counts_per_us: u32,
}

impl TickClock for Tc4Clock {
    fn elapsed_us(&mut self) -> u32 {
        // SAFETY: read-only; READREQ.RCONT keeps COUNT synchronized for reading.
        let tc = unsafe { &*pac::Tc4::ptr() }.count16();
        u32::from(tc.count().read().count().bits()) / self.counts_per_us
    }
    fn overflowed(&mut self) -> bool {
        // SAFETY: read-only.
        let tc = unsafe { &*pac::Tc4::ptr() }.count16();
        tc.intflag().read().ovf().bit_is_set()
    }
}

/// What the tick owns.
struct TickState {
    fw: Firmware,
    bridge: Bridge,
    current: Acs712,
    clock: Tc4Clock,
    tx: Producer<'static, TX_QUEUE>,
    rx: Consumer<'static, RX_QUEUE>,
}

/// The USB device, its CDC class and the USB interrupt's ends of the queues.
struct UsbState {
    device: UsbDevice<'static, UsbBus>,
    serial: SerialPort<'static, UsbBus>,
    rx: Producer<'static, RX_QUEUE>,
    tx: Consumer<'static, TX_QUEUE>,
    /// Bytes taken from the transmit queue and not yet accepted by the CDC class.
    chunk: [u8; USB_PACKET],
    chunk_at: usize,
    chunk_len: usize,
}

// Each of these is set once in `main` before its interrupt is unmasked and from then
// on touched only by that interrupt. (Uninitialized rather than `Option`, so they sit
// in .bss instead of costing their size in flash as .data.)
static mut TICK: MaybeUninit<TickState> = MaybeUninit::uninit();
static mut USB_STATE: MaybeUninit<UsbState> = MaybeUninit::uninit();
static mut DECODER: QuadDecoder = QuadDecoder::new(0);
static mut USB_ALLOC: Option<UsbBusAllocator<UsbBus>> = None;
static mut TX_Q: ByteQueue<TX_QUEUE> = ByteQueue::new();
static mut RX_Q: ByteQueue<RX_QUEUE> = ByteQueue::new();

fn serial_number() -> [u8; 16] {
    // SAMD21 128-bit serial number words.
    let addrs = [0x0080_A00C_u32, 0x0080_A040, 0x0080_A044, 0x0080_A048];
    let mut id = [0u8; 16];
    for (i, a) in addrs.iter().enumerate() {
        // SAFETY: fixed, always readable NVM addresses of the SAMD21.
        let w = unsafe { core::ptr::read_volatile(*a as *const u32) };
        id[i * 4..i * 4 + 4].copy_from_slice(&w.to_le_bytes());
    }
    id
}

/// The encoder pins' state as the decoder takes it.
fn encoder_ab() -> u8 {
    // SAFETY: read-only PORT access.
    let inp = unsafe { &*pac::Port::ptr() }.in_(PORT_A).read().bits();
    ab((inp >> ENC_A) & 1 != 0, (inp >> ENC_B) & 1 != 0)
}

#[entry]
fn main() -> ! {
    // The bridge is off before anything else runs, in particular before the 32 kHz
    // crystal's start-up wait in the clock set-up (about 2 s).
    enter_safe_state(&mut RawBridge);

    let mut p = Peripherals::take().unwrap();
    let mut core = CorePeripherals::take().unwrap();
    let mut clocks = GenericClockController::with_external_32kosc(
        p.gclk,
        &mut p.pm,
        &mut p.sysctrl,
        &mut p.nvmctrl,
    );
    let gclk0 = clocks.gclk0();
    let pins = Pins::new(p.port);

    // Bridge: disabled until the firmware enables it (the pins are already low).
    let mut r_en = pins.pb10.into_push_pull_output();
    let mut l_en = pins.pb11.into_push_pull_output();
    let _ = r_en.set_low();
    let _ = l_en.set_low();
    // Scope pin, high while the tick runs.
    let _scope = pins.pa21.into_push_pull_output();

    // PWM: TCC0 set up at 0 % duty before its pins are handed to it, then stopped
    // for a moment to enable its overflow event (EVCTRL is enable-protected).
    let tcc_clock = clocks.tcc0_tcc1(&gclk0).unwrap();
    let mut pwm = Pwm0::new(&tcc_clock, 20.kHz(), p.tcc0, &mut p.pm);
    pwm.set_duty(Channel::_2, 0);
    pwm.set_duty(Channel::_3, 0);
    let max_duty = pwm.get_max_duty();
    {
        // SAFETY: TCC0 is configured here only, before any interrupt runs.
        let tcc = unsafe { &*pac::Tcc0::ptr() };
        tcc.ctrla().modify(|_, w| w.enable().clear_bit());
        while tcc.syncbusy().read().enable().bit_is_set() {}
        tcc.evctrl().modify(|_, w| w.ovfeo().set_bit());
        tcc.ctrla().modify(|_, w| w.enable().set_bit());
        while tcc.syncbusy().read().enable().bit_is_set() {}
    }
    let _rpwm = pins.pa10.into_mode::<AlternateF>();
    let _lpwm = pins.pa11.into_mode::<AlternateF>();

    // Encoder on EXTINT6/7, both edges, filtered; input buffers on so the handler can
    // read PORT.IN; the decoder starts from the pins' present state.
    let _enc_a = pins.pa22.into_mode::<PullUpInterrupt>();
    let _enc_b = pins.pa23.into_mode::<PullUpInterrupt>();
    {
        // SAFETY: PORT configuration before the EIC interrupt is unmasked.
        let port = unsafe { &*pac::Port::ptr() };
        port.pincfg0_(ENC_A as usize)
            .modify(|_, w| w.inen().set_bit());
        port.pincfg0_(ENC_B as usize)
            .modify(|_, w| w.inen().set_bit());
    }
    // The input synchronizer needs a few cycles before PORT.IN shows the pins.
    cortex_m::asm::delay(64);
    // SAFETY: the EIC interrupt, the decoder's only other user, is still masked.
    unsafe { *addr_of_mut!(DECODER) = QuadDecoder::new(encoder_ab()) };
    let _ = clocks.eic(&gclk0).unwrap();
    p.pm.apbamask().modify(|_, w| w.eic_().set_bit());
    p.eic.config(0).modify(|_, w| {
        w.sense6()
            .both()
            .filten6()
            .set_bit()
            .sense7()
            .both()
            .filten7()
            .set_bit()
    });
    p.eic
        .intenset()
        .write(|w| w.extint6().set_bit().extint7().set_bit());
    p.eic.ctrl().write(|w| w.enable().set_bit());
    while p.eic.status().read().syncbusy().bit_is_set() {}

    // ADC: factory calibration, 12-bit result averaged over 4 conversions in hardware
    // (16-bit mode, ADJRES 2), reference VDDANA/2 with gain 1/2 (full scale VDDANA),
    // AIN10 (PB02); started by TCC0's overflow through EVSYS channel 0.
    let _a1 = pins.pb02.into_mode::<AlternateB>();
    let _ = clocks.adc(&gclk0).unwrap();
    p.pm.apbcmask()
        .modify(|_, w| w.adc_().set_bit().evsys_().set_bit());
    let linearity = hal::calibration::adc_linearity_cal();
    let bias = hal::calibration::adc_bias_cal();
    p.adc
        .calib()
        .write(|w| unsafe { w.linearity_cal().bits(linearity).bias_cal().bits(bias) });
    p.adc.refctrl().write(|w| w.refsel().intvcc1());
    p.adc
        .ctrlb()
        .write(|w| w.prescaler().div32().ressel()._16bit());
    while p.adc.status().read().syncbusy().bit_is_set() {}
    p.adc
        .avgctrl()
        .write(|w| unsafe { w.samplenum()._4().adjres().bits(2) });
    p.adc.sampctrl().write(|w| unsafe { w.samplen().bits(5) });
    p.adc
        .inputctrl()
        .write(|w| w.muxpos().pin10().muxneg().gnd().gain().div2());
    while p.adc.status().read().syncbusy().bit_is_set() {}
    p.adc.evctrl().write(|w| w.startei().set_bit());
    p.evsys
        .user()
        .write(|w| unsafe { w.user().bits(EVUSER_ADC_START).channel().bits(1) });
    p.evsys.channel().write(|w| unsafe {
        w.channel()
            .bits(0)
            .evgen()
            .bits(EVGEN_TCC0_OVF)
            .path()
            .asynchronous()
            .edgsel()
            .no_evt_output()
    });
    p.adc.ctrla().write(|w| w.enable().set_bit());
    while p.adc.status().read().syncbusy().bit_is_set() {}
    // Zero-current offset with the bridge off; the first result after enabling is
    // discarded. No result at all leaves the offset NaN: every reading is then NaN and
    // the firmware latches a Sensor fault at its first tick.
    let _ = adc_next_result();
    let mut sum = 0u32;
    let mut got = 0u32;
    for _ in 0..OFFSET_SAMPLES {
        if let Some(r) = adc_next_result() {
            sum += u32::from(r);
            got += 1;
        }
    }
    let offset_counts = if got == OFFSET_SAMPLES {
        sum as f32 / OFFSET_SAMPLES as f32
    } else {
        f32::NAN
    };

    // USB CDC.
    let usb_clock = clocks.usb(&gclk0).unwrap();
    let bus = UsbBus::new(&usb_clock, &mut p.pm, pins.pa24, pins.pa25, p.usb);
    // SAFETY: written once here, before the USB interrupt is unmasked.
    let alloc: &'static UsbBusAllocator<UsbBus> = unsafe {
        *addr_of_mut!(USB_ALLOC) = Some(UsbBusAllocator::new(bus));
        (*addr_of_mut!(USB_ALLOC)).as_ref().unwrap()
    };
    let serial = SerialPort::new(alloc);
    let device = UsbDeviceBuilder::new(alloc, UsbVidPid(0x2341, 0x804e))
        .strings(&[StringDescriptors::new(LangID::EN)
            .manufacturer("hopbench")
            .product("hopbench flywheel controller")
            .serial_number("hopbench")])
        .unwrap()
        .device_class(USB_CLASS_CDC)
        .build();

    let mut params = DeviceParams::mkr1000_default();
    params.device_id = serial_number();
    let supply_v = params.limits.supply_voltage_v;

    // 2 kHz control tick on TC4, its count readable without a stall.
    let tc45 = clocks.tc4_tc5(&gclk0).unwrap();
    let mut timer = TimerCounter4::tc4_(&tc45, p.tc4, &mut p.pm);
    InterruptDrivenTimer::start(&mut timer, 500.micros());
    {
        // SAFETY: TC4 configuration before its interrupt is unmasked.
        let tc = unsafe { &*pac::Tc4::ptr() }.count16();
        tc.readreq()
            .write(|w| unsafe { w.rreq().set_bit().rcont().set_bit().addr().bits(0x10) });
    }
    timer.enable_interrupt();
    let counts_per_us = (tc45.freq().to_Hz() / 1_000_000).max(1);

    // SAFETY: the queues are split once, here; each end goes to one handler.
    let (tx_prod, tx_cons) = unsafe { (*addr_of_mut!(TX_Q)).split() };
    let (rx_prod, rx_cons) = unsafe { (*addr_of_mut!(RX_Q)).split() };
    // SAFETY: the tick and USB interrupts, these statics' only other users, are
    // still masked.
    unsafe {
        (*addr_of_mut!(USB_STATE)).write(UsbState {
            device,
            serial,
            rx: rx_prod,
            tx: tx_cons,
            chunk: [0; USB_PACKET],
            chunk_at: 0,
            chunk_len: 0,
        });
        (*addr_of_mut!(TICK)).write(TickState {
            fw: {
                // The tick has a budget: replies and events go out one per tick.
                let mut fw = Firmware::new(params);
                fw.spread_link_work(true);
                fw
            },
            bridge: Bridge {
                r_en,
                l_en,
                supply_v,
                max_duty,
            },
            current: Acs712 { offset_counts },
            clock: Tc4Clock { counts_per_us },
            tx: tx_prod,
            rx: rx_cons,
        });
    }

    // Hardware watchdog: GCLK2 = OSCULP32K / 31 (about 1.06 kHz), 32 cycles: about
    // 30 ms without a feed resets the chip.
    let gclk2 = clocks
        .configure_gclk_divider_and_source(ClockGenId::Gclk2, 31, ClockSource::Osculp32k, false)
        .unwrap();
    let _ = clocks.wdt(&gclk2).unwrap();
    p.wdt
        .config()
        .write(|w| unsafe { w.per().bits(WatchdogTimeout::Cycles32 as u8) });
    p.wdt.ctrl().write(|w| w.enable().set_bit());
    while p.wdt.status().read().syncbusy().bit_is_set() {}
    let mut feed = FeedRule::new(TICKS.load(Ordering::Relaxed));

    // SAFETY: handlers and their state are ready.
    unsafe {
        core.NVIC.set_priority(interrupt::EIC, 0x00);
        core.NVIC.set_priority(interrupt::TC4, 0x40);
        core.NVIC.set_priority(interrupt::USB, 0x80);
        NVIC::unmask(interrupt::EIC);
        NVIC::unmask(interrupt::TC4);
        NVIC::unmask(interrupt::USB);
    }

    let mut bootloader_at: Option<u32> = None;
    loop {
        let ticks = TICKS.load(Ordering::Relaxed);
        // SAFETY: the main loop is the WDT's only user after the set-up. A CLEAR
        // written while the previous one synchronizes would stall the bus for
        // milliseconds, so a busy WDT waits for the next pass.
        let wdt = unsafe { &*pac::Wdt::ptr() };
        if wdt.status().read().syncbusy().bit_is_clear() && feed.should_feed(ticks) {
            wdt.clear().write(|w| unsafe { w.clear().bits(0xA5) });
        }
        if BOOTLOADER.load(Ordering::Relaxed) {
            let since = *bootloader_at.get_or_insert(ticks);
            if ticks.wrapping_sub(since) >= BOOTLOADER_DELAY_TICKS {
                reset_into_bootloader();
            }
        }
        cortex_m::asm::wfi();
    }
}

#[interrupt]
fn EIC() {
    // SAFETY: EIC flags of its own interrupt; the decoder is this handler's alone
    // (set before the interrupt was unmasked), and nothing preempts the highest
    // priority.
    let eic = unsafe { &*pac::Eic::ptr() };
    eic.intflag()
        .write(|w| w.extint6().set_bit().extint7().set_bit());
    let decoder = unsafe { &mut *addr_of_mut!(DECODER) };
    decoder.update(encoder_ab());
    ENC_COUNT.store(decoder.count(), Ordering::Relaxed);
    // SAFETY: this handler is the variable's only writer.
    unsafe { core::ptr::write_volatile(addr_of_mut!(ENC_ILLEGAL), decoder.illegal()) };
}

#[interrupt]
fn TC4() {
    // SAFETY: PORT set/clear registers touch only the scope pin; TC4's flag is its
    // own interrupt's.
    let port = unsafe { &*pac::Port::ptr() };
    port.outset(PORT_A).write(|w| unsafe { w.bits(1 << SCOPE) });
    let tc = unsafe { &*pac::Tc4::ptr() }.count16();
    tc.intflag().write(|w| w.ovf().set_bit());
    // SAFETY: written before this interrupt was unmasked; touched only here.
    let t = unsafe { (*addr_of_mut!(TICK)).assume_init_mut() };
    if BOOTLOADER.load(Ordering::Relaxed) {
        enter_safe_state(&mut RawBridge);
    } else {
        let handed = t.fw.receive_from(&mut t.rx, RECEIVE_PER_TICK, &mut t.tx);
        t.fw.tick(&mut t.bridge, &mut QuadEncoder, &mut t.current, &mut t.tx);
        // The USB interrupt sends what was queued and reads what the host sent while
        // the receive queue was full; without this, both would wait for host traffic.
        if !t.tx.is_empty() || handed > 0 {
            NVIC::pend(interrupt::USB);
        }
    }
    TICKS.store(
        TICKS.load(Ordering::Relaxed).wrapping_add(1),
        Ordering::Relaxed,
    );
    t.fw.end_tick(&mut t.clock);
    port.outclr(PORT_A).write(|w| unsafe { w.bits(1 << SCOPE) });
}

#[interrupt]
fn USB() {
    // SAFETY: written before this interrupt was unmasked; touched only here.
    let u = unsafe { (*addr_of_mut!(USB_STATE)).assume_init_mut() };
    u.device.poll(&mut [&mut u.serial]);
    // Host to device: only as much as the queue can take, so the rest waits in the
    // USB stack (the host is held off, nothing is dropped).
    let mut buf = [0u8; USB_PACKET];
    while u.rx.room() >= USB_PACKET {
        match u.serial.read(&mut buf) {
            Ok(n) if n > 0 => {
                // Fits: the room was checked and only this end adds bytes.
                let _ = u.rx.push(&buf[..n]);
            }
            _ => break,
        }
    }
    // Device to host: whatever the tick queued, a packet at a time.
    loop {
        if u.chunk_at == u.chunk_len {
            u.chunk_at = 0;
            u.chunk_len = u.tx.pop_into(&mut u.chunk);
            if u.chunk_len == 0 {
                break;
            }
        }
        match u.serial.write(&u.chunk[u.chunk_at..u.chunk_len]) {
            Ok(n) if n > 0 => u.chunk_at += n,
            _ => break,
        }
    }
    // 1200-baud touch: bridge off now, the reset follows from the main loop.
    if touch_requested(u.serial.line_coding().data_rate(), u.serial.dtr())
        && !BOOTLOADER.load(Ordering::Relaxed)
    {
        enter_safe_state(&mut RawBridge);
        BOOTLOADER.store(true, Ordering::Relaxed);
    }
}
