//! The bench daemon end to end: clients without a daemon, the socket's permissions,
//! one daemon per socket, a campaign through the daemon against `campaign run`, and a
//! controlled stop on SIGTERM.
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::common::{hopbench, run, scratch_dir, stderr, stdout};

/// A running daemon; killed when dropped.
struct Daemon {
    child: Child,
    socket: PathBuf,
}

impl Daemon {
    fn start(dir: &Path, device: &str) -> Daemon {
        let socket = dir.join("daemon.sock");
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

    fn client(&self, args: &[&str]) -> std::process::Output {
        hopbench()
            .args(args)
            .arg("--socket")
            .arg(&self.socket)
            .output()
            .expect("client runs")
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
    assert_eq!(journal(&via_daemon), journal(&direct));
    assert!(!journal(&direct).is_empty());
    assert!(
        d.terminate().success(),
        "SIGTERM ends the daemon with status 0"
    );
    // The queue survived the stop.
    let q: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("data/queue.json")).unwrap())
            .unwrap();
    assert_eq!(q["jobs"][0]["state"], "done");
}
