//! Sets `cfg(thumb_routines)` on bare-metal ARM without an FPU, where `soft_f32`
//! builds its Thumb multiply and add: the one place that condition is written.

fn main() {
    println!("cargo:rustc-check-cfg=cfg(thumb_routines)");
    let var = |name: &str| std::env::var(name).unwrap_or_default();
    let fpu = var("CARGO_CFG_TARGET_FEATURE")
        .split(',')
        .any(|f| f == "vfp2" || f == "fp-armv8");
    if var("CARGO_CFG_TARGET_ARCH") == "arm" && var("CARGO_CFG_TARGET_OS") == "none" && !fpu {
        println!("cargo:rustc-cfg=thumb_routines");
    }
}
