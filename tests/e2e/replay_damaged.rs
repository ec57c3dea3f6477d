//! `hopbench replay` on a folder with damaged and unreadable recordings: the readable
//! ones are scored, each problem is named, and the exit status says some file could
//! not be read.
use hopbench_recording::synthetic::{write_recording, SyntheticExperiment};

use crate::common::{run, scratch_dir, stderr, stdout};

#[test]
fn replay_of_a_folder_scores_every_readable_file_and_exits_3_naming_the_others() {
    let dir = scratch_dir("replay-damaged");
    let exps = [SyntheticExperiment::new("good_1", 20.0, 50.0, 256.67, 0.80)];
    write_recording(&dir.join("a-good.mcap"), &exps, 64 * 1024).expect("recording");
    std::fs::write(dir.join("b-empty.mcap"), b"").unwrap();
    std::fs::write(dir.join("c-text.mcap"), b"speed,current\n").unwrap();
    let out = run(&["replay", dir.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    let table = stdout(&out);
    assert!(table.contains("good_1"), "{table}");
    assert!(table.contains("1 scored"), "{table}");
    let err = stderr(&out);
    for name in ["b-empty.mcap", "c-text.mcap"] {
        assert!(
            err.lines()
                .any(|l| l.contains(name) && l.contains("is not an MCAP file")),
            "{err}"
        );
    }
    assert!(err.contains("2 of 3 recordings could not be read"), "{err}");
    // The good file alone reads cleanly.
    let out = run(&["replay", dir.join("a-good.mcap").to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let _ = std::fs::remove_dir_all(&dir);
}
