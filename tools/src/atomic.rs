//! Atomic file output: write to a temporary file in the destination's directory, then rename.
//!
//! Every output of the `autoscaler` CLI goes through [`write_atomic`], so an error or a crash
//! part-way leaves either the old file or no file, never a truncated one (a crash can leave a
//! `.autoscaler-*.tmp` file beside it).
//!
//! [`PAUSE_ENV`] is a test hook: `tools/tests/cli_atomic.rs` kills the CLI while it is paused
//! in the middle of writing each kind of output and checks that the old file is intact.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::Path;

/// When this variable names the file being written, [`write_atomic`] stops after writing the
/// temporary file and before renaming it, says so on stderr
/// (`autoscaler-test: paused writing PATH`) and sleeps until it is killed.
pub const PAUSE_ENV: &str = "AUTOSCALER_TEST_PAUSE_WRITE";

/// Writes `path` atomically: `fill` writes the whole content into a buffered temporary file in
/// the same directory, which is flushed, synced and renamed over `path` only if `fill` succeeds.
///
/// # Errors
/// Any I/O error from creating the temporary file, from `fill`, from flushing or from the rename.
/// On error the temporary file is removed and `path` is untouched.
pub fn write_atomic<F>(path: &Path, fill: F) -> io::Result<()>
where
    F: FnOnce(&mut BufWriter<&mut File>) -> io::Result<()>,
{
    let dir = match path.parent() {
        Some(parent) if !parent.as_os_str().is_empty() => parent,
        _ => Path::new("."),
    };
    let mut builder = tempfile::Builder::new();
    builder.prefix(".autoscaler-").suffix(".tmp");
    // A temporary file is private (0600) by default; the output is an ordinary file, so it
    // gets the mode a plain `File::create` would (0666 less the umask).
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let mut temp = builder.tempfile_in(dir)?;
    {
        let mut writer = BufWriter::new(temp.as_file_mut());
        fill(&mut writer)?;
        writer.flush()?;
    }
    if std::env::var_os(PAUSE_ENV).is_some_and(|p| Path::new(&p) == path) {
        eprintln!("autoscaler-test: paused writing {}", path.display());
        loop {
            std::thread::sleep(std::time::Duration::from_secs(1));
        }
    }
    temp.as_file().sync_all()?;
    temp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// Writes `bytes` to `path` atomically (see [`write_atomic`]).
///
/// # Errors
/// As [`write_atomic`].
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic(path, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_fill_leaves_no_file_and_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        let result = write_atomic(&target, |w| {
            w.write_all(b"partial")?;
            Err(io::Error::other("boom"))
        });
        assert!(result.is_err());
        assert!(!target.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn successful_write_replaces_existing_file() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        std::fs::write(&target, b"old content").unwrap();
        write_bytes_atomic(&target, b"new").unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
