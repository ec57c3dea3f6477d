//! The API listeners: the Unix socket (always) and an optional TCP address.
//!
//! The socket is created with mode 0600 inside a user-only folder, and every
//! connection's peer credentials are checked as well: a process of another user is
//! refused even where file permissions would not stop it (root). A TCP listener is
//! only opened when asked; off loopback it requires a token, which every TCP client
//! presents first with [`Request::Auth`].

use std::net::SocketAddr;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::{TcpListener, UnixListener};
use tokio_util::codec::{
    AnyDelimiterCodec, AnyDelimiterCodecError, FramedRead, FramedWrite, LinesCodec,
};
use tokio_util::sync::CancellationToken;

use super::api::{self, ErrorCode, LiveMessage, Reply, Request, MAX_LINE};
use super::state::Shared;

/// Errors of opening the listeners.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The socket path could not be bound.
    #[error("cannot create the socket {path}: {source}")]
    Bind {
        /// The socket.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A TCP listener off loopback was asked for without a token.
    #[error("--listen {0} is not a loopback address: pass --token as well")]
    TokenRequired(SocketAddr),
    /// The TCP address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Listen {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
}

/// Binds the Unix socket with mode 0600. The caller holds the socket's lock, so a
/// file already there is a leftover of a dead daemon and is replaced.
pub fn bind_unix(path: &Path) -> Result<UnixListener, ServerError> {
    let err = |source| ServerError::Bind {
        path: path.to_path_buf(),
        source,
    };
    match std::fs::remove_file(path) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(err(e)),
    }
    // Created under a umask of 0177 so that it is never, even briefly, wider than 0600.
    // SAFETY: umask only swaps the process's file-creation mask.
    let old = unsafe { libc::umask(0o177) };
    let listener = UnixListener::bind(path);
    // SAFETY: as above, restoring the previous mask.
    unsafe { libc::umask(old) };
    let listener = listener.map_err(err)?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).map_err(err)?;
    Ok(listener)
}

/// Binds the optional TCP listener; off loopback only with a token.
pub async fn bind_tcp(addr: SocketAddr, token: Option<&str>) -> Result<TcpListener, ServerError> {
    if !addr.ip().is_loopback() && token.is_none() {
        return Err(ServerError::TokenRequired(addr));
    }
    TcpListener::bind(addr)
        .await
        .map_err(|source| ServerError::Listen { addr, source })
}

/// Whether a Unix-socket peer of user `peer_uid` (`None`: its credentials could not
/// be read) may use a daemon running as `daemon_uid`: only the daemon's own user may.
/// Errors: the refusal, as the peer is told it.
pub fn check_peer(peer_uid: Option<u32>, daemon_uid: u32) -> Result<(), String> {
    if peer_uid == Some(daemon_uid) {
        return Ok(());
    }
    Err(format!(
        "this daemon serves only its own user (uid {daemon_uid}); you are uid {}",
        peer_uid
            .map(|u| u.to_string())
            .unwrap_or_else(|| "unknown".into())
    ))
}

/// Serves the Unix socket until shutdown, to this process's own user only.
pub async fn serve_unix(listener: UnixListener, shared: Arc<Shared>, stop: CancellationToken) {
    // SAFETY: geteuid has no failure mode.
    let me = unsafe { libc::geteuid() };
    serve_unix_as(listener, shared, stop, me).await
}

/// [`serve_unix`] for a daemon of user `me` (tests make it another user's daemon).
async fn serve_unix_as(
    listener: UnixListener,
    shared: Arc<Shared>,
    stop: CancellationToken,
    me: u32,
) {
    loop {
        tokio::select! {
            accepted = listener.accept() => {
                let Ok((stream, _)) = accepted else { continue };
                let peer = stream.peer_cred().ok().map(|c| c.uid());
                let shared = shared.clone();
                let stop = stop.clone();
                tokio::spawn(async move {
                    let (r, w) = stream.into_split();
                    if let Err(msg) = check_peer(peer, me) {
                        refuse(w, msg).await;
                        return;
                    }
                    connection(r, w, shared, None, stop).await;
                });
            }
            _ = stop.cancelled() => return,
        }
    }
}

/// Serves the TCP listener until shutdown; with a token, [`Request::Auth`] comes first.
pub async fn serve_tcp(
    listener: TcpListener,
    shared: Arc<Shared>,
    token: Option<String>,
    stop: CancellationToken,
) {
    loop {
        tokio::select! {
            accepted = listener.accept() => {
                let Ok((stream, _)) = accepted else { continue };
                let shared = shared.clone();
                let token = token.clone();
                let stop = stop.clone();
                tokio::spawn(async move {
                    let (r, w) = stream.into_split();
                    connection(r, w, shared, token, stop).await;
                });
            }
            _ = stop.cancelled() => return,
        }
    }
}

/// Request lines as bytes (at most [`MAX_LINE`] each), so that one that is not
/// UTF-8 can be answered rather than ending the connection.
fn request_codec() -> AnyDelimiterCodec {
    AnyDelimiterCodec::new_with_max_length(b"\n".to_vec(), Vec::new(), MAX_LINE)
}

async fn refuse<W: AsyncWrite + Unpin>(w: W, message: String) {
    let mut out = FramedWrite::new(w, LinesCodec::new());
    let line = api::to_line(&Reply::error(ErrorCode::Unauthorized, message));
    let _ = out.send(line.trim_end()).await;
}

/// Serves one connection: a reply per request line; a subscription turns it into a
/// feed until the client leaves.
async fn connection<R, W>(
    r: R,
    w: W,
    shared: Arc<Shared>,
    token: Option<String>,
    stop: CancellationToken,
) where
    R: AsyncRead + Unpin + Send,
    W: AsyncWrite + Unpin + Send,
{
    let mut lines = FramedRead::new(r, request_codec());
    let mut out = FramedWrite::new(w, LinesCodec::new());
    let mut authed = token.is_none();
    loop {
        let line = tokio::select! {
            l = lines.next() => l,
            _ = stop.cancelled() => return,
        };
        let bytes = match line {
            None => return,
            Some(Ok(l)) => l,
            Some(Err(AnyDelimiterCodecError::MaxChunkLengthExceeded)) => {
                let reply = Reply::error(
                    ErrorCode::BadRequest,
                    format!("request line longer than {MAX_LINE} bytes"),
                );
                let _ = out.send(api::to_line(&reply).trim_end()).await;
                return;
            }
            Some(Err(_)) => return,
        };
        // A line that is not UTF-8 is answered and skipped; the connection goes on.
        let parsed = std::str::from_utf8(&bytes)
            .map_err(api::ApiError::from)
            .and_then(|line| {
                if line.trim().is_empty() {
                    Ok(None)
                } else {
                    api::parse_request(line).map(Some)
                }
            });
        let reply = match parsed {
            Ok(None) => continue,
            Err(e) => Reply::error(ErrorCode::BadRequest, e.to_string()),
            Ok(Some(req)) => match req {
                Request::Auth { token: given } => match &token {
                    Some(t) if *t == given => {
                        authed = true;
                        Reply::Authenticated
                    }
                    Some(_) => Reply::error(ErrorCode::Unauthorized, "wrong token"),
                    None => Reply::Authenticated,
                },
                _ if !authed => Reply::error(
                    ErrorCode::Unauthorized,
                    "this listener needs a token: send {\"op\":\"auth\",\"token\":...} first",
                ),
                Request::Subscribe => {
                    subscribe(&mut lines, out, &shared, stop).await;
                    return;
                }
                req => shared.handle(req).await,
            },
        };
        if out.send(api::to_line(&reply).trim_end()).await.is_err() {
            return;
        }
    }
}

/// Forwards the live feed to one client. Writing may block on a client that does not
/// read; only this task waits then, and the feed drops that client's oldest messages.
async fn subscribe<R, W>(
    lines: &mut FramedRead<R, AnyDelimiterCodec>,
    mut out: FramedWrite<W, LinesCodec>,
    shared: &Shared,
    stop: CancellationToken,
) where
    R: AsyncRead + Unpin,
    W: AsyncWrite + Unpin,
{
    let mut sub = shared.live.subscribe();
    let hello = Reply::Subscribed {
        capacity: shared.live.capacity(),
    };
    if out.send(api::to_line(&hello).trim_end()).await.is_err() {
        return;
    }
    loop {
        let msg: Option<LiveMessage> = tokio::select! {
            m = sub.next() => m,
            // Anything the client sends, or its hang-up, ends the feed.
            _ = lines.next() => return,
            _ = stop.cancelled() => return,
        };
        let Some(msg) = msg else { return };
        if out
            .send(api::to_line(&Reply::Live(msg)).trim_end())
            .await
            .is_err()
        {
            return;
        }
    }
}

#[cfg(test)]
mod tests;
