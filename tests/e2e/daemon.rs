//! The bench daemon end to end: clients without a daemon, the socket's permissions,
//! one daemon per socket, a campaign through the daemon against `campaign run`, and a
//! controlled stop on SIGTERM.
use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common::{hopbench, run, scratch_dir, stderr, stdout};

/// A running `hopbench mock --pty`, reached through a symlink (as udev's
/// /dev/hopbench): replugging starts a new mock and moves the link; killed when dropped.
struct PtyMock {
    child: Child,
}

impl PtyMock {
    /// A mock running flat out: a campaign takes as long as the host needs.
    fn start(link: &Path) -> PtyMock {
        Self::start_with(link, &[])
    }

    /// A mock paced to real time: a quick campaign takes seconds of wall time
    /// whatever the host's speed, so a test that acts on a running job (a kill, an
    /// unplug, a cancel, an emergency stop) after seeing it progress acts while it
    /// still runs.
    /// A mock paced by the wall clock, so a test can act on a running job before it
    /// ends; its transmit buffer (1 MiB, about 40 s of telemetry) is large enough that
    /// a host slowed by a busy machine loses no sample to it.
    fn start_realtime(link: &Path) -> PtyMock {
        Self::start_with(link, &["--realtime", "--tx-buffer", "1048576"])
    }

    fn start_with(link: &Path, extra: &[&str]) -> PtyMock {
        let mut child = hopbench()
            .args(["mock", "--pty", "--seed", "3"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("start hopbench mock");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .expect("read the PTY path");
        let pty = line.trim();
        assert!(pty.starts_with("/dev/"), "mock printed {line:?}");
        let tmp = link.with_extension("new");
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(pty, &tmp).unwrap();
        std::fs::rename(&tmp, link).unwrap();
        PtyMock { child }
    }

    /// Pulls the cable: the mock dies, its PTY disappears.
    fn unplug(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for PtyMock {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A running daemon; killed when dropped.
pub(crate) struct Daemon {
    child: Child,
    socket: PathBuf,
}

impl Daemon {
    pub(crate) fn start(dir: &Path, device: &str) -> Daemon {
        let socket = dir.join("daemon.sock");
        // A daemon killed by SIGKILL leaves its socket file behind.
        let _ = std::fs::remove_file(&socket);
        let child = hopbench()
            .args(["daemon", "--device", device, "--data"])
            .arg(dir.join("data"))
            .arg("--socket")
            .arg(&socket)
            .env_remove("XDG_RUNTIME_DIR")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start the daemon");
        let deadline = Instant::now() + Duration::from_secs(20);
        while !socket.exists() {
            assert!(
                Instant::now() < deadline,
                "the daemon did not create its socket"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        Daemon { child, socket }
    }

    pub(crate) fn client(&self, args: &[&str]) -> std::process::Output {
        hopbench()
            .args(args)
            .arg("--socket")
            .arg(&self.socket)
            .output()
            .expect("client runs")
    }

    pub(crate) fn json(&self, args: &[&str]) -> Value {
        let o = self.client(args);
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        serde_json::from_str(&stdout(&o)).unwrap()
    }

    fn job(&self, id: u64) -> Value {
        let v = self.json(&["jobs", "--json"]);
        v["jobs"]
            .as_array()
            .unwrap()
            .iter()
            .find(|j| j["id"] == id)
            .cloned()
            .expect("the job is listed")
    }

    /// Waits until `pred` holds for the job, polling the API.
    pub(crate) fn wait_job(&self, id: u64, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + Duration::from_secs(90);
        loop {
            let j = self.job(id);
            if pred(&j) {
                return j;
            }
            assert!(Instant::now() < deadline, "job never {what}: {j}");
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    fn submit_quick(&self) -> u64 {
        let v = self.json(&["submit", quick().to_str().unwrap(), "--json"]);
        v["id"].as_u64().unwrap()
    }

    fn terminate(mut self) -> std::process::ExitStatus {
        // SAFETY: kill on our own child's pid.
        unsafe { libc_kill(self.child.id() as i32, 15) };
        let status = self.child.wait().unwrap();
        std::mem::forget(self);
        status
    }
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn quick() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../bench/campaigns/quick.toml")
}

fn journal_lines(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join("journal.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(str::to_string)
        .collect()
}

fn ids(entries: &[(String, u64, String, String)]) -> Vec<String> {
    let mut v: Vec<String> = entries.iter().map(|e| e.0.clone()).collect();
    v.dedup();
    v
}

fn direct_quick(dir: &Path) -> Vec<(String, u64, String, String)> {
    let direct = dir.join("direct");
    let o = run(&[
        "campaign",
        "run",
        quick().to_str().unwrap(),
        "--device",
        "mock",
        "--out",
        direct.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    journal(&direct)
}

/// Per experiment, the hop distance `hopbench replay` gives, sorted by id.
fn replayed(dir: &Path) -> Vec<(String, f64)> {
    let o = run(&["replay", dir.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
    let mut rows: Vec<(String, f64)> = v["experiments"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            (
                r["id"].as_str().unwrap().to_string(),
                r["distance_m"].as_f64().unwrap_or(f64::NAN),
            )
        })
        .collect();
    rows.sort_by(|x, y| x.0.cmp(&y.0));
    rows
}

fn journal(dir: &Path) -> Vec<(String, u64, String, String)> {
    let text = std::fs::read_to_string(dir.join("journal.jsonl")).expect("journal");
    let mut v: Vec<_> = text
        .lines()
        .skip(1)
        .map(|l| {
            let e: Value = serde_json::from_str(l).unwrap();
            (
                e["id"].as_str().unwrap().to_string(),
                e["attempt"].as_u64().unwrap(),
                e["outcome"].to_string(),
                e["verdict"].to_string(),
            )
        })
        .collect();
    v.sort();
    v
}

#[test]
fn clients_say_clearly_that_no_daemon_is_running() {
    let dir = scratch_dir("daemon-none");
    let sock = dir.join("nobody.sock");
    for cmd in [
        &["status"][..],
        &["jobs"],
        &["estop"],
        &["cancel", "1"],
        &["watch", "--plain"],
    ] {
        let o = hopbench()
            .args(cmd)
            .arg("--socket")
            .arg(&sock)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{cmd:?}");
        assert!(
            stderr(&o).contains("no hopbench daemon is running"),
            "{cmd:?}: {}",
            stderr(&o)
        );
    }
    let o = run(&[
        "submit",
        "/nonexistent/campaign.toml",
        "--socket",
        sock.to_str().unwrap(),
    ]);
    assert!(
        stderr(&o).contains("/nonexistent/campaign.toml"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn the_socket_is_user_only_and_a_second_daemon_is_refused() {
    let dir = scratch_dir("daemon-socket");
    let d = Daemon::start(&dir, "mock");
    let mode = std::fs::metadata(&d.socket).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "socket mode {mode:o}");
    let second = hopbench()
        .args(["daemon", "--device", "mock", "--data"])
        .arg(dir.join("data2"))
        .arg("--socket")
        .arg(&d.socket)
        .output()
        .unwrap();
    assert!(!second.status.success());
    assert!(
        stderr(&second).contains("already owns the socket"),
        "{}",
        stderr(&second)
    );
    let st = d.client(&["status", "--json"]);
    assert!(st.status.success(), "{}", stderr(&st));
    let v: Value = serde_json::from_str(&stdout(&st)).unwrap();
    assert_eq!(v["pid"].as_u64().unwrap(), u64::from(d.child.id()));
    let bad = d.client(&["submit", "--omega", "300"]);
    assert!(stderr(&bad).contains("brake_time_s"), "{}", stderr(&bad));
    assert!(d.terminate().success());
}

#[test]
fn a_second_daemon_on_the_same_device_is_refused() {
    let dir = scratch_dir("daemon-device");
    let link = dir.join("hopbench-dev");
    let _mock = PtyMock::start(&link);
    let d = Daemon::start(&dir, link.to_str().unwrap());
    let second = hopbench()
        .args(["daemon", "--device", link.to_str().unwrap(), "--data"])
        .arg(dir.join("data2"))
        .arg("--socket")
        .arg(dir.join("second.sock"))
        .env_remove("XDG_RUNTIME_DIR")
        .output()
        .unwrap();
    assert!(!second.status.success());
    let msg = stderr(&second);
    assert!(
        msg.contains("already owns the device") && msg.contains("hopbench-dev"),
        "{msg}"
    );
    assert!(d.terminate().success());
}

#[test]
fn a_campaign_through_the_daemon_gives_the_results_of_campaign_run() {
    let dir = scratch_dir("daemon-campaign");
    let direct = dir.join("direct");
    let o = run(&[
        "campaign",
        "run",
        quick().to_str().unwrap(),
        "--device",
        "mock",
        "--out",
        direct.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));

    let d = Daemon::start(&dir, "mock");
    let sub = d.client(&["submit", quick().to_str().unwrap(), "--json"]);
    assert!(sub.status.success(), "{}", stderr(&sub));
    let job: Value = serde_json::from_str(&stdout(&sub)).unwrap();
    let id = job["id"].as_u64().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let state = loop {
        let j = d.client(&["jobs", "--json"]);
        let v: Value = serde_json::from_str(&stdout(&j)).unwrap();
        let s = v["jobs"][0]["state"].as_str().unwrap().to_string();
        if s != "queued" && s != "running" {
            break v["jobs"][0].clone();
        }
        assert!(Instant::now() < deadline, "the job did not finish: {v}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(state["state"], "done", "{state}");
    assert_eq!(state["progress"]["done"], state["progress"]["total"]);
    let via_daemon = dir.join("data/jobs").join(id.to_string());
    // The same experiments, attempts and outcomes, and the same landings to the bit:
    // a seeded mock is deterministic whatever the machine's load.
    let outcomes = |d: &Path| -> Vec<(String, u64, String)> {
        journal(d).into_iter().map(|e| (e.0, e.1, e.2)).collect()
    };
    assert_eq!(outcomes(&via_daemon), outcomes(&direct));
    let (a, b) = (replayed(&via_daemon), replayed(&direct));
    assert_eq!(a.len(), b.len());
    for ((ia, da), (ib, db)) in a.iter().zip(&b) {
        assert_eq!(ia, ib);
        assert_eq!(da, db, "{ia}: {da} m via the daemon, {db} m direct");
    }
    assert!(!journal(&direct).is_empty());
    assert!(
        d.terminate().success(),
        "SIGTERM ends the daemon with status 0"
    );
    // The queue survived the stop.
    let q = stored_queue(&dir);
    assert_eq!(q["jobs"][0]["state"], "done");
}

#[test]
fn an_unplug_mid_campaign_aborts_the_experiment_reconnects_and_goes_on() {
    let dir = scratch_dir("daemon-unplug");
    let link = dir.join("hopbench-dev");
    let mock = PtyMock::start_realtime(&link);
    let d = Daemon::start(&dir, link.to_str().unwrap());
    let id = d.submit_quick();
    d.wait_job(id, "progressed", |j| {
        j["progress"]["done"].as_u64() >= Some(1)
    });
    mock.unplug();
    let st = d.json(&["status", "--json"]);
    let _ = st; // the state right after the unplug may still be connected
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let st = d.json(&["status", "--json"]);
        if st["device"]["state"] == "disconnected" {
            assert!(st["device"]["last_error"].is_string(), "{st}");
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the unplug was never noticed: {st}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let _replugged = PtyMock::start_realtime(&link);
    let job = d.wait_job(id, "ended", |j| {
        j["state"] != "running" && j["state"] != "queued"
    });
    assert_eq!(job["state"], "done", "{job}");
    assert!(job["resumes"].as_u64().unwrap() >= 1, "{job}");
    let out = dir.join("data/jobs").join(id.to_string());
    let entries = journal(&out);
    assert!(
        entries.iter().any(|e| e.2 == "\"aborted\""),
        "the experiment in flight was aborted: {entries:?}"
    );
    // Every experiment of the plan was flown, as by a run without unplug.
    assert_eq!(ids(&entries), ids(&direct_quick(&dir)));
    let st = d.json(&["status", "--json"]);
    assert_eq!(st["device"]["state"], "connected");
    assert!(st["device"]["reconnects"].as_u64().unwrap() >= 1, "{st}");
    assert!(d.terminate().success());
}

#[test]
fn a_daemon_killed_mid_campaign_resumes_it_after_a_restart() {
    let dir = scratch_dir("daemon-kill");
    let link = dir.join("hopbench-dev");
    let _mock = PtyMock::start_realtime(&link);
    let mut d = Daemon::start(&dir, link.to_str().unwrap());
    let id = d.submit_quick();
    let out = dir.join("data/jobs").join(id.to_string());
    d.wait_job(id, "progressed", |j| {
        j["progress"]["done"].as_u64() >= Some(1)
    });
    d.child.kill().unwrap(); // SIGKILL
    d.child.wait().unwrap();
    drop(d);
    let before = journal_lines(&out);
    assert!(before.len() >= 2, "a header and at least one experiment");
    let q = stored_queue(&dir);
    assert_eq!(q["jobs"][0]["state"], "running", "killed while running");
    // As if the kill came in the middle of appending a record to the queue's log.
    let log = dir.join("data/queue.jsonl");
    let mut text = std::fs::read_to_string(&log).unwrap();
    text.push_str(r#"{"op":"job","job":{"id":1,"sta"#);
    std::fs::write(&log, text).unwrap();

    let mut d = Daemon::start(&dir, link.to_str().unwrap());
    let job = d.wait_job(id, "ended", |j| {
        j["state"] != "running" && j["state"] != "queued"
    });
    assert_eq!(job["state"], "done", "{job}");
    assert_eq!(job["resumes"], 1, "{job}");
    let after = journal_lines(&out);
    // Nothing finished before the kill was flown again or lost.
    assert_eq!(&after[..before.len()], &before[..]);
    assert_eq!(ids(&journal(&out)), ids(&direct_quick(&dir)));
    let mut err = d.child.stderr.take().unwrap();
    assert!(d.terminate().success());
    let mut warned = String::new();
    std::io::Read::read_to_string(&mut err, &mut warned).unwrap();
    assert!(
        warned.contains("queue.jsonl ended in a torn record (30 bytes"),
        "{warned}"
    );
    assert_eq!(stored_queue(&dir)["jobs"][0]["state"], "done");
}

#[test]
fn a_daemon_killed_mid_traverse_resumes_it_in_the_same_folder() {
    let dir = scratch_dir("daemon-kill-traverse");
    let link = dir.join("hopbench-dev");
    let _mock = PtyMock::start_realtime(&link);
    let mut d = Daemon::start(&dir, link.to_str().unwrap());
    let v = d.json(&[
        "submit",
        "--traverse",
        "300",
        "--max-hop",
        "40",
        "--slope",
        "0",
        "--json",
    ]);
    let id = v["id"].as_u64().unwrap();
    let out = dir.join("data/jobs").join(id.to_string());
    let deadline = Instant::now() + Duration::from_secs(60);
    while journal_lines(&out).len() < 2 {
        assert!(Instant::now() < deadline, "no hop was journaled");
        std::thread::sleep(Duration::from_millis(20));
    }
    d.child.kill().unwrap(); // SIGKILL
    d.child.wait().unwrap();
    drop(d);
    let before = journal_lines(&out);
    let first = std::fs::read(out.join("hop01.mcap")).unwrap();
    let q = stored_queue(&dir);
    assert_eq!(q["jobs"][0]["state"], "running", "killed while running");

    let d = Daemon::start(&dir, link.to_str().unwrap());
    let job = d.wait_job(id, "ended", |j| {
        j["state"] != "running" && j["state"] != "queued"
    });
    assert_eq!(job["state"], "done", "{job}");
    assert_eq!(job["resumes"], 1, "{job}");
    // Resumed in the same folder: nothing finished before the kill was flown again.
    let after = journal_lines(&out);
    assert!(
        after.len() > before.len(),
        "the traverse went on: {after:?}"
    );
    assert_eq!(&after[..before.len()], &before[..]);
    assert_eq!(std::fs::read(out.join("hop01.mcap")).unwrap(), first);
    let folders: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with("run"))
        .collect();
    assert!(folders.is_empty(), "flown again elsewhere: {folders:?}");
    let hops = job["result"]["hops"]
        .as_array()
        .expect("the traverse report");
    // One report per hop; the journal also holds the retries of a hop whose
    // samples the paced mock dropped.
    assert_eq!(hops.len(), ids(&journal(&out)).len(), "{job}");
    assert_eq!(hops[0]["resumed"], true, "{job}");
    assert!(d.terminate().success());
}

#[test]
fn a_subscriber_that_never_reads_does_not_slow_the_campaign() {
    let dir = scratch_dir("daemon-stuck");
    let link = dir.join("hopbench-dev");
    let _mock = PtyMock::start(&link);
    let d = Daemon::start(&dir, link.to_str().unwrap());
    let free = d.submit_quick();
    let free = d.wait_job(free, "ended", |j| {
        j["state"] == "done" || j["state"] == "failed"
    });
    assert_eq!(free["state"], "done", "{free}");

    // Subscribes, then never reads a byte.
    let mut stuck = std::os::unix::net::UnixStream::connect(&d.socket).unwrap();
    stuck.write_all(b"{\"op\":\"subscribe\"}\n").unwrap();
    let loaded = d.submit_quick();
    let loaded = d.wait_job(loaded, "ended", |j| {
        j["state"] == "done" || j["state"] == "failed"
    });
    assert_eq!(loaded["state"], "done", "{loaded}");
    let st = d.json(&["status", "--json"]);
    assert_eq!(st["live"]["subscribers"], 1, "{st}");
    assert!(
        st["live"]["dropped"].as_u64().unwrap() > 0,
        "the stuck subscriber lost messages instead of holding the bench: {st}"
    );
    assert_eq!(
        ids(&journal(
            &dir.join("data/jobs").join(loaded["id"].to_string())
        )),
        ids(&journal(
            &dir.join("data/jobs").join(free["id"].to_string())
        ))
    );
    drop(stuck);
    assert!(d.terminate().success());
}

#[test]
fn another_user_is_refused_by_the_socket_and_by_the_daemon() {
    // SAFETY: geteuid has no failure mode.
    if unsafe { geteuid() } != 0 {
        // The daemon's own check is tested for every user, with injected
        // credentials, in daemon/src/server/tests.rs; this end-to-end run also
        // covers the socket file's permissions and needs a second real user.
        eprintln!("skipped: needs root to run a client as another user");
        return;
    }
    let dir = scratch_dir("daemon-users");
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let d = Daemon::start(&dir, "mock");
    // The daemon tightened its socket's folder; opened again behind its back, the
    // socket's own mode and then the daemon's peer check are what refuse.
    let mode = std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o700, "socket folder mode {mode:o}");
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    let as_nobody = || {
        hopbench()
            .args(["status", "--socket"])
            .arg(&d.socket)
            .uid(65534)
            .gid(65534)
            .output()
            .expect("run a client as nobody")
    };
    let o = as_nobody();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("not allowed"), "{}", stderr(&o));
    // Even with the file opened up, the daemon checks who is calling.
    std::fs::set_permissions(&d.socket, std::fs::Permissions::from_mode(0o666)).unwrap();
    let o = as_nobody();
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("serves only its own user"),
        "{}",
        stderr(&o)
    );
    assert!(d.terminate().success());
}

extern "C" {
    fn geteuid() -> u32;
}

#[test]
fn cancel_and_emergency_stop_stop_the_motor_and_the_queue_goes_on() {
    let dir = scratch_dir("daemon-stop");
    let link = dir.join("hopbench-dev");
    let _mock = PtyMock::start_realtime(&link);
    let d = Daemon::start(&dir, link.to_str().unwrap());

    // Emergency stop mid-campaign: delivered, job aborted but kept, queue paused.
    let id = d.submit_quick();
    d.wait_job(id, "progressed", |j| {
        j["progress"]["done"].as_u64() >= Some(1)
    });
    let o = d.client(&["estop"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(
        text.contains("sent to the device") && text.contains(&format!("job {id} aborted")),
        "{text}"
    );
    let v = d.json(&["jobs", "--json"]);
    assert_eq!(v["paused"], true);
    assert_eq!(d.job(id)["state"], "running");
    let o = d.client(&["jobs", "--resume", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let job = d.wait_job(id, "ended", |j| {
        j["state"] != "running" && j["state"] != "queued"
    });
    assert_eq!(job["state"], "done", "{job}");
    let out = dir.join("data/jobs").join(id.to_string());
    let mut firsts: Vec<String> = journal(&out)
        .into_iter()
        .filter(|e| e.1 == 1)
        .map(|e| e.0)
        .collect();
    let n = firsts.len();
    firsts.dedup();
    assert_eq!(firsts.len(), n, "an experiment was flown twice");

    // Cancel a running campaign: it ends cancelled, and the next job runs normally.
    let id = d.submit_quick();
    d.wait_job(id, "started", |j| j["state"] == "running");
    let o = d.client(&["cancel", &id.to_string()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(d.job(id)["state"], "cancelled");
    let o = d.client(&["cancel", &id.to_string()]);
    assert!(stderr(&o).contains("already ended"), "{}", stderr(&o));
    let o = d.client(&["cancel", "999"]);
    assert!(stderr(&o).contains("no job 999"), "{}", stderr(&o));
    let v = d.json(&["submit", "--omega", "200", "--brake-time", "0.2", "--json"]);
    let brake = v["id"].as_u64().unwrap();
    let job = d.wait_job(brake, "ended", |j| {
        j["state"] != "running" && j["state"] != "queued"
    });
    assert_eq!(job["state"], "done", "{job}");
    assert_eq!(job["result"]["outcome"], "completed", "{job}");
    assert!(d.terminate().success());
}

#[test]
fn a_campaign_on_the_mock_sends_its_telemetry_to_the_live_feed() {
    let dir = scratch_dir("daemon-live-mock");
    let d = Daemon::start(&dir, "mock");
    let feed = std::os::unix::net::UnixStream::connect(&d.socket).unwrap();
    // Only a guard against a hang: the loop below ends on what it reads.
    feed.set_read_timeout(Some(Duration::from_secs(90)))
        .unwrap();
    (&feed).write_all(b"{\"op\":\"subscribe\"}\n").unwrap();
    let mut lines = BufReader::new(feed.try_clone().unwrap()).lines();
    let hello: Value = serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap();
    assert_eq!(hello["reply"], "subscribed", "{hello}");
    let id = d.submit_quick();
    // The idle mock sends no telemetry: braking samples come from the campaign's.
    let braking = loop {
        let line = lines.next().expect("the feed went on").expect("a line");
        let v: Value = serde_json::from_str(&line).unwrap();
        if v["topic"] == "/telemetry" && v["message"]["phase"] == "brake" {
            break v;
        }
    };
    assert!(
        braking["message"]["time_us"].as_u64().is_some(),
        "{braking}"
    );
    drop(lines);
    drop(feed);
    let job = d.wait_job(id, "ended", |j| {
        j["state"] != "running" && j["state"] != "queued"
    });
    assert_eq!(job["state"], "done", "{job}");
    assert!(d.terminate().success());
}

/// Sends raw request lines on one connection to the daemon's socket; each reply as
/// JSON.
fn ask_raw(socket: &Path, lines: &[&[u8]]) -> Vec<Value> {
    let stream = std::os::unix::net::UnixStream::connect(socket).unwrap();
    let mut reader = BufReader::new(stream.try_clone().unwrap());
    let mut w = stream;
    lines
        .iter()
        .map(|line| {
            w.write_all(line).unwrap();
            w.write_all(b"\n").unwrap();
            let mut reply = String::new();
            reader.read_line(&mut reply).unwrap();
            serde_json::from_str(&reply).unwrap_or_else(|e| panic!("{e}: {reply:?}"))
        })
        .collect()
}

#[test]
fn jobs_are_checked_at_submission_and_a_stored_one_failing_them_fails_at_start_up() {
    let dir = scratch_dir("daemon-checks");
    let data = dir.join("data");
    std::fs::create_dir_all(&data).unwrap();
    // The queue of an earlier daemon, killed while running a brake no device can fly
    // (accepted by an older version): it must not be run again.
    let queue = serde_json::json!({
        "next_id": 2,
        "paused": false,
        "jobs": [{
            "id": 1,
            "spec": {"kind": "brake", "omega_rad_s": 1e9, "brake_time_s": 0.2,
                     "slope_deg": null, "distance_m": null},
            "state": "running",
            "progress": {"done": 0, "total": 1},
            "submitted_unix_s": 1, "started_unix_s": 1, "finished_unix_s": null,
            "resumes": 0, "out_dir": data.join("jobs/1"), "error": null, "result": null
        }]
    });
    std::fs::write(data.join("queue.json"), queue.to_string()).unwrap();
    // The socket's folder is open to everyone: the daemon tightens it.
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
    let d = Daemon::start(&dir, "mock");
    let mode = std::fs::metadata(&dir).unwrap().permissions().mode() & 0o7777;
    assert_eq!(mode, 0o700, "socket folder mode {mode:o}");
    let j = d.wait_job(1, "failed", |j| j["state"] == "failed");
    let e = j["error"].as_str().unwrap();
    assert!(
        e.starts_with("refused at start-up: ") && e.contains("above what the motor reaches"),
        "{e}"
    );
    assert!(!data.join("jobs/1/brake.mcap").exists(), "never flown");

    let distances: Vec<String> = (1..=10_000).map(|d| d.to_string()).collect();
    let huge = format!(
        "name = \"huge\"\nslopes_deg = [{}]\ndistances_m = [{}]\nrepetitions = 10000\n",
        (0..=60_000)
            .map(|i| format!("{}", i as f64 / 1000.0 - 30.0))
            .collect::<Vec<_>>()
            .join(","),
        distances.join(",")
    );
    let campaign = serde_json::json!({"op": "submit", "job": {
        "kind": "campaign", "path": "/lab/huge.toml", "toml": huge}})
    .to_string();
    let brake = |w: f64, t: f64| {
        format!(
            r#"{{"op":"submit","job":{{"kind":"brake","omega_rad_s":{w:e},"brake_time_s":{t:e},"slope_deg":null,"distance_m":null}}}}"#
        )
    };
    let traverse = |d: &str, hop: &str| {
        format!(
            r#"{{"op":"submit","job":{{"kind":"traverse","distance_m":{d},"tolerance_m":5.0,"slope_deg":0.0,"max_hop_m":{hop}}}}}"#
        )
    };
    let cases: Vec<(String, &str)> = vec![
        (traverse("1e12", "null"), "more than the 1000"),
        (traverse("385.0", "1e-9"), "traverse"),
        (brake(1e9, 0.2), "above what the motor reaches"),
        (brake(300.0, 1e9), "brake time"),
        (
            campaign,
            "60001 slopes x 10000 distances x 10000 repetitions",
        ),
    ];
    let lines: Vec<&[u8]> = cases.iter().map(|(l, _)| l.as_bytes()).collect();
    for (reply, (_, expect)) in ask_raw(&d.socket, &lines).iter().zip(&cases) {
        assert_eq!(reply["code"], "invalid_job", "{reply}");
        let msg = reply["message"].as_str().unwrap();
        assert!(msg.contains(expect), "{expect}: {msg}");
    }
    // Nothing was queued: only the job failed at start-up.
    let jobs = d.json(&["jobs", "--json"]);
    assert_eq!(jobs["jobs"].as_array().unwrap().len(), 1, "{jobs}");

    // Unknown fields and a line that is not UTF-8 are answered on a connection that
    // goes on serving.
    let replies = ask_raw(
        &d.socket,
        &[
            br#"{"op":"status","x":1}"#,
            b"{\"op\":\"jobs\xfe\"}",
            br#"{"op":"status"}"#,
        ],
    );
    assert_eq!(replies[0]["code"], "bad_request", "{}", replies[0]);
    assert!(
        replies[0]["message"].as_str().unwrap().contains("`x`"),
        "{}",
        replies[0]
    );
    assert_eq!(replies[1]["code"], "bad_request", "{}", replies[1]);
    assert!(
        replies[1]["message"]
            .as_str()
            .unwrap()
            .contains("not UTF-8"),
        "{}",
        replies[1]
    );
    assert_eq!(replies[2]["reply"], "status", "{}", replies[2]);

    // `hopbench status | head -1` once head has gone: a quiet end.
    let o =
        crate::model::with_closed_stdout(hopbench().args(["status", "--socket"]).arg(&d.socket));
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(stderr(&o).is_empty(), "{}", stderr(&o));
}

/// The queue as its log in the data folder stores it: `{"jobs": [...]}`, each job as
/// its latest record says, in id order.
fn stored_queue(dir: &std::path::Path) -> Value {
    let text = std::fs::read_to_string(dir.join("data/queue.jsonl")).unwrap();
    let mut jobs = std::collections::BTreeMap::new();
    for line in text.lines() {
        let r: Value = serde_json::from_str(line).unwrap();
        if r["op"] == "job" {
            jobs.insert(r["job"]["id"].as_u64().unwrap(), r["job"].clone());
        }
    }
    serde_json::json!({ "jobs": jobs.into_values().collect::<Vec<_>>() })
}
