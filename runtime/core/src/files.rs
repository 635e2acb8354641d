//! Files a run keeps in its run folder and rewrites while it runs.

use std::path::{Path, PathBuf};

/// Writes `text` to `path` through a temporary file (`path` + `.tmp`) renamed over it, so that
/// a reader sees the whole previous content or the whole new one, never a part.
///
/// ```
/// let dir = std::env::temp_dir().join(format!("valhil-doc-files-{}", std::process::id()));
/// std::fs::create_dir_all(&dir).unwrap();
/// let path = dir.join("x.toml");
/// valhil_core::files::write_replacing(&path, "a = 1\n").unwrap();
/// valhil_core::files::write_replacing(&path, "a = 2\n").unwrap();
/// assert_eq!(std::fs::read_to_string(&path).unwrap(), "a = 2\n");
/// # std::fs::remove_dir_all(&dir).unwrap();
/// ```
pub fn write_replacing(path: &Path, text: &str) -> std::io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}
