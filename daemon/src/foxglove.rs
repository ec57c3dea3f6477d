//! A Foxglove WebSocket live view (protocol `foxglove.websocket.v1`) on loopback.
//!
//! The server advertises the recording channels (`/telemetry`, `/events`,
//! `/experiment`, `/link`) with the same JSON Schemas the recordings carry, so the
//! Foxglove app shows live what it shows from a file. Only the subset of the protocol
//! a viewer needs is served: `serverInfo`, `advertise`, `subscribe`, `unsubscribe`,
//! `status` and binary `messageData`. Each client reads its own lossy
//! [`Subscriber`], so a slow viewer loses messages rather than delaying the bench,
//! and is told so with a `status` warning naming how many it lost (the API's
//! `/lagged`). A subscription to a channel that is not advertised, a subscription id
//! already in use and a second subscription to one channel are refused with an
//! error `status`, as is a message the server does not understand. A client's close
//! frame is answered with a close frame.
//!
//! A message's timestamp is its log time in the recording of the same experiment
//! (device time on the session's epoch, [`crate::live::Stamped`]), not the moment of
//! sending: a brake of 1.5 s of device time spans 1.5 s on the viewer's axis
//! however fast the mock flies it, the same for every client.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use futures_util::{SinkExt, StreamExt};
use serde::Deserialize;
use serde_json::json;
use tokio::net::{TcpListener, TcpStream};
use tokio_tungstenite::tungstenite::handshake::server::{Request, Response};
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::Message;
use tokio_util::sync::CancellationToken;

use super::api::LiveMessage;
use super::live::{LiveFeed, Subscriber};

/// The WebSocket subprotocol of the Foxglove live protocol.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Opcode of a binary `messageData` frame.
pub const OP_MESSAGE_DATA: u8 = 0x01;

/// Level of a `status` message: warning.
pub const STATUS_WARNING: u8 = 1;
/// Level of a `status` message: error.
pub const STATUS_ERROR: u8 = 2;

/// A `status` message of `level` for the viewer.
pub fn status(level: u8, message: &str) -> String {
    json!({"op": "status", "level": level, "message": message}).to_string()
}

/// Errors of the live view.
#[derive(Debug, thiserror::Error)]
pub enum FoxgloveError {
    /// Only loopback addresses are served (the view has no authentication).
    #[error("the Foxglove live view listens on loopback only, not {0}")]
    NotLoopback(SocketAddr),
    /// The address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
}

/// One advertised channel.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    /// Channel id, unique on this server.
    pub id: u32,
    /// Topic, as in the recordings (`/telemetry`).
    pub topic: String,
    /// Schema name, as in the recordings (`hopbench.Telemetry`).
    pub schema_name: String,
    /// The JSON Schema text.
    pub schema: String,
}

/// The topic and JSON payload of a live message, if it belongs to a recording channel.
pub fn payload(msg: &LiveMessage) -> Option<(&'static str, Vec<u8>)> {
    use hopbench_recording::{TOPIC_EVENTS, TOPIC_EXPERIMENT, TOPIC_LINK, TOPIC_TELEMETRY};
    let (topic, bytes) = match msg {
        LiveMessage::Telemetry(m) => (TOPIC_TELEMETRY, serde_json::to_vec(m)),
        LiveMessage::Event(m) => (TOPIC_EVENTS, serde_json::to_vec(m)),
        LiveMessage::Experiment(m) => (TOPIC_EXPERIMENT, serde_json::to_vec(m)),
        LiveMessage::Link(m) => (TOPIC_LINK, serde_json::to_vec(m)),
        LiveMessage::Job(_) | LiveMessage::Lagged { .. } => return None,
    };
    bytes.ok().map(|b| (topic, b))
}

/// A binary `messageData` frame: opcode, subscription id (u32 LE), timestamp in ns
/// (u64 LE), payload.
pub fn message_data(subscription: u32, timestamp_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(13 + payload.len());
    out.push(OP_MESSAGE_DATA);
    out.extend_from_slice(&subscription.to_le_bytes());
    out.extend_from_slice(&timestamp_ns.to_le_bytes());
    out.extend_from_slice(payload);
    out
}

/// Binds the live view; refuses any address that is not loopback.
pub async fn bind(addr: SocketAddr) -> Result<TcpListener, FoxgloveError> {
    if !addr.ip().is_loopback() {
        return Err(FoxgloveError::NotLoopback(addr));
    }
    TcpListener::bind(addr)
        .await
        .map_err(|source| FoxgloveError::Bind { addr, source })
}

/// Serves viewers until `shutdown` is cancelled.
pub async fn serve(
    listener: TcpListener,
    channels: Arc<Vec<Channel>>,
    feed: LiveFeed,
    shutdown: CancellationToken,
) {
    loop {
        tokio::select! {
            accepted = listener.accept() => {
                if let Ok((stream, _)) = accepted {
                    let sub = feed.subscribe();
                    let channels = channels.clone();
                    let shutdown = shutdown.clone();
                    tokio::spawn(async move {
                        let _ = client(stream, channels, sub, shutdown).await;
                    });
                }
            }
            _ = shutdown.cancelled() => return,
        }
    }
}

#[derive(Deserialize)]
#[serde(tag = "op", rename_all = "camelCase")]
enum ClientOp {
    Subscribe {
        subscriptions: Vec<Subscription>,
    },
    #[serde(rename_all = "camelCase")]
    Unsubscribe {
        subscription_ids: Vec<u32>,
    },
    #[serde(other)]
    Other,
}

#[derive(Deserialize)]
#[serde(rename_all = "camelCase")]
struct Subscription {
    id: u32,
    channel_id: u32,
}

/// One viewer's subscriptions: subscription id to channel id and topic.
#[derive(Debug, Default)]
struct Subscriptions {
    by_id: HashMap<u32, (u32, String)>,
}

impl Subscriptions {
    /// Applies one text message of the client; returns what was refused and why.
    fn apply(&mut self, text: &str, channels: &[Channel]) -> Vec<String> {
        let op = match serde_json::from_str::<ClientOp>(text) {
            Ok(op) => op,
            Err(e) => return vec![format!("message not understood: {e}")],
        };
        let mut refused = Vec::new();
        match op {
            ClientOp::Subscribe { subscriptions } => {
                for s in subscriptions {
                    let Some(c) = channels.iter().find(|c| c.id == s.channel_id) else {
                        refused.push(format!(
                            "subscription {}: channel {} is not advertised",
                            s.id, s.channel_id
                        ));
                        continue;
                    };
                    if let Some((channel, _)) = self.by_id.get(&s.id) {
                        refused.push(format!(
                            "subscription id {} is already in use (channel {channel})",
                            s.id
                        ));
                        continue;
                    }
                    if let Some((id, _)) = self.by_id.iter().find(|(_, (ch, _))| *ch == c.id) {
                        refused.push(format!(
                            "channel {} ({}) is already subscribed as subscription {id}",
                            c.id, c.topic
                        ));
                        continue;
                    }
                    self.by_id.insert(s.id, (c.id, c.topic.clone()));
                }
            }
            ClientOp::Unsubscribe { subscription_ids } => {
                for id in subscription_ids {
                    if self.by_id.remove(&id).is_none() {
                        refused.push(format!("unsubscribe: no subscription {id}"));
                    }
                }
            }
            ClientOp::Other => {
                let op = serde_json::from_str::<serde_json::Value>(text)
                    .ok()
                    .and_then(|v| v.get("op").and_then(|o| o.as_str()).map(str::to_string))
                    .unwrap_or_default();
                refused.push(format!("op {op:?} is not supported by this server"));
            }
        }
        refused
    }

    /// The subscription ids of `topic`, in increasing order.
    fn of(&self, topic: &str) -> Vec<u32> {
        let mut ids: Vec<u32> = self
            .by_id
            .iter()
            .filter(|(_, (_, t))| t == topic)
            .map(|(id, _)| *id)
            .collect();
        ids.sort_unstable();
        ids
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

async fn client(
    stream: TcpStream,
    channels: Arc<Vec<Channel>>,
    mut sub: Subscriber,
    shutdown: CancellationToken,
) -> Result<(), tokio_tungstenite::tungstenite::Error> {
    let callback = |req: &Request, mut resp: Response| {
        let offered = req
            .headers()
            .get_all("sec-websocket-protocol")
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(','))
            .any(|p| p.trim() == SUBPROTOCOL);
        if offered {
            resp.headers_mut().insert(
                "sec-websocket-protocol",
                HeaderValue::from_static(SUBPROTOCOL),
            );
        }
        Ok(resp)
    };
    let mut ws = tokio_tungstenite::accept_hdr_async(stream, callback).await?;
    let info = json!({
        "op": "serverInfo",
        "name": format!("hopbench {}", env!("CARGO_PKG_VERSION")),
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": {},
        "sessionId": format!("{}", std::process::id()),
    });
    ws.send(Message::text(info.to_string())).await?;
    let adv: Vec<_> = channels
        .iter()
        .map(|c| {
            json!({
                "id": c.id,
                "topic": c.topic,
                "encoding": "json",
                "schemaName": c.schema_name,
                "schema": c.schema,
                "schemaEncoding": "jsonschema",
            })
        })
        .collect();
    ws.send(Message::text(
        json!({"op": "advertise", "channels": adv}).to_string(),
    ))
    .await?;
    let mut subs = Subscriptions::default();
    loop {
        tokio::select! {
            incoming = ws.next() => {
                let Some(msg) = incoming else { return Ok(()) };
                match msg? {
                    Message::Text(t) => {
                        for problem in subs.apply(&t, &channels) {
                            ws.send(Message::text(status(STATUS_ERROR, &problem))).await?;
                        }
                    }
                    Message::Close(_) => {
                        // The reply close frame is queued by the library: sent here,
                        // so the client sees a normal close.
                        let _ = ws.flush().await;
                        return Ok(());
                    }
                    _ => {}
                }
            }
            live = sub.next_stamped() => {
                let Some(live) = live else { return Ok(()) };
                if let LiveMessage::Lagged { missed } = live.message {
                    let text = format!(
                        "this viewer fell behind the live feed and lost {missed} message(s)"
                    );
                    ws.send(Message::text(status(STATUS_WARNING, &text))).await?;
                    continue;
                }
                if let Some((topic, bytes)) = payload(&live.message) {
                    // The recording's log time; the moment of sending only for a
                    // message without device time.
                    let t = live.log_time_ns.unwrap_or_else(now_ns);
                    for id in subs.of(topic) {
                        ws.send(Message::binary(message_data(id, t, &bytes))).await?;
                    }
                }
            }
            _ = shutdown.cancelled() => {
                let _ = ws.close(None).await;
                return Ok(());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hopbench_recording::{LinkRecord, Phase, TelemetryRecord};
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;

    #[test]
    fn message_data_frames_follow_the_protocol_layout() {
        let f = message_data(7, 0x0102030405060708, b"{}");
        assert_eq!(f[0], 0x01);
        assert_eq!(&f[1..5], &7u32.to_le_bytes());
        assert_eq!(&f[5..13], &0x0102030405060708u64.to_le_bytes());
        assert_eq!(&f[13..], b"{}");
    }

    #[tokio::test]
    async fn non_loopback_addresses_are_refused() {
        let e = bind("0.0.0.0:0".parse().unwrap()).await.unwrap_err();
        assert!(e.to_string().contains("loopback only"), "{e}");
    }

    #[tokio::test]
    async fn a_viewer_gets_the_channels_and_the_messages_it_subscribed_to() {
        let listener = bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
        let addr = listener.local_addr().unwrap();
        let channels = Arc::new(vec![
            Channel {
                id: 1,
                topic: "/telemetry".into(),
                schema_name: "hopbench.Telemetry".into(),
                schema: "{\"type\":\"object\"}".into(),
            },
            Channel {
                id: 2,
                topic: "/link".into(),
                schema_name: "hopbench.Link".into(),
                schema: "{\"type\":\"object\"}".into(),
            },
        ]);
        let feed = LiveFeed::new(64);
        let stop = CancellationToken::new();
        let server = tokio::spawn(serve(listener, channels, feed.clone(), stop.clone()));

        let mut req = format!("ws://{addr}").into_client_request().unwrap();
        req.headers_mut().insert(
            "sec-websocket-protocol",
            HeaderValue::from_static(SUBPROTOCOL),
        );
        let (mut ws, resp) = tokio_tungstenite::connect_async(req).await.unwrap();
        assert_eq!(
            resp.headers().get("sec-websocket-protocol").unwrap(),
            SUBPROTOCOL
        );
        let text =
            |m: Message| serde_json::from_str::<serde_json::Value>(m.to_text().unwrap()).unwrap();
        let info = text(ws.next().await.unwrap().unwrap());
        assert_eq!(info["op"], "serverInfo");
        let adv = text(ws.next().await.unwrap().unwrap());
        assert_eq!(adv["op"], "advertise");
        assert_eq!(adv["channels"][0]["topic"], "/telemetry");
        assert_eq!(adv["channels"][0]["schemaEncoding"], "jsonschema");
        ws.send(Message::text(
            r#"{"op":"subscribe","subscriptions":[{"id":42,"channelId":1}]}"#,
        ))
        .await
        .unwrap();
        // Publish until the subscription is in place; only /telemetry is subscribed.
        let sample = TelemetryRecord {
            index: 5,
            time_us: 2500,
            speed_rad_s: 1.5,
            current_a: 0.25,
            voltage_v: 3.0,
            reference_rad_s: 2.0,
            phase: Phase::Hold,
        };
        let frame = loop {
            feed.publish(LiveMessage::Link(LinkRecord::default()));
            feed.publish(LiveMessage::Telemetry(sample));
            match tokio::time::timeout(std::time::Duration::from_millis(50), ws.next()).await {
                Ok(Some(Ok(Message::Binary(b)))) => break b,
                Ok(other) => panic!("unexpected {other:?}"),
                Err(_) => continue,
            }
        };
        assert_eq!(frame[0], OP_MESSAGE_DATA);
        assert_eq!(&frame[1..5], &42u32.to_le_bytes());
        let back: TelemetryRecord = serde_json::from_slice(&frame[13..]).unwrap();
        assert_eq!(back, sample);
        stop.cancel();
        server.await.unwrap();
    }

    /// A viewer subscribed to channel 1 (`/telemetry`) of `addr`.
    async fn viewer(
        addr: SocketAddr,
    ) -> tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>
    {
        let mut req = format!("ws://{addr}").into_client_request().unwrap();
        req.headers_mut().insert(
            "sec-websocket-protocol",
            HeaderValue::from_static(SUBPROTOCOL),
        );
        let (mut ws, _) = tokio_tungstenite::connect_async(req).await.unwrap();
        for _ in 0..2 {
            // serverInfo, advertise
            assert!(ws.next().await.unwrap().unwrap().is_text());
        }
        ws.send(Message::text(
            r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":1}]}"#,
        ))
        .await
        .unwrap();
        ws
    }

    /// The timestamp and the sample of a `messageData` frame.
    fn stamped(m: Message) -> (u64, TelemetryRecord) {
        let Message::Binary(b) = m else {
            panic!("not a messageData frame: {m:?}")
        };
        let t = u64::from_le_bytes(b[5..13].try_into().unwrap());
        (t, serde_json::from_slice(&b[13..]).unwrap())
    }

    #[tokio::test]
    async fn messages_carry_their_log_time_the_same_for_every_viewer() {
        let listener = bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
        let addr = listener.local_addr().unwrap();
        let channels = Arc::new(vec![Channel {
            id: 1,
            topic: "/telemetry".into(),
            schema_name: "hopbench.Telemetry".into(),
            schema: "{\"type\":\"object\"}".into(),
        }]);
        let feed = LiveFeed::new(256);
        let stop = CancellationToken::new();
        let server = tokio::spawn(serve(listener, channels, feed.clone(), stop.clone()));
        let mut viewers = vec![viewer(addr).await, viewer(addr).await];
        let sample = |index: u32, time_us: u64| TelemetryRecord {
            index,
            time_us,
            speed_rad_s: 1.0,
            current_a: 0.0,
            voltage_v: 0.0,
            reference_rad_s: 0.0,
            phase: Phase::Brake,
        };
        // Published until both subscriptions are in place (index 0 is only a marker).
        for ws in &mut viewers {
            loop {
                feed.publish_at(Some(1), LiveMessage::Telemetry(sample(0, 0)));
                match tokio::time::timeout(std::time::Duration::from_millis(50), ws.next()).await {
                    Ok(Some(Ok(m))) => {
                        assert_eq!(stamped(m).0, 1);
                        break;
                    }
                    Ok(other) => panic!("unexpected {other:?}"),
                    Err(_) => continue,
                }
            }
        }
        // A brake of 1.5 s of device time, published all at once as the flat-out
        // mock does, on a session epoch far from now.
        let epoch_ns = 1_000_000_000_000_000_000u64;
        let times: Vec<u64> = (0..=30).map(|i| 1_000_000 + i * 50_000).collect();
        for (i, t) in times.iter().enumerate() {
            feed.publish_at(
                Some(epoch_ns + t * 1000),
                LiveMessage::Telemetry(sample(i as u32 + 1, *t)),
            );
        }
        let mut seen = Vec::new();
        for ws in &mut viewers {
            let mut got = Vec::new();
            while got.len() < times.len() {
                let (t, s) = stamped(ws.next().await.unwrap().unwrap());
                if s.index > 0 {
                    assert_eq!(t, epoch_ns + s.time_us * 1000, "sample {}", s.index);
                    got.push(t);
                }
            }
            let span = got.last().unwrap() - got.first().unwrap();
            assert_eq!(span, 1_500_000_000, "1.5 s on the viewer's axis");
            seen.push(got);
        }
        assert_eq!(seen[0], seen[1], "the same timestamps for every viewer");
        stop.cancel();
        server.await.unwrap();
    }

    /// The next text message of `ws` as JSON.
    async fn next_json(
        ws: &mut tokio_tungstenite::WebSocketStream<
            tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
        >,
    ) -> serde_json::Value {
        match ws.next().await {
            Some(Ok(Message::Text(t))) => serde_json::from_str(&t).unwrap(),
            other => panic!("expected a text message, got {other:?}"),
        }
    }

    fn two_channels() -> Arc<Vec<Channel>> {
        Arc::new(
            ["/telemetry", "/link"]
                .iter()
                .enumerate()
                .map(|(i, t)| Channel {
                    id: i as u32 + 1,
                    topic: (*t).into(),
                    schema_name: "x".into(),
                    schema: "{}".into(),
                })
                .collect(),
        )
    }

    #[tokio::test]
    async fn bad_subscriptions_get_an_error_status_and_a_lost_message_a_warning() {
        let listener = bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
        let addr = listener.local_addr().unwrap();
        let feed = LiveFeed::new(4);
        let stop = CancellationToken::new();
        let server = tokio::spawn(serve(listener, two_channels(), feed.clone(), stop.clone()));
        // Subscribed to channel 1 as subscription 1.
        let mut ws = viewer(addr).await;
        for (request, expect) in [
            (
                r#"{"op":"subscribe","subscriptions":[{"id":7,"channelId":99}]}"#,
                "channel 99 is not advertised",
            ),
            (
                r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":2}]}"#,
                "subscription id 1 is already in use",
            ),
            (
                r#"{"op":"subscribe","subscriptions":[{"id":2,"channelId":1}]}"#,
                "channel 1 (/telemetry) is already subscribed as subscription 1",
            ),
            (
                r#"{"op":"unsubscribe","subscriptionIds":[5]}"#,
                "no subscription 5",
            ),
            (r#"{"op":"fly"}"#, "op \"fly\" is not supported"),
            ("not json", "message not understood"),
        ] {
            ws.send(Message::text(request)).await.unwrap();
            let v = next_json(&mut ws).await;
            assert_eq!(v["op"], "status", "{request}: {v}");
            assert_eq!(v["level"], STATUS_ERROR, "{request}: {v}");
            let msg = v["message"].as_str().unwrap();
            assert!(msg.contains(expect), "{request}: {msg}");
        }
        // The refused subscriptions changed nothing: the first one still holds, and
        // a valid one on channel 2 is taken.
        ws.send(Message::text(
            r#"{"op":"subscribe","subscriptions":[{"id":2,"channelId":2}]}"#,
        ))
        .await
        .unwrap();
        // Round trip: the server has applied everything sent before this.
        ws.send(Message::text(r#"{"op":"fly"}"#)).await.unwrap();
        assert_eq!(next_json(&mut ws).await["level"], STATUS_ERROR);
        // 100 messages at once into a ring of 4 (nothing else runs on this
        // runtime meanwhile): the viewer loses 96 and is told.
        for t in 0..100u64 {
            feed.publish(LiveMessage::Link(LinkRecord {
                time_us: t,
                ..LinkRecord::default()
            }));
        }
        let v = next_json(&mut ws).await;
        assert_eq!(v["op"], "status", "{v}");
        assert_eq!(v["level"], STATUS_WARNING, "{v}");
        assert!(
            v["message"]
                .as_str()
                .unwrap()
                .contains("lost 96 message(s)"),
            "{v}"
        );
        // Then the newest four, on subscription 2 (/link) only.
        for t in 96..100u64 {
            let Some(Ok(Message::Binary(b))) = ws.next().await else {
                panic!("a messageData frame")
            };
            assert_eq!(&b[1..5], &2u32.to_le_bytes());
            let l: LinkRecord = serde_json::from_slice(&b[13..]).unwrap();
            assert_eq!(l.time_us, t);
        }
        stop.cancel();
        server.await.unwrap();
    }

    #[tokio::test]
    async fn a_close_frame_is_answered_with_a_close_frame() {
        let listener = bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
        let addr = listener.local_addr().unwrap();
        let feed = LiveFeed::new(4);
        let stop = CancellationToken::new();
        let server = tokio::spawn(serve(listener, two_channels(), feed, stop.clone()));
        let mut ws = viewer(addr).await;
        ws.close(None).await.unwrap();
        // A normal close: the server's close frame, not a reset (1006).
        match ws.next().await {
            Some(Ok(Message::Close(_))) => {}
            other => panic!("expected the server's close frame, got {other:?}"),
        }
        assert!(ws.next().await.is_none(), "then the connection ends");
        stop.cancel();
        server.await.unwrap();
    }
}
