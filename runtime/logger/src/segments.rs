//! The recording's file in segments: a [`LogSink`] that writes one Rerun file at a time and,
//! when asked, finishes it and goes on in the next (`<stem>.2.rrd`, `<stem>.3.rrd`, …:
//! [`rrd_segment_path`]).
//!
//! Why: Rerun's file writer keeps an index entry of every chunk it wrote (the file's footer,
//! written when the file is finished) in memory. The logger sends a chunk per scalar per
//! batch, some 180 a second, and an entry costs about 1.3 kB: a single file grew the logger
//! by 16 to 18 MB a minute, about 1 GB an hour (docs/benchmarks.md, the soak). A segment is
//! finished, its footer written and its index freed, every `run.logger_segment_s`.
//!
//! Each segment is a complete recording file on its own: it starts with the recording's
//! header (`SetStoreInfo`) and the blueprint, replayed by this sink from what it saw first,
//! and the logger logs the static scene and the live parameters' values again
//! ([`crate::Logger::new_segment`]). All segments carry the same recording id, so the viewer
//! given several of them shows one recording.
//!
//! Written here because Rerun has no such sink: its [`FileSink`] writes one file, and
//! swapping the recording's whole sink would also drop the viewer's connection.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use rerun::log::LogMsg;
use rerun::sink::{FileSink, LogSink, SinkFlushError};
use valhil_core::supervisor::summary::rrd_segment_path;

use crate::LoggerError;

/// The segmented file: the sink side (given to the recording) and the logger's side
/// ([`Segments`]) share it.
struct Shared {
    state: Mutex<State>,
}

struct State {
    /// The first segment's path; the others are named from it.
    rrd: PathBuf,
    /// The segment being written (from 1).
    n: u32,
    /// Its writer; `None` once finished.
    file: Option<FileSink>,
    /// What a new segment starts with: the stores' headers and the blueprint, as first sent.
    header: Vec<LogMsg>,
    /// Writers of finished segments still writing their footer.
    finishing: Vec<JoinHandle<()>>,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// The sink the recording writes through: the current segment's [`FileSink`].
pub(crate) struct SegmentedFile {
    shared: Arc<Shared>,
}

/// The logger's handle on the segmented file: starts the next segment, names them.
#[derive(Clone)]
pub(crate) struct Segments {
    shared: Arc<Shared>,
}

/// Opens the first segment at `rrd` (its folder must exist). Later segments a previous
/// recording of the same name left (`<stem>.2.rrd`, …) are removed: they would be read as
/// part of this one.
pub(crate) fn create(rrd: &Path) -> Result<(SegmentedFile, Segments), LoggerError> {
    let file = FileSink::new(rrd)
        .map_err(|e| LoggerError::Recording(format!("{}: {e}", rrd.display())))?;
    for stale in later_segments(rrd) {
        let _ = std::fs::remove_file(stale);
    }
    let shared = Arc::new(Shared {
        state: Mutex::new(State {
            rrd: rrd.to_path_buf(),
            n: 1,
            file: Some(file),
            header: Vec::new(),
            finishing: Vec::new(),
        }),
    });
    Ok((
        SegmentedFile {
            shared: shared.clone(),
        },
        Segments { shared },
    ))
}

/// The files in `rrd`'s folder named as its later segments (`<stem>.<n>.rrd`, n >= 2).
fn later_segments(rrd: &Path) -> Vec<PathBuf> {
    let dir = match rrd.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            let Some(name) = p.file_name().and_then(|f| f.to_str()) else {
                return false;
            };
            name.split('.')
                .filter_map(|part| part.parse::<u32>().ok())
                .any(|n| n >= 2 && rrd_segment_path(rrd, n).file_name() == p.file_name())
        })
        .collect()
}

/// Whether `msg` belongs at the start of every segment: a store's header, or anything of the
/// blueprint (a few messages, sent once at the start).
fn is_header(msg: &LogMsg) -> bool {
    match msg {
        LogMsg::SetStoreInfo(_) | LogMsg::BlueprintActivationCommand(_) => true,
        LogMsg::ArrowMsg(store, _) => store.kind() == rerun::StoreKind::Blueprint,
    }
}

impl LogSink for SegmentedFile {
    fn send(&self, msg: LogMsg) {
        let mut st = self.shared.lock();
        if is_header(&msg) {
            st.header.push(msg.clone());
        }
        if let Some(file) = &st.file {
            file.send(msg);
        }
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), SinkFlushError> {
        let st = self.shared.lock();
        match &st.file {
            Some(file) => LogSink::flush_blocking(file, timeout),
            None => Err(SinkFlushError::failed(format!(
                "{}: the recording's file is finished",
                rrd_segment_path(&st.rrd, st.n).display()
            ))),
        }
    }

    fn defers_finalization_to_shutdown(&self) -> bool {
        true
    }
}

impl Drop for SegmentedFile {
    /// The recording is done with its sink: finishes the current segment (its footer) and
    /// waits for the earlier ones still finishing.
    fn drop(&mut self) {
        let (file, finishing) = {
            let mut st = self.shared.lock();
            (st.file.take(), std::mem::take(&mut st.finishing))
        };
        drop(file);
        for h in finishing {
            let _ = h.join();
        }
    }
}

impl Segments {
    /// Finishes the current segment, in a thread of its own (writing its footer takes a
    /// while), and goes on in the next one, which starts with the header and the blueprint.
    /// Returns the new segment's path. When the new file cannot be created, the current
    /// segment goes on and the error is returned: nothing is lost.
    pub(crate) fn next(&self) -> Result<PathBuf, LoggerError> {
        let (rrd, n) = {
            let st = self.shared.lock();
            (st.rrd.clone(), st.n + 1)
        };
        let path = rrd_segment_path(&rrd, n);
        let file = FileSink::new(&path)
            .map_err(|e| LoggerError::Recording(format!("{}: {e}", path.display())))?;
        let mut st = self.shared.lock();
        for msg in &st.header {
            file.send(msg.clone());
        }
        let old = st.file.replace(file);
        st.n = n;
        st.finishing.retain(|h| !h.is_finished());
        // Without a thread the closure, and the old writer with it, is dropped here: the
        // loop waits for the footer, and nothing is lost.
        if let Some(old) = old
            && let Ok(h) = std::thread::Builder::new()
                .name(format!("rrd-finish-{}", n - 1))
                .spawn(move || drop(old))
        {
            st.finishing.push(h);
        }
        Ok(path)
    }

    /// Every segment so far, the first one first.
    pub(crate) fn paths(&self) -> Vec<PathBuf> {
        let st = self.shared.lock();
        (1..=st.n).map(|n| rrd_segment_path(&st.rrd, n)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_segments_of_an_earlier_recording_are_removed() {
        let dir = std::env::temp_dir().join(format!("valhil-seg-stale-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rrd = dir.join("a.rrd");
        for n in 2..=3 {
            std::fs::write(rrd_segment_path(&rrd, n), b"old").unwrap();
        }
        // Not a segment of a.rrd: kept.
        std::fs::write(dir.join("a.5.rrd.bak"), b"other").unwrap();
        let (sink, segments) = create(&rrd).unwrap();
        assert!(!rrd_segment_path(&rrd, 2).exists());
        assert!(!rrd_segment_path(&rrd, 3).exists());
        assert!(dir.join("a.5.rrd.bak").exists());
        assert_eq!(segments.paths(), vec![rrd.clone()]);
        let second = segments.next().unwrap();
        assert_eq!(second, dir.join("a.2.rrd"));
        assert_eq!(segments.paths(), vec![rrd.clone(), second.clone()]);
        drop(sink);
        assert!(rrd.exists() && second.exists());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_segment_that_cannot_be_created_leaves_the_current_one() {
        let dir = std::env::temp_dir().join(format!("valhil-seg-fail-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rrd = dir.join("b.rrd");
        let (_sink, segments) = create(&rrd).unwrap();
        // A folder where the next segment's file would be.
        std::fs::create_dir_all(rrd_segment_path(&rrd, 2)).unwrap();
        let e = segments.next().unwrap_err().to_string();
        assert!(e.contains("b.2.rrd"), "{e}");
        assert_eq!(segments.paths(), vec![rrd.clone()]);
        std::fs::remove_dir_all(&dir).ok();
    }
}
