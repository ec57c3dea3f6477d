//! The daemon's local API: requests and replies, one JSON object per line.
//!
//! A client writes a [`Request`] as one line of JSON and reads one [`Reply`] line back,
//! except after [`Request::Subscribe`], when the daemon keeps sending
//! [`Reply::Live`] lines until the client hangs up. `bench/API.md` documents every
//! request and reply with examples; the tests in this module keep the two in step.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use hopbench_recording::{EventRecord, ExperimentRecord, LinkRecord, TelemetryRecord};

/// Longest request line the daemon accepts, in bytes (a campaign file travels inline).
pub const MAX_LINE: usize = 1 << 20;

/// A client's request, tagged by `op`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
pub enum Request {
    /// Presents the token; required first on a TCP connection when `--token` is set.
    Auth {
        /// The daemon's token.
        token: String,
    },
    /// The daemon, device, link and queue at a glance.
    Status,
    /// Appends a job to the queue.
    Submit {
        /// What to run.
        job: JobSpec,
    },
    /// Every job the queue holds, oldest first.
    Jobs,
    /// Cancels a queued or running job; a running one stops the motor first.
    Cancel {
        /// Job id.
        id: u64,
    },
    /// Stops starting new jobs (the running one goes on).
    Pause,
    /// Starts jobs again.
    Resume,
    /// Outputs off at once on the device, the running job aborted, the queue paused.
    EmergencyStop,
    /// Turns this connection into a live telemetry feed ([`Reply::Live`] lines).
    Subscribe,
}

/// Work the daemon runs, tagged by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum JobSpec {
    /// A campaign file, sent inline so later edits of the file do not change the job.
    Campaign {
        /// Where the client read the file (absolute); relative paths inside the file
        /// (the robot file) resolve against its folder.
        path: PathBuf,
        /// The file's text.
        toml: String,
    },
    /// One spin-up, hold and brake.
    Brake {
        /// Flywheel speed omega_f, rad/s; with `brake_time_s`, or both planned.
        omega_rad_s: Option<f64>,
        /// Braking time dt, s.
        brake_time_s: Option<f64>,
        /// Surface slope, deg (plans omega and dt when those are absent).
        slope_deg: Option<f64>,
        /// Target distance, m (plans omega and dt when those are absent).
        distance_m: Option<f64>,
        /// Controller kind: `paper`, `state-feedback` (when absent) or `integral`
        /// (`hopbench_model::experiment::CONTROLLER_KINDS`), checked at submission.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        controller: Option<String>,
    },
    /// Hops until within tolerance of a target distance.
    Traverse {
        /// Total distance to cover, m.
        distance_m: f64,
        /// Done when within this distance of the target, m.
        tolerance_m: f64,
        /// Surface slope, deg.
        slope_deg: f64,
        /// Longest single hop, m.
        max_hop_m: Option<f64>,
        /// Controller kind for every hop, as for a brake job.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        controller: Option<String>,
    },
}

impl JobSpec {
    /// A short human description (`campaign quick.toml`, `brake 300 rad/s 0.2 s`).
    pub fn describe(&self) -> String {
        match self {
            JobSpec::Campaign { path, .. } => format!(
                "campaign {}",
                path.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_else(|| path.display().to_string())
            ),
            JobSpec::Brake {
                omega_rad_s,
                brake_time_s,
                slope_deg,
                distance_m,
                controller,
            } => {
                let what = match (omega_rad_s, brake_time_s, slope_deg, distance_m) {
                    (Some(w), Some(t), _, _) => format!("brake {w} rad/s {t} s"),
                    (_, _, Some(s), Some(d)) => format!("brake planned {d} m at {s} deg"),
                    _ => "brake".to_string(),
                };
                with_controller(what, controller)
            }
            JobSpec::Traverse {
                distance_m,
                tolerance_m,
                slope_deg,
                controller,
                ..
            } => with_controller(
                format!("traverse {distance_m} m ±{tolerance_m} m at {slope_deg} deg"),
                controller,
            ),
        }
    }
}

/// `what`, followed by the controller kind a job names, if it names one.
fn with_controller(what: String, controller: &Option<String>) -> String {
    match controller {
        Some(kind) => format!("{what}, {kind} controller"),
        None => what,
    }
}

/// Where a job is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting its turn.
    Queued,
    /// On the device now (or interrupted and resumed first after a restart).
    Running,
    /// Ran to its end.
    Done,
    /// Ended with an error (see `error`).
    Failed,
    /// Cancelled by a client before it ended.
    Cancelled,
}

impl JobState {
    /// Whether the job will never run again.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobState::Done | JobState::Failed | JobState::Cancelled
        )
    }
}

/// Experiments finished out of the job's total.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Progress {
    /// Experiments finished (completed or given up).
    pub done: u64,
    /// Experiments planned (0 until known).
    pub total: u64,
}

/// One job as the queue holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobInfo {
    /// Unique, increasing id.
    pub id: u64,
    /// What it runs.
    pub spec: JobSpec,
    /// Its state.
    pub state: JobState,
    /// Progress, updated as experiments finish.
    pub progress: Progress,
    /// Unix time (s) of the submission.
    pub submitted_unix_s: u64,
    /// Unix time (s) the job first started, if it has.
    pub started_unix_s: Option<u64>,
    /// Unix time (s) the job ended, if it has.
    pub finished_unix_s: Option<u64>,
    /// How many times the job was resumed after a daemon restart or reconnect.
    pub resumes: u32,
    /// Folder of its recordings, journal and report.
    pub out_dir: PathBuf,
    /// Why it failed or was cancelled.
    pub error: Option<String>,
    /// The job's final report (campaign or traverse report, brake result) as JSON.
    pub result: Option<serde_json::Value>,
}

/// Connection state of the device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeviceState {
    /// Opened and handshaken.
    Connected,
    /// Not reachable; reconnecting with backoff.
    Disconnected,
}

/// The device part of [`StatusReply`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeviceStatus {
    /// Connected or not.
    pub state: DeviceState,
    /// What `--device` asked for (`mock`, `auto` or a path).
    pub requested: String,
    /// The port in use now (a /dev path, or `mock`), if connected.
    pub port: Option<String>,
    /// USB serial number of the board the daemon keeps to, if known.
    pub usb_serial: Option<String>,
    /// Firmware version reported at the handshake.
    pub firmware_version: Option<String>,
    /// Firmware build id reported at the handshake.
    pub build_id: Option<String>,
    /// Device id (hex) reported at the handshake.
    pub device_id: Option<String>,
    /// Protocol version of the device.
    pub protocol_version: Option<u16>,
    /// Successful reconnections since the daemon started.
    pub reconnects: u64,
    /// Last connection error, if any.
    pub last_error: Option<String>,
}

/// Link health as seen by the host.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkHealth {
    /// Host-side counters of the link, from the daemon's tap on the device stream.
    pub host: LinkRecord,
    /// The device's own counters (frames sent, telemetry it dropped for a full
    /// transmit buffer, tick overruns, since it started), from the last Status it
    /// sent (an idle daemon asks for one every second); `None` before the first.
    #[serde(default)]
    pub device: Option<LinkRecord>,
    /// Telemetry samples missing according to the sample indices, since the start.
    pub samples_lost: u64,
    /// Telemetry samples seen since the start.
    pub samples: u64,
}

/// The live-feed part of [`StatusReply`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LiveStatus {
    /// Clients subscribed now (API and Foxglove).
    pub subscribers: u64,
    /// Messages dropped for slow subscribers since the start.
    pub dropped: u64,
}

/// Answer to [`Request::Status`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StatusReply {
    /// hopbench version of the daemon.
    pub version: String,
    /// Process id.
    pub pid: u32,
    /// Seconds since the daemon started.
    pub uptime_s: u64,
    /// The data folder.
    pub data_dir: PathBuf,
    /// The device.
    pub device: DeviceStatus,
    /// Link health.
    pub link: LinkHealth,
    /// Whether the queue is paused.
    pub paused: bool,
    /// Jobs waiting.
    pub queued: u64,
    /// The running job and its progress, if any.
    pub current: Option<JobInfo>,
    /// Live feed.
    pub live: LiveStatus,
}

/// One message of the live feed, on the same channels as a recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "topic", content = "message")]
pub enum LiveMessage {
    /// A telemetry sample (`/telemetry`).
    #[serde(rename = "/telemetry")]
    Telemetry(TelemetryRecord),
    /// A device event (`/events`).
    #[serde(rename = "/events")]
    Event(EventRecord),
    /// An experiment start or end (`/experiment`).
    #[serde(rename = "/experiment")]
    Experiment(ExperimentRecord),
    /// Link counters (`/link`).
    #[serde(rename = "/link")]
    Link(LinkRecord),
    /// A job changed state or progress (`/job`, daemon only).
    #[serde(rename = "/job")]
    Job(Box<JobInfo>),
    /// This subscriber fell behind and missed this many messages (`/lagged`).
    #[serde(rename = "/lagged")]
    Lagged {
        /// Messages skipped.
        missed: u64,
    },
}

/// Machine-readable class of a [`Reply::Error`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The line was not a valid request (see the message).
    BadRequest,
    /// A token is required and was missing or wrong.
    Unauthorized,
    /// No job has that id.
    NoSuchJob,
    /// The job already ended.
    JobFinished,
    /// The job was refused (e.g. an invalid campaign file, with the line).
    InvalidJob,
    /// The device is not connected.
    DeviceUnavailable,
    /// The daemon is shutting down.
    ShuttingDown,
    /// Something failed inside the daemon (see the message).
    Internal,
}

/// The daemon's answer, tagged by `reply`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "reply", rename_all = "snake_case")]
pub enum Reply {
    /// The token was accepted.
    Authenticated,
    /// Answer to [`Request::Status`].
    Status(Box<StatusReply>),
    /// The job was queued.
    Submitted {
        /// The queued job.
        job: Box<JobInfo>,
    },
    /// Answer to [`Request::Jobs`].
    Jobs {
        /// Whether the queue is paused.
        paused: bool,
        /// Every job, oldest first.
        jobs: Vec<JobInfo>,
    },
    /// The job was cancelled (the motor stopped first if it was running).
    Cancelled {
        /// The job as it is now.
        job: Box<JobInfo>,
    },
    /// The queue is paused.
    Paused,
    /// The queue runs again.
    Resumed,
    /// Answer to [`Request::EmergencyStop`].
    EmergencyStopped {
        /// Whether the EmergencyStop reached a connected device.
        device_reached: bool,
        /// The job aborted, if one was running.
        aborted_job: Option<u64>,
    },
    /// The connection is now a live feed with this per-client buffer.
    Subscribed {
        /// Messages buffered for this client before the oldest are dropped.
        capacity: usize,
    },
    /// One live message (after [`Reply::Subscribed`]).
    Live(LiveMessage),
    /// The request failed.
    Error {
        /// Class of the error.
        code: ErrorCode,
        /// What was wrong, for people.
        message: String,
    },
}

impl Reply {
    /// An error reply.
    pub fn error(code: ErrorCode, message: impl Into<String>) -> Self {
        Reply::Error {
            code,
            message: message.into(),
        }
    }
}

/// Errors of decoding a request line.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The line was not a request; the message names the field or value.
    #[error("not a valid request: {0}")]
    BadRequest(#[from] serde_json::Error),
    /// The line was longer than [`MAX_LINE`].
    #[error("request line longer than {MAX_LINE} bytes")]
    TooLong,
    /// The line is not UTF-8.
    #[error("request line is not UTF-8 (invalid byte at offset {})", .0.valid_up_to())]
    NotUtf8(#[from] std::str::Utf8Error),
    /// A field the request does not have.
    #[error("not a valid request: unknown field `{field}` for op `{op}` (it takes none)")]
    UnknownField {
        /// The request.
        op: String,
        /// The field.
        field: String,
    },
}

/// Requests without fields. Serde's `deny_unknown_fields` does not reach the unit
/// variants of an internally tagged enum, so their fields are refused here.
const OPS_WITHOUT_FIELDS: [&str; 6] = [
    "status",
    "jobs",
    "pause",
    "resume",
    "emergency_stop",
    "subscribe",
];

/// Parses one request line (without its newline); an unknown field is refused,
/// named in the error.
pub fn parse_request(line: &str) -> Result<Request, ApiError> {
    if line.len() > MAX_LINE {
        return Err(ApiError::TooLong);
    }
    let line = line.trim();
    let request: Request = serde_json::from_str(line)?;
    if OPS_WITHOUT_FIELDS.contains(&request.op_name()) {
        let map: serde_json::Map<String, serde_json::Value> = serde_json::from_str(line)?;
        if let Some(field) = map.keys().find(|k| *k != "op") {
            return Err(ApiError::UnknownField {
                op: request.op_name().into(),
                field: field.clone(),
            });
        }
    }
    Ok(request)
}

impl Request {
    /// The request's `op`, as the API names it.
    pub fn op_name(&self) -> &'static str {
        match self {
            Request::Auth { .. } => "auth",
            Request::Status => "status",
            Request::Submit { .. } => "submit",
            Request::Jobs => "jobs",
            Request::Cancel { .. } => "cancel",
            Request::Pause => "pause",
            Request::Resume => "resume",
            Request::EmergencyStop => "emergency_stop",
            Request::Subscribe => "subscribe",
        }
    }
}

/// One JSON line (with its newline) for a serialisable value.
pub fn to_line<T: Serialize>(value: &T) -> String {
    // Serialising these plain data types cannot fail: no maps with non-string keys.
    let mut s = serde_json::to_string(value).expect("API types serialise");
    s.push('\n');
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_parse_from_their_documented_form() {
        assert_eq!(
            parse_request(r#"{"op":"status"}"#).unwrap(),
            Request::Status
        );
        assert_eq!(
            parse_request(r#"{"op":"cancel","id":3}"#).unwrap(),
            Request::Cancel { id: 3 }
        );
        let r = parse_request(
            r#"{"op":"submit","job":{"kind":"brake","omega_rad_s":300.0,"brake_time_s":0.2,"slope_deg":null,"distance_m":null}}"#,
        )
        .unwrap();
        assert_eq!(
            r,
            Request::Submit {
                job: JobSpec::Brake {
                    omega_rad_s: Some(300.0),
                    brake_time_s: Some(0.2),
                    slope_deg: None,
                    distance_m: None,
                    controller: None,
                }
            }
        );
    }

    #[test]
    fn bad_requests_name_what_is_wrong() {
        let e = parse_request(r#"{"op":"launch"}"#).unwrap_err().to_string();
        assert!(e.contains("launch"), "{e}");
        let e = parse_request(r#"{"op":"cancel"}"#).unwrap_err().to_string();
        assert!(e.contains("id"), "{e}");
        let e = parse_request(r#"{"op":"cancel","id":1,"force":true}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("force"), "{e}");
        // Requests without fields refuse any, named.
        for op in OPS_WITHOUT_FIELDS {
            let e = parse_request(&format!(r#"{{"op":"{op}","x":1}}"#))
                .unwrap_err()
                .to_string();
            assert!(e.contains("unknown field `x`") && e.contains(op), "{e}");
            let back = parse_request(&format!(r#"{{"op":"{op}"}}"#)).unwrap();
            assert_eq!(back.op_name(), op);
        }
        // Inside a job too, and beside it.
        let e = parse_request(
            r#"{"op":"submit","job":{"kind":"traverse","distance_m":1,"tolerance_m":1,"slope_deg":0,"max_hop_m":null,"hops":99}}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("hops"), "{e}");
        let e = parse_request(
            r#"{"op":"submit","priority":1,"job":{"kind":"brake","omega_rad_s":1,"brake_time_s":1,"slope_deg":null,"distance_m":null}}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("priority"), "{e}");
        let e = parse_request("not json").unwrap_err().to_string();
        assert!(e.starts_with("not a valid request"), "{e}");
        let long = "x".repeat(MAX_LINE + 1);
        assert!(matches!(parse_request(&long), Err(ApiError::TooLong)));
    }

    #[test]
    fn replies_round_trip_as_one_line() {
        let reply = Reply::Live(LiveMessage::Lagged { missed: 7 });
        let line = to_line(&reply);
        assert_eq!(
            line,
            "{\"reply\":\"live\",\"topic\":\"/lagged\",\"message\":{\"missed\":7}}\n"
        );
        let back: Reply = serde_json::from_str(&line).unwrap();
        assert_eq!(back, reply);
        let err = Reply::error(ErrorCode::NoSuchJob, "no job 9");
        assert_eq!(
            to_line(&err),
            "{\"reply\":\"error\",\"code\":\"no_such_job\",\"message\":\"no job 9\"}\n"
        );
    }

    #[test]
    fn descriptions_name_the_job() {
        let c = JobSpec::Campaign {
            path: "/x/quick.toml".into(),
            toml: String::new(),
        };
        assert_eq!(c.describe(), "campaign quick.toml");
        let t = JobSpec::Traverse {
            distance_m: 385.0,
            tolerance_m: 5.0,
            slope_deg: 0.0,
            max_hop_m: None,
            controller: None,
        };
        assert!(t.describe().contains("385"));
    }
}
