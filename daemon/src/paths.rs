//! Where the daemon keeps things: the data folder, the socket and the lock files.
//!
//! The socket goes in `$XDG_RUNTIME_DIR/hopbench/` (a per-user tmpfs that only its
//! owner can enter) when that is set, otherwise in the data folder. Clients resolve
//! the same path the same way, so `hopbench status` finds a daemon started with the
//! same `--data` (or none) without being told where its socket is.

use std::fs;
use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// File name of the socket.
pub const SOCKET_NAME: &str = "daemon.sock";

/// Errors of resolving or creating the daemon's folders.
#[derive(Debug, thiserror::Error)]
pub enum PathError {
    /// Neither `--data`, `$XDG_DATA_HOME` nor `$HOME` gives a data folder.
    #[error("no data folder: pass --data DIR (neither XDG_DATA_HOME nor HOME is set)")]
    NoDataDir,
    /// The socket's folder belongs to another user: they could replace the socket.
    #[error(
        "the socket folder {path} belongs to uid {owner}, not to this user (uid {me}): \
         choose a folder of your own with --socket"
    )]
    ForeignSocketDir {
        /// The folder.
        path: PathBuf,
        /// Its owner.
        owner: u32,
        /// This process's user.
        me: u32,
    },
    /// The socket's folder could not be tightened to 0700.
    #[error("cannot make the socket folder {path} user-only (0700): {source}")]
    Tighten {
        /// The folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A folder could not be created.
    #[error("cannot create {path}: {source}")]
    Create {
        /// The folder.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

fn env_dir(name: &str) -> Option<PathBuf> {
    std::env::var_os(name)
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
}

/// The data folder: `--data`, else `$XDG_DATA_HOME/hopbench`, else
/// `~/.local/share/hopbench`.
pub fn data_dir(arg: Option<&Path>) -> Result<PathBuf, PathError> {
    if let Some(p) = arg {
        return Ok(p.to_path_buf());
    }
    if let Some(d) = env_dir("XDG_DATA_HOME") {
        return Ok(d.join("hopbench"));
    }
    env_dir("HOME")
        .map(|h| h.join(".local/share/hopbench"))
        .ok_or(PathError::NoDataDir)
}

/// The per-user runtime folder `$XDG_RUNTIME_DIR/hopbench`, if the variable is set.
pub fn runtime_dir() -> Option<PathBuf> {
    env_dir("XDG_RUNTIME_DIR").map(|d| d.join("hopbench"))
}

/// The socket: `--socket`, else `$XDG_RUNTIME_DIR/hopbench/daemon.sock`, else
/// `DATA/daemon.sock`.
pub fn socket_path(arg: Option<&Path>, data_dir: &Path) -> PathBuf {
    if let Some(p) = arg {
        return p.to_path_buf();
    }
    runtime_dir()
        .unwrap_or_else(|| data_dir.to_path_buf())
        .join(SOCKET_NAME)
}

/// Folder for device lock files, shared by every daemon of this user: the runtime
/// folder, else `/tmp/hopbench-UID`.
pub fn lock_dir() -> PathBuf {
    runtime_dir().unwrap_or_else(|| {
        // SAFETY: getuid has no failure mode and touches no memory.
        let uid = unsafe { libc::getuid() };
        std::env::temp_dir().join(format!("hopbench-{uid}"))
    })
}

/// Creates `path` (and parents) if missing; a folder it creates is user-only (0700).
pub fn ensure_private_dir(path: &Path) -> Result<(), PathError> {
    if path.is_dir() {
        return Ok(());
    }
    fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(path)
        .and_then(|_| fs::set_permissions(path, fs::Permissions::from_mode(0o700)))
        .map_err(|source| PathError::Create {
            path: path.to_path_buf(),
            source,
        })
}

/// Makes `path` fit to hold the socket: created user-only (0700) if missing; an
/// existing folder of this user that others may enter (any group or other bit, e.g.
/// 0777) is tightened to 0700, and one of another user is refused, since its owner
/// could replace the socket. Returns the mode it had when it was tightened.
pub fn ensure_socket_dir(path: &Path) -> Result<Option<u32>, PathError> {
    if !path.is_dir() {
        return ensure_private_dir(path).map(|()| None);
    }
    let create = |source| PathError::Create {
        path: path.to_path_buf(),
        source,
    };
    let meta = fs::metadata(path).map_err(create)?;
    // SAFETY: geteuid has no failure mode and touches no memory.
    let me = unsafe { libc::geteuid() };
    if meta.uid() != me {
        return Err(PathError::ForeignSocketDir {
            path: path.to_path_buf(),
            owner: meta.uid(),
            me,
        });
    }
    let mode = meta.permissions().mode() & 0o7777;
    if mode & 0o077 == 0 {
        return Ok(None);
    }
    fs::set_permissions(path, fs::Permissions::from_mode(0o700)).map_err(|source| {
        PathError::Tighten {
            path: path.to_path_buf(),
            source,
        }
    })?;
    Ok(Some(mode))
}

/// A file name safe for any device name (`/dev/ttyACM0` → `dev_ttyACM0`).
pub fn lock_name(device_key: &str) -> String {
    let s: String = device_key
        .trim_start_matches('/')
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect();
    format!("device-{s}.lock")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn explicit_paths_win() {
        assert_eq!(
            data_dir(Some(Path::new("/d"))).unwrap(),
            PathBuf::from("/d")
        );
        assert_eq!(
            socket_path(Some(Path::new("/s.sock")), Path::new("/d")),
            PathBuf::from("/s.sock")
        );
    }

    #[test]
    fn device_lock_names_are_plain_file_names() {
        assert_eq!(lock_name("/dev/ttyACM0"), "device-dev_ttyACM0.lock");
        assert_eq!(
            lock_name("usb-2341:804e-ABC 1"),
            "device-usb-2341_804e-ABC_1.lock"
        );
    }

    #[test]
    fn a_wide_socket_folder_is_tightened_and_a_foreign_one_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("run");
        fs::create_dir(&p).unwrap();
        fs::set_permissions(&p, fs::Permissions::from_mode(0o777)).unwrap();
        assert_eq!(ensure_socket_dir(&p).unwrap(), Some(0o777));
        let mode = fs::metadata(&p).unwrap().permissions().mode() & 0o7777;
        assert_eq!(mode, 0o700);
        // Already user-only: left as it is.
        assert_eq!(ensure_socket_dir(&p).unwrap(), None);
        // Missing: created user-only.
        let q = dir.path().join("new/run");
        assert_eq!(ensure_socket_dir(&q).unwrap(), None);
        assert_eq!(
            fs::metadata(&q).unwrap().permissions().mode() & 0o777,
            0o700
        );
        // A folder of another user: one given away when the test runs as root,
        // else root's /.
        // SAFETY: geteuid has no failure mode.
        let (theirs, owner) = if unsafe { libc::geteuid() } == 0 {
            let t = dir.path().join("theirs");
            fs::create_dir(&t).unwrap();
            std::os::unix::fs::chown(&t, Some(65534), None).unwrap();
            (t, 65534)
        } else {
            (PathBuf::from("/"), 0)
        };
        let e = ensure_socket_dir(&theirs).unwrap_err().to_string();
        assert!(
            e.contains(&format!("belongs to uid {owner}")) && e.contains("--socket"),
            "{e}"
        );
    }

    #[test]
    fn created_folders_are_user_only() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a/b");
        ensure_private_dir(&p).unwrap();
        let mode = fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o700);
    }
}
