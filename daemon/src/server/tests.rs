//! The listeners' access rules, tested as any user: the peer-credential check with
//! injected credentials, and the TCP listener's token handshake on 127.0.0.1.
use std::sync::Arc;

use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::{TcpStream, UnixStream};
use tokio_util::sync::{CancellationToken, DropGuard};

use super::*;
use crate::client::{Client, ClientError, Endpoint};
use crate::live::LiveFeed;
use crate::queue::Queue;
use crate::state::Shared;

fn shared(dir: &Path) -> Arc<Shared> {
    let queue = Queue::open(dir).unwrap();
    Arc::new(Shared::new(
        dir.to_path_buf(),
        queue,
        "mock".into(),
        LiveFeed::new(16),
    ))
}

fn my_uid() -> u32 {
    // SAFETY: geteuid has no failure mode.
    unsafe { libc::geteuid() }
}

/// One connection speaking request lines.
struct Lines<S> {
    r: BufReader<tokio::io::ReadHalf<S>>,
    w: tokio::io::WriteHalf<S>,
}

impl<S: AsyncRead + AsyncWrite> Lines<S> {
    fn new(s: S) -> Self {
        let (r, w) = tokio::io::split(s);
        Self {
            r: BufReader::new(r),
            w,
        }
    }

    /// Sends `line`, returns the reply line as JSON (`None`: the daemon hung up).
    async fn ask(&mut self, line: &str) -> Option<serde_json::Value> {
        // The write may fail on a connection already refused; the reply says why.
        let _ = self.w.write_all(format!("{line}\n").as_bytes()).await;
        let mut reply = String::new();
        // A connection reset after a refusal is a hang-up too.
        match self.r.read_line(&mut reply).await {
            Ok(0) | Err(_) => None,
            Ok(_) => Some(serde_json::from_str(&reply).unwrap()),
        }
    }
}

#[test]
fn only_the_daemons_own_user_passes_the_peer_check() {
    assert_eq!(check_peer(Some(1000), 1000), Ok(()));
    assert_eq!(check_peer(Some(0), 0), Ok(()));
    let e = check_peer(Some(1001), 1000).unwrap_err();
    assert!(
        e.contains("only its own user (uid 1000)") && e.contains("you are uid 1001"),
        "{e}"
    );
    // Root is another user too.
    assert!(check_peer(Some(0), 1000).is_err());
    let e = check_peer(None, 1000).unwrap_err();
    assert!(e.contains("you are uid unknown"), "{e}");
}

/// Serves a Unix socket as if the daemon ran as `daemon_uid`; returns its path.
async fn unix_daemon_as(dir: &Path, daemon_uid: u32) -> (PathBuf, DropGuard) {
    let sock = dir.join("daemon.sock");
    let listener = bind_unix(&sock).unwrap();
    let stop = CancellationToken::new();
    let stop_tx = stop.clone().drop_guard();
    tokio::spawn(serve_unix_as(listener, shared(dir), stop, daemon_uid));
    (sock, stop_tx)
}

#[tokio::test]
async fn the_unix_socket_refuses_a_peer_of_another_user() {
    let dir = tempfile::tempdir().unwrap();
    // A daemon of another user than this test's: this test is the stranger.
    let (sock, _stop) = unix_daemon_as(dir.path(), my_uid().wrapping_add(1)).await;
    let mut c = Lines::new(UnixStream::connect(&sock).await.unwrap());
    let v = c.ask(r#"{"op":"status"}"#).await.expect("told why");
    assert_eq!(v["reply"], "error", "{v}");
    assert_eq!(v["code"], "unauthorized", "{v}");
    let msg = v["message"].as_str().unwrap();
    assert!(msg.contains(&format!("you are uid {}", my_uid())), "{msg}");
    assert!(c.ask(r#"{"op":"status"}"#).await.is_none(), "then hung up");
    // Through the client, the refusal is an error naming the rule.
    let e = Client::connect(&Endpoint::Unix(sock.clone()))
        .await
        .unwrap()
        .request(&Request::Status)
        .await
        .unwrap_err();
    assert!(
        matches!(&e, ClientError::Refused { code: ErrorCode::Unauthorized, message }
            if message.contains("serves only its own user")),
        "{e:?}"
    );
}

#[tokio::test]
async fn the_unix_socket_serves_its_own_user() {
    let dir = tempfile::tempdir().unwrap();
    let (sock, _stop) = unix_daemon_as(dir.path(), my_uid()).await;
    let mut c = Lines::new(UnixStream::connect(&sock).await.unwrap());
    let v = c.ask(r#"{"op":"status"}"#).await.unwrap();
    assert_eq!(v["reply"], "status", "{v}");
    assert_eq!(v["pid"], std::process::id(), "{v}");
}

/// Serves TCP on an ephemeral port of 127.0.0.1; returns its address.
async fn tcp_daemon(dir: &Path, token: Option<&str>) -> (SocketAddr, DropGuard) {
    let listener = bind_tcp("127.0.0.1:0".parse().unwrap(), token)
        .await
        .unwrap();
    let addr = listener.local_addr().unwrap();
    let stop = CancellationToken::new();
    let stop_tx = stop.clone().drop_guard();
    tokio::spawn(serve_tcp(
        listener,
        shared(dir),
        token.map(str::to_string),
        stop,
    ));
    (addr, stop_tx)
}

#[tokio::test]
async fn a_tcp_listener_with_a_token_refuses_everything_before_the_token() {
    let dir = tempfile::tempdir().unwrap();
    let (addr, _stop) = tcp_daemon(dir.path(), Some("s3cret")).await;
    let mut c = Lines::new(TcpStream::connect(addr).await.unwrap());
    for req in [
        r#"{"op":"status"}"#,
        r#"{"op":"jobs"}"#,
        r#"{"op":"emergency_stop"}"#,
        r#"{"op":"subscribe"}"#,
    ] {
        let v = c.ask(req).await.unwrap();
        assert_eq!(v["reply"], "error", "{req}: {v}");
        assert_eq!(v["code"], "unauthorized", "{req}: {v}");
        assert!(
            v["message"].as_str().unwrap().contains("needs a token"),
            "{v}"
        );
    }
    let v = c.ask(r#"{"op":"auth","token":"guess"}"#).await.unwrap();
    assert_eq!(v["code"], "unauthorized", "{v}");
    assert_eq!(v["message"], "wrong token", "{v}");
    let v = c.ask(r#"{"op":"status"}"#).await.unwrap();
    assert_eq!(
        v["code"], "unauthorized",
        "a wrong token opens nothing: {v}"
    );
    // The right token opens this connection, and only this one.
    let v = c.ask(r#"{"op":"auth","token":"s3cret"}"#).await.unwrap();
    assert_eq!(v["reply"], "authenticated", "{v}");
    let v = c.ask(r#"{"op":"status"}"#).await.unwrap();
    assert_eq!(v["reply"], "status", "{v}");
    let mut other = Lines::new(TcpStream::connect(addr).await.unwrap());
    let v = other.ask(r#"{"op":"status"}"#).await.unwrap();
    assert_eq!(v["code"], "unauthorized", "{v}");
}

#[tokio::test]
async fn the_client_presents_its_token_over_tcp() {
    let dir = tempfile::tempdir().unwrap();
    let (addr, _stop) = tcp_daemon(dir.path(), Some("s3cret")).await;
    let endpoint = |token: Option<&str>| Endpoint::Tcp {
        addr: addr.to_string(),
        token: token.map(str::to_string),
    };
    let mut c = Client::connect(&endpoint(Some("s3cret"))).await.unwrap();
    assert!(matches!(
        c.request(&Request::Status).await.unwrap(),
        Reply::Status(_)
    ));
    let e = Client::connect(&endpoint(Some("guess"))).await.unwrap_err();
    assert!(
        matches!(&e, ClientError::Refused { code: ErrorCode::Unauthorized, message }
            if message == "wrong token"),
        "{e:?}"
    );
    let mut c = Client::connect(&endpoint(None)).await.unwrap();
    let e = c.request(&Request::Status).await.unwrap_err();
    assert!(
        matches!(
            e,
            ClientError::Refused {
                code: ErrorCode::Unauthorized,
                ..
            }
        ),
        "{e:?}"
    );
}

#[tokio::test]
async fn a_loopback_tcp_listener_without_a_token_serves_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let (addr, _stop) = tcp_daemon(dir.path(), None).await;
    let mut c = Lines::new(TcpStream::connect(addr).await.unwrap());
    let v = c.ask(r#"{"op":"status"}"#).await.unwrap();
    assert_eq!(v["reply"], "status", "{v}");
}

#[tokio::test]
async fn a_tcp_listener_off_loopback_needs_a_token() {
    // Refused before anything is bound (192.0.2.1 is a documentation address).
    let addr: SocketAddr = "192.0.2.1:7000".parse().unwrap();
    let e = bind_tcp(addr, None).await.unwrap_err();
    assert!(
        matches!(e, ServerError::TokenRequired(a) if a == addr),
        "{e}"
    );
    assert!(e.to_string().contains("--token"), "{e}");
}

#[tokio::test]
async fn a_line_that_is_not_utf8_is_answered_and_the_connection_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let (sock, _stop) = unix_daemon_as(dir.path(), my_uid()).await;
    let mut c = Lines::new(UnixStream::connect(&sock).await.unwrap());
    c.w.write_all(b"{\"op\":\"st\xffatus\"}\n").await.unwrap();
    let mut reply = String::new();
    c.r.read_line(&mut reply).await.unwrap();
    let v: serde_json::Value = serde_json::from_str(&reply).unwrap();
    assert_eq!(v["code"], "bad_request", "{v}");
    let msg = v["message"].as_str().unwrap();
    assert!(
        msg.contains("not UTF-8") && msg.contains("offset 9"),
        "{msg}"
    );
    // Unknown fields are refused by name, and the same connection still serves.
    let v = c.ask(r#"{"op":"status","x":1}"#).await.unwrap();
    assert_eq!(v["code"], "bad_request", "{v}");
    assert!(v["message"].as_str().unwrap().contains("`x`"), "{v}");
    let v = c.ask(r#"{"op":"status"}"#).await.unwrap();
    assert_eq!(v["reply"], "status", "{v}");
}
