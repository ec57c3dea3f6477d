//! The client side of the API, used by `hopbench status`, `submit`, `jobs`, `cancel`,
//! `watch` and `estop`.

use std::path::PathBuf;

use futures_util::{SinkExt, StreamExt};
use tokio::io::{AsyncRead, AsyncWrite};
use tokio_util::codec::{FramedRead, FramedWrite, LinesCodec};

use super::api::{self, Reply, Request};

/// Errors of talking to the daemon.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// Nothing listens on the socket.
    #[error(
        "no hopbench daemon is running on {0} (start one with `hopbench daemon`, or pass \
         --socket/--data as the daemon was given)"
    )]
    NoDaemon(String),
    /// The socket exists but this user may not use it.
    #[error("not allowed to use the daemon's socket {0}: it belongs to another user")]
    PermissionDenied(String),
    /// Connecting failed otherwise.
    #[error("cannot connect to the daemon at {at}: {source}")]
    Connect {
        /// Socket or address.
        at: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The daemon closed the connection before answering.
    #[error("the daemon closed the connection")]
    Closed,
    /// The link failed mid-exchange.
    #[error("link to the daemon failed: {0}")]
    Io(String),
    /// The daemon sent something that is not a reply.
    #[error("the daemon sent an unreadable reply ({source}): {line}")]
    BadReply {
        /// The line.
        line: String,
        /// Why it did not parse.
        source: serde_json::Error,
    },
    /// The daemon answered with an error.
    #[error("the daemon refused: {message} ({code:?})")]
    Refused {
        /// Error class.
        code: api::ErrorCode,
        /// Its message.
        message: String,
    },
}

/// Where the daemon listens.
#[derive(Debug, Clone, PartialEq)]
pub enum Endpoint {
    /// The Unix socket.
    Unix(PathBuf),
    /// A TCP address, with the token if the daemon wants one.
    Tcp {
        /// `host:port`.
        addr: String,
        /// The token.
        token: Option<String>,
    },
}

type Reader = FramedRead<Box<dyn AsyncRead + Unpin + Send>, LinesCodec>;
type Writer = FramedWrite<Box<dyn AsyncWrite + Unpin + Send>, LinesCodec>;

/// A connection to the daemon.
pub struct Client {
    reader: Reader,
    writer: Writer,
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Client")
    }
}

fn classify(at: String, e: std::io::Error) -> ClientError {
    use std::io::ErrorKind::*;
    match e.kind() {
        NotFound | ConnectionRefused => ClientError::NoDaemon(at),
        PermissionDenied => ClientError::PermissionDenied(at),
        _ => ClientError::Connect { at, source: e },
    }
}

impl Client {
    /// Connects (and authenticates on TCP when a token is given).
    pub async fn connect(endpoint: &Endpoint) -> Result<Self, ClientError> {
        let (r, w): (
            Box<dyn AsyncRead + Unpin + Send>,
            Box<dyn AsyncWrite + Unpin + Send>,
        ) = match endpoint {
            Endpoint::Unix(path) => {
                let s = tokio::net::UnixStream::connect(path)
                    .await
                    .map_err(|e| classify(path.display().to_string(), e))?;
                let (r, w) = s.into_split();
                (Box::new(r), Box::new(w))
            }
            Endpoint::Tcp { addr, .. } => {
                let s = tokio::net::TcpStream::connect(addr)
                    .await
                    .map_err(|e| classify(addr.clone(), e))?;
                let (r, w) = s.into_split();
                (Box::new(r), Box::new(w))
            }
        };
        let mut client = Self {
            reader: FramedRead::new(r, LinesCodec::new_with_max_length(64 << 20)),
            writer: FramedWrite::new(w, LinesCodec::new()),
        };
        if let Endpoint::Tcp {
            token: Some(token), ..
        } = endpoint
        {
            client
                .request(&Request::Auth {
                    token: token.clone(),
                })
                .await?;
        }
        Ok(client)
    }

    /// Sends a request and reads its reply; an error reply becomes
    /// [`ClientError::Refused`].
    pub async fn request(&mut self, req: &Request) -> Result<Reply, ClientError> {
        if let Err(e) = self.send(req).await {
            // A daemon that refused this connection said why before closing it.
            return match self.next().await {
                Ok(Some(Reply::Error { code, message })) => {
                    Err(ClientError::Refused { code, message })
                }
                _ => Err(e),
            };
        }
        match self.next().await? {
            None => Err(ClientError::Closed),
            Some(Reply::Error { code, message }) => Err(ClientError::Refused { code, message }),
            Some(r) => Ok(r),
        }
    }

    /// Sends a request without waiting for the reply.
    pub async fn send(&mut self, req: &Request) -> Result<(), ClientError> {
        self.writer
            .send(api::to_line(req).trim_end())
            .await
            .map_err(|e| ClientError::Io(e.to_string()))
    }

    /// The next reply line, `None` when the daemon hung up.
    pub async fn next(&mut self) -> Result<Option<Reply>, ClientError> {
        match self.reader.next().await {
            None => Ok(None),
            Some(Err(e)) => Err(ClientError::Io(e.to_string())),
            Some(Ok(line)) => serde_json::from_str(&line)
                .map(Some)
                .map_err(|source| ClientError::BadReply { line, source }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn no_daemon_is_said_plainly() {
        let dir = tempfile::tempdir().unwrap();
        let sock = dir.path().join("daemon.sock");
        let e = Client::connect(&Endpoint::Unix(sock.clone()))
            .await
            .unwrap_err();
        assert!(matches!(e, ClientError::NoDaemon(_)));
        assert!(
            e.to_string().contains("no hopbench daemon is running"),
            "{e}"
        );
        // A leftover socket file with nobody listening is the same.
        drop(std::os::unix::net::UnixListener::bind(&sock).unwrap());
        let e = Client::connect(&Endpoint::Unix(sock)).await.unwrap_err();
        assert!(matches!(e, ClientError::NoDaemon(_)), "{e}");
    }
}
