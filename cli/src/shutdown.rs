//! The one shutdown signal of every command: SIGINT and SIGTERM, installed once for
//! the process, handed out as a [`CancellationToken`].
//!
//! The first SIGINT or SIGTERM cancels the token: an experiment in flight stops its
//! motor (a controlled stop) and finishes its recording, a campaign or traverse
//! starts nothing new, and the command exits with [`EXIT_INTERRUPTED`]; the daemon
//! saves its queue and exits with status 0. A second SIGINT exits at once with
//! [`EXIT_INTERRUPTED`].
use std::sync::Mutex;

use anyhow::Context;
use tokio::signal::unix::{signal, SignalKind};
use tokio_util::sync::CancellationToken;

/// Exit status after a shutdown signal.
pub const EXIT_INTERRUPTED: u8 = 130;

static TOKEN: Mutex<Option<CancellationToken>> = Mutex::new(None);

/// The process's shutdown token; the first call installs the signal handlers.
pub fn token() -> anyhow::Result<CancellationToken> {
    let mut slot = TOKEN.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(t) = slot.as_ref() {
        return Ok(t.clone());
    }
    let token = CancellationToken::new();
    install(token.clone()).context("cannot install the SIGINT and SIGTERM handlers")?;
    *slot = Some(token.clone());
    Ok(token)
}

/// Registers the handlers now (a signal from here on is caught) and watches them on
/// a thread of their own, whatever runtime the command runs.
fn install(token: CancellationToken) -> std::io::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let (mut int, mut term) = {
        let _entered = rt.enter();
        (
            signal(SignalKind::interrupt())?,
            signal(SignalKind::terminate())?,
        )
    };
    std::thread::Builder::new()
        .name("hopbench-signals".into())
        .spawn(move || {
            rt.block_on(async move {
                tokio::select! {
                    _ = int.recv() => {}
                    _ = term.recv() => {}
                }
                token.cancel();
                int.recv().await;
                std::process::exit(i32::from(EXIT_INTERRUPTED));
            })
        })?;
    Ok(())
}
