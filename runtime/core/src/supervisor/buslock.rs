//! One controller per CAN bus: `valhil run` takes an exclusive `flock(2)` on a lock file named
//! after its bus (`/tmp/valhil-bus-locks/<kind>-<name>.lock`) before any of its nodes starts,
//! and holds it until it exits. The kernel releases the lock when the holder dies, however it
//! dies (`kill -9` included), so a stale lock file never blocks the next run. The holder
//! writes `<prefix> <pid>` into the file, so a refused run can name the owner.
//!
//! ```
//! use valhil_core::supervisor::buslock::{BusLock, BusLockError};
//! let bus = format!("shm:doc-lock-{}", std::process::id());
//! let first = BusLock::acquire(&bus, "first").unwrap();
//! match BusLock::acquire(&bus, "second") {
//!     Err(BusLockError::Taken { owner, .. }) => {
//!         assert_eq!(owner, format!("first {}", std::process::id()))
//!     }
//!     other => panic!("{other:?}"),
//! }
//! drop(first);
//! assert!(BusLock::acquire(&bus, "third").is_ok());
//! ```

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use valhil_drivers::can::BusSpec;

/// Where the lock files live: a fixed folder (not `$TMPDIR`), so that every process on the
/// machine meets the same locks, as iceoryx2 keeps its own under `/tmp/iceoryx2`.
pub const LOCK_DIR: &str = "/tmp/valhil-bus-locks";

/// Why a bus could not be taken.
#[derive(Debug, thiserror::Error)]
pub enum BusLockError {
    /// Another process holds the bus.
    #[error(
        "the bus `{bus}` is taken by another run (prefix and pid: {owner}; lock {path}): give this run its own bus (--bus shm:<name>, or [run] bus), or stop that run first"
    )]
    Taken {
        /// The bus spec.
        bus: String,
        /// What the holder wrote: `<prefix> <pid>`.
        owner: String,
        /// The lock file.
        path: PathBuf,
    },
    /// The bus spec does not parse.
    #[error(transparent)]
    Spec(#[from] valhil_drivers::can::BusSpecError),
    /// The lock file could not be created or locked.
    #[error("bus lock {path}: {source}")]
    Io {
        /// The lock file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

/// A held bus lock; dropping it (or the process ending) releases it.
#[derive(Debug)]
pub struct BusLock {
    file: File,
    path: PathBuf,
}

/// The lock file of a bus: one per bus whatever the spelling (`socketcan:can0` and `can0`
/// share one).
///
/// ```
/// use valhil_core::supervisor::buslock::lock_path;
/// assert_eq!(
///     lock_path("shm:valhil").unwrap(),
///     std::path::Path::new("/tmp/valhil-bus-locks/shm-valhil.lock")
/// );
/// assert_eq!(
///     lock_path("can0").unwrap(),
///     std::path::Path::new("/tmp/valhil-bus-locks/can-can0.lock")
/// );
/// ```
pub fn lock_path(bus: &str) -> Result<PathBuf, BusLockError> {
    let name = match bus.parse::<BusSpec>()? {
        BusSpec::SocketCan(iface) => format!("can-{iface}"),
        BusSpec::Shm(name) => format!("shm-{name}"),
        BusSpec::Loopback(name) => format!(
            "loopback-{}",
            name.chars()
                .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
                .collect::<String>()
        ),
    };
    Ok(Path::new(LOCK_DIR).join(format!("{name}.lock")))
}

impl BusLock {
    /// Takes the bus `bus` for the run `prefix` (this process), or says who holds it.
    pub fn acquire(bus: &str, prefix: &str) -> Result<Self, BusLockError> {
        let path = lock_path(bus)?;
        let io = |source| BusLockError::Io {
            path: path.clone(),
            source,
        };
        std::fs::create_dir_all(LOCK_DIR).map_err(io)?;
        // Open for everyone on the machine: a run of another user on the same bus must meet
        // the same lock (the folder is world-writable with the sticky bit, as /tmp).
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(LOCK_DIR, std::fs::Permissions::from_mode(0o1777));
        }
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o666)
            .open(&path)
            .map_err(io)?;
        // SAFETY: flock(2) on a file descriptor this function owns; no memory is involved.
        let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if r != 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() != Some(libc::EWOULDBLOCK) {
                return Err(io(e));
            }
            let mut owner = String::new();
            let _ = file.read_to_string(&mut owner);
            let owner = owner.trim();
            return Err(BusLockError::Taken {
                bus: bus.to_string(),
                owner: if owner.is_empty() {
                    "unknown (the holder has not written them yet)".into()
                } else {
                    owner.to_string()
                },
                path,
            });
        }
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        writeln!(file, "{prefix} {}", std::process::id()).map_err(io)?;
        file.flush().map_err(io)?;
        Ok(Self { file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for BusLock {
    fn drop(&mut self) {
        // Empty the file so a reader never names a gone owner; the lock goes with the fd.
        let _ = self.file.set_len(0);
    }
}
