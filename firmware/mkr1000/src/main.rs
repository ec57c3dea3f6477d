//! hopbench flywheel controller on the Arduino MKR1000 (SAMD21G18A).
//!
//! Thin board layer: it implements the `hopbench-firmware` hardware traits and wires
//! them to the chip; every decision is made by the library.
//! - TC4 overflow at 2 kHz runs `Firmware::tick()`.
//! - TCC0 PWM at 20 kHz on D2 (PA10, WO[2] -> RPWM) and D3 (PA11, WO[3] -> LPWM);
//!   D4 (PB10) = R_EN, D5 (PB11) = L_EN of the BTS7960.
//! - Quadrature encoder A on D0 (PA22, EXTINT6), B on D1 (PA23, EXTINT7), both edges.
//! - ACS712 on A1 (PB02, AIN10) through a 2/3 divider; zero offset averaged at start.
//! - Native USB CDC (usb-device + usbd-serial) carries the protocol; bytes are polled
//!   in the USB interrupt and handed to `Firmware::receive()`.
//!
//! Shared state lives in `critical_section::Mutex` (thumbv6m has no CAS atomics).
#![no_std]
#![no_main]

use core::cell::RefCell;

use atsamd_hal as hal;
use cortex_m::peripheral::NVIC;
use cortex_m_rt::entry;
use critical_section::Mutex;
use hal::clock::GenericClockController;
use hal::gpio::{AlternateB, AlternateF, Pins, PullUpInterrupt, PushPullOutput};
use hal::pac::{self, interrupt, CorePeripherals, Peripherals};
use hal::prelude::*;
use hal::pwm::{Channel, Pwm0};
use hal::timer::TimerCounter4;
use hal::timer_traits::InterruptDrivenTimer;
use hal::usb::UsbBus;
use hopbench_firmware::{CurrentSensor, DeviceParams, Encoder, Firmware, MotorDriver, Transmit};
use panic_halt as _;
use usb_device::bus::UsbBusAllocator;
use usb_device::prelude::*;
use usbd_serial::{SerialPort, USB_CLASS_CDC};

/// Transmit ring between the control tick and the USB interrupt, bytes.
const TX_RING: usize = 2048;
/// ADC counts per volt at the pin: 12 bit over VDDANA = 3.3 V.
const ADC_COUNTS_PER_V: f32 = 4096.0 / 3.3;
/// ACS712-05B sensitivity, 185 mV/A, seen through the 2/3 divider.
const ACS712_V_PER_A: f32 = 0.185 * 2.0 / 3.0;
/// Samples averaged for the zero-current offset at start.
const OFFSET_SAMPLES: u32 = 256;

/// BTS7960 on TCC0: positive voltage on RPWM (CC2), negative on LPWM (CC3).
struct Bridge {
    pwm: Pwm0,
    r_en: hal::gpio::Pin<hal::gpio::PB10, PushPullOutput>,
    l_en: hal::gpio::Pin<hal::gpio::PB11, PushPullOutput>,
    supply_v: f32,
}

impl MotorDriver for Bridge {
    fn set_voltage(&mut self, volts: f32) {
        let max = self.pwm.get_max_duty();
        let frac = if volts.is_finite() {
            (volts / self.supply_v).clamp(-1.0, 1.0)
        } else {
            0.0
        };
        let duty = (libm_abs(frac) * max as f32) as u32;
        let (r, l) = if frac >= 0.0 { (duty, 0) } else { (0, duty) };
        self.pwm.set_duty(Channel::_2, r);
        self.pwm.set_duty(Channel::_3, l);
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

fn libm_abs(x: f32) -> f32 {
    if x < 0.0 {
        -x
    } else {
        x
    }
}

/// Quadrature count kept by the EIC interrupt.
static COUNT: Mutex<RefCell<(i32, u8)>> = Mutex::new(RefCell::new((0, 0)));

struct QuadEncoder;
impl Encoder for QuadEncoder {
    fn count(&mut self) -> i32 {
        critical_section::with(|cs| COUNT.borrow(cs).borrow().0)
    }
}

/// ACS712 on AIN10, read by a software-triggered 12-bit conversion.
struct Acs712 {
    offset_counts: f32,
}

fn adc_read() -> u16 {
    // SAFETY: the ADC is used only from the tick (and once at start, before it runs).
    let adc = unsafe { &*pac::Adc::ptr() };
    adc.swtrig().write(|w| w.start().set_bit());
    while adc.intflag().read().resrdy().bit_is_clear() {}
    adc.result().read().result().bits()
}

impl CurrentSensor for Acs712 {
    fn current_a(&mut self) -> f32 {
        let counts = adc_read() as f32 - self.offset_counts;
        counts / ADC_COUNTS_PER_V / ACS712_V_PER_A
    }
}

/// Fixed-size byte ring drained by the USB interrupt.
struct TxRing {
    buf: [u8; TX_RING],
    head: usize,
    len: usize,
}

impl TxRing {
    const fn new() -> Self {
        Self {
            buf: [0; TX_RING],
            head: 0,
            len: 0,
        }
    }
    fn pop_into(&mut self, out: &mut [u8]) -> usize {
        let n = self.len.min(out.len());
        for (i, b) in out.iter_mut().take(n).enumerate() {
            *b = self.buf[(self.head + i) % TX_RING];
        }
        n
    }
    fn consume(&mut self, n: usize) {
        let n = n.min(self.len);
        self.head = (self.head + n) % TX_RING;
        self.len -= n;
    }
}

static TX: Mutex<RefCell<TxRing>> = Mutex::new(RefCell::new(TxRing::new()));

/// `Transmit` over the ring; never blocks.
struct RingTx;
impl Transmit for RingTx {
    fn free(&self) -> usize {
        critical_section::with(|cs| TX_RING - TX.borrow(cs).borrow().len)
    }
    fn send(&mut self, frame: &[u8]) -> bool {
        critical_section::with(|cs| {
            let mut r = TX.borrow(cs).borrow_mut();
            if frame.len() > TX_RING - r.len {
                return false;
            }
            for &b in frame {
                let at = (r.head + r.len) % TX_RING;
                r.buf[at] = b;
                r.len += 1;
            }
            true
        })
    }
}

struct Board {
    fw: Firmware,
    bridge: Bridge,
    current: Acs712,
    timer: TimerCounter4,
}

static BOARD: Mutex<RefCell<Option<Board>>> = Mutex::new(RefCell::new(None));
/// The USB device and its CDC class, polled in the USB interrupt.
type UsbLink = (UsbDevice<'static, UsbBus>, SerialPort<'static, UsbBus>);
static USB: Mutex<RefCell<Option<UsbLink>>> = Mutex::new(RefCell::new(None));
static mut USB_ALLOC: Option<UsbBusAllocator<UsbBus>> = None;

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

#[entry]
fn main() -> ! {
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

    // Bridge: disabled until the firmware enables it.
    let mut r_en = pins.pb10.into_push_pull_output();
    let mut l_en = pins.pb11.into_push_pull_output();
    let _ = r_en.set_low();
    let _ = l_en.set_low();
    let _rpwm = pins.pa10.into_mode::<AlternateF>();
    let _lpwm = pins.pa11.into_mode::<AlternateF>();
    let tcc_clock = clocks.tcc0_tcc1(&gclk0).unwrap();
    let mut pwm = Pwm0::new(&tcc_clock, 20.kHz(), p.tcc0, &mut p.pm);
    pwm.set_duty(Channel::_2, 0);
    pwm.set_duty(Channel::_3, 0);

    // Encoder on EXTINT6/7, both edges, filtered.
    let _enc_a = pins.pa22.into_mode::<PullUpInterrupt>();
    let _enc_b = pins.pa23.into_mode::<PullUpInterrupt>();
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

    // ADC: 12 bit, reference VDDANA/2 with gain 1/2 (full scale VDDANA), AIN10 (PB02).
    let _a1 = pins.pb02.into_mode::<AlternateB>();
    let _ = clocks.adc(&gclk0).unwrap();
    p.pm.apbcmask().modify(|_, w| w.adc_().set_bit());
    p.adc.refctrl().write(|w| w.refsel().intvcc1());
    p.adc
        .ctrlb()
        .write(|w| w.prescaler().div32().ressel()._12bit());
    while p.adc.status().read().syncbusy().bit_is_set() {}
    p.adc.sampctrl().write(|w| unsafe { w.samplen().bits(5) });
    p.adc
        .inputctrl()
        .write(|w| w.muxpos().pin10().muxneg().gnd().gain().div2());
    while p.adc.status().read().syncbusy().bit_is_set() {}
    p.adc.ctrla().write(|w| w.enable().set_bit());
    while p.adc.status().read().syncbusy().bit_is_set() {}
    let _ = adc_read(); // the first conversion after enabling is discarded
    let mut sum = 0u32;
    for _ in 0..OFFSET_SAMPLES {
        sum += u32::from(adc_read());
    }
    let offset_counts = sum as f32 / OFFSET_SAMPLES as f32;

    // USB CDC.
    let usb_clock = clocks.usb(&gclk0).unwrap();
    let bus = UsbBus::new(&usb_clock, &mut p.pm, pins.pa24, pins.pa25, p.usb);
    // SAFETY: written once here, before the USB interrupt is unmasked.
    let alloc: &'static UsbBusAllocator<UsbBus> = unsafe {
        USB_ALLOC = Some(UsbBusAllocator::new(bus));
        (*core::ptr::addr_of!(USB_ALLOC)).as_ref().unwrap()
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

    // 2 kHz control tick on TC4.
    let tc45 = clocks.tc4_tc5(&gclk0).unwrap();
    let mut timer = TimerCounter4::tc4_(&tc45, p.tc4, &mut p.pm);
    InterruptDrivenTimer::start(&mut timer, 500.micros());
    timer.enable_interrupt();

    critical_section::with(|cs| {
        USB.borrow(cs).replace(Some((device, serial)));
        BOARD.borrow(cs).replace(Some(Board {
            fw: Firmware::new(params),
            bridge: Bridge {
                pwm,
                r_en,
                l_en,
                supply_v,
            },
            current: Acs712 { offset_counts },
            timer,
        }));
    });
    // SAFETY: handlers and their state are ready.
    unsafe {
        core.NVIC.set_priority(interrupt::TC4, 0x40);
        core.NVIC.set_priority(interrupt::EIC, 0x00);
        core.NVIC.set_priority(interrupt::USB, 0x80);
        NVIC::unmask(interrupt::EIC);
        NVIC::unmask(interrupt::TC4);
        NVIC::unmask(interrupt::USB);
    }
    loop {
        cortex_m::asm::wfi();
    }
}

/// Quadrature decoding: a table from (previous AB, new AB) to -1, 0, +1.
const QUAD: [i8; 16] = [0, 1, -1, 0, -1, 0, 0, 1, 1, 0, 0, -1, 0, -1, 1, 0];

#[interrupt]
fn EIC() {
    // SAFETY: register reads/writes of the EIC and PORT from their own interrupt.
    let (eic, port) = unsafe { (&*pac::Eic::ptr(), &*pac::Port::ptr()) };
    eic.intflag()
        .write(|w| w.extint6().set_bit().extint7().set_bit());
    let inp = port.in_(0).read().bits();
    let ab = (((inp >> 22) & 1) << 1 | ((inp >> 23) & 1)) as u8;
    critical_section::with(|cs| {
        let mut c = COUNT.borrow(cs).borrow_mut();
        let step = QUAD[usize::from((c.1 << 2) | ab) & 15];
        c.0 = c.0.wrapping_add(i32::from(step));
        c.1 = ab;
    });
}

#[interrupt]
fn TC4() {
    critical_section::with(|cs| {
        if let Some(b) = BOARD.borrow(cs).borrow_mut().as_mut() {
            let _ = InterruptDrivenTimer::wait(&mut b.timer);
            b.fw.tick(&mut b.bridge, &mut QuadEncoder, &mut b.current, &mut RingTx);
        }
    });
}

#[interrupt]
fn USB() {
    let mut rx = [0u8; 64];
    let mut n_rx = 0;
    critical_section::with(|cs| {
        if let Some((dev, serial)) = USB.borrow(cs).borrow_mut().as_mut() {
            dev.poll(&mut [serial]);
            n_rx = serial.read(&mut rx).unwrap_or(0);
            let mut chunk = [0u8; 64];
            let mut tx = TX.borrow(cs).borrow_mut();
            let n = tx.pop_into(&mut chunk);
            if n > 0 {
                if let Ok(sent) = serial.write(&chunk[..n]) {
                    tx.consume(sent);
                }
            }
        }
    });
    if n_rx > 0 {
        critical_section::with(|cs| {
            if let Some(b) = BOARD.borrow(cs).borrow_mut().as_mut() {
                b.fw.receive(&rx[..n_rx], &mut RingTx);
            }
        });
    }
}
