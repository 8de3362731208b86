//! Output-file helpers. Contract:
//!
//! - Every file the program writes goes through a temp file in the
//!   destination directory and a rename, so an interrupted run never leaves a
//!   half-written file (and a resumed run never mistakes one for a finished
//!   file). Temp files are named `.tmp-{target name}.{random}.tmp`.
//! - Only regular files are replaced. A target that exists and is a device,
//!   FIFO, socket or directory is refused with [`Error::NotRegular`].
//! - A symlink target is written *through*: the link stays and the file it
//!   points to (after following every link) is replaced atomically. A link
//!   that points to a non-regular file is refused like that file; a dangling
//!   link creates its target.
//! - [`OutputLock`] takes an exclusive advisory lock (`flock`) on a lock file
//!   beside an output, so a second process writing the same output refuses
//!   with [`Error::Locked`]. The OS drops the lock when the process dies, even
//!   by `kill -9`.
//! - Under that lock, [`remove_stale_temps`] and [`remove_stale_temps_of`]
//!   delete temp files an earlier, killed process left behind.
//! - A resumable output reuses work only under a manifest equal to the
//!   current one ([`read_manifest`]); [`differing`] names the keys that
//!   changed, as `key: stored -> now`.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The prefix and suffix of every temp file this module creates.
const TMP_PREFIX: &str = ".tmp-";
const TMP_SUFFIX: &str = ".tmp";
/// Symlink hops followed before giving up (as Linux's `ELOOP`).
const MAX_LINKS: usize = 40;

/// What kind of non-regular file sits at `path`, if any.
fn non_regular_kind(meta: &std::fs::Metadata) -> Option<&'static str> {
    let ft = meta.file_type();
    if ft.is_file() {
        return None;
    }
    if ft.is_dir() {
        return Some("a directory");
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_char_device() {
            return Some("a character device");
        }
        if ft.is_block_device() {
            return Some("a block device");
        }
        if ft.is_fifo() {
            return Some("a FIFO");
        }
        if ft.is_socket() {
            return Some("a socket");
        }
    }
    Some("not a regular file")
}

/// The file a write to `path` replaces: `path` itself, or the end of its
/// symlink chain. Errors if that file exists and is not a regular file.
pub fn write_target(path: &Path) -> Result<PathBuf> {
    let mut p = path.to_path_buf();
    for _ in 0..MAX_LINKS {
        let meta = match std::fs::symlink_metadata(&p) {
            Ok(m) => m,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(p),
            Err(e) => return Err(Error::io(&p, e)),
        };
        if meta.file_type().is_symlink() {
            let link = std::fs::read_link(&p).map_err(|e| Error::io(&p, e))?;
            p = match p.parent() {
                Some(d) if link.is_relative() => d.join(link),
                _ => link,
            };
            continue;
        }
        if let Some(kind) = non_regular_kind(&meta) {
            return Err(Error::NotRegular {
                path: path.to_path_buf(),
                kind: if p == path {
                    kind.to_string()
                } else {
                    format!("a symlink to {} ({kind})", p.display())
                },
            });
        }
        return Ok(p);
    }
    Err(Error::NotRegular {
        path: path.to_path_buf(),
        kind: format!("a chain of more than {MAX_LINKS} symlinks"),
    })
}

/// Writes whatever `fill` writes into `path` atomically, creating parent
/// directories; the file ends up readable like any other (0644).
pub fn write_atomic_with<F>(path: &Path, fill: F) -> Result<()>
where
    F: FnOnce(&mut dyn Write) -> std::io::Result<()>,
{
    let target = write_target(path)?;
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!("{TMP_PREFIX}{name}."))
        .suffix(TMP_SUFFIX)
        .tempfile_in(&dir)
        .map_err(|e| Error::io(&dir, e))?;
    {
        let mut w = std::io::BufWriter::new(tmp.as_file_mut());
        fill(&mut w).map_err(|e| Error::io(path, e))?;
        w.flush().map_err(|e| Error::io(path, e))?;
    }
    tmp.as_file().sync_all().map_err(|e| Error::io(path, e))?;
    set_readable(tmp.path())?;
    // The target may have become a non-regular file meanwhile; check again
    // right before the rename (rename never follows a symlink at `target`).
    write_target(&target)?;
    tmp.persist(&target).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
}

/// Temporary files are created private (0600); outputs should be readable
/// like any other file the user writes (0644).
fn set_readable(path: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o644))
            .map_err(|e| Error::io(path, e))?;
    }
    #[cfg(not(unix))]
    let _ = path;
    Ok(())
}

/// Whether `name` is a temp file of [`write_atomic_with`].
fn is_temp_name(name: &str) -> bool {
    name.starts_with(TMP_PREFIX) && name.ends_with(TMP_SUFFIX) && name.len() > 9
}

/// The entries of `dir`, or `None` when it does not exist (nothing to clean).
fn read_dir_if_exists(dir: &Path) -> Result<Option<std::fs::ReadDir>> {
    match std::fs::read_dir(dir) {
        Ok(e) => Ok(Some(e)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(dir, e)),
    }
}

/// Deletes every temp file of this module in `dir` and in its
/// subdirectories down to `depth` levels (symlinks are not followed);
/// returns how many. Call it only while holding the directory's
/// [`OutputLock`], so no live writer owns them. The depth keeps a careless
/// `--out` (a home directory) from being walked whole.
pub fn remove_stale_temps(dir: &Path, depth: usize) -> Result<usize> {
    let mut n = 0;
    let Some(entries) = read_dir_if_exists(dir)? else {
        return Ok(0);
    };
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let ft = entry.file_type().map_err(|e| Error::io(entry.path(), e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if ft.is_dir() {
            if depth > 0 {
                n += remove_stale_temps(&entry.path(), depth - 1)?;
            }
        } else if ft.is_file() && is_temp_name(&name) {
            std::fs::remove_file(entry.path()).map_err(|e| Error::io(entry.path(), e))?;
            n += 1;
        }
    }
    Ok(n)
}

/// Deletes the temp files left by interrupted writes of `file` (in its
/// directory); returns how many. Call it only under `file`'s lock.
pub fn remove_stale_temps_of(file: &Path) -> Result<usize> {
    let dir = match file.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let Some(name) = file.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return Ok(0);
    };
    let prefix = format!("{TMP_PREFIX}{name}.");
    let mut n = 0;
    let Some(entries) = read_dir_if_exists(dir)? else {
        return Ok(0);
    };
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let en = entry.file_name().to_string_lossy().into_owned();
        let is_file = entry.file_type().is_ok_and(|t| t.is_file());
        // `{prefix}{6 random chars}.tmp`: a longer rest would be another
        // file's temp whose name starts with this one's.
        if is_file
            && en.starts_with(&prefix)
            && en.ends_with(TMP_SUFFIX)
            && !en[prefix.len()..en.len() - TMP_SUFFIX.len()].contains('.')
        {
            std::fs::remove_file(entry.path()).map_err(|e| Error::io(entry.path(), e))?;
            n += 1;
        }
    }
    Ok(n)
}

/// Reads a regular file whole. Devices, FIFOs and directories are refused
/// (`/dev/zero` would never end), naming the file.
pub fn read_regular(path: &Path) -> Result<Vec<u8>> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if let Some(kind) = non_regular_kind(&meta) {
        return Err(Error::format(
            path,
            format!("is {kind}, not a regular file; give a file"),
        ));
    }
    std::fs::read(path).map_err(|e| Error::io(path, e))
}

/// [`read_regular`] as UTF-8 text.
pub fn read_text(path: &Path) -> Result<String> {
    String::from_utf8(read_regular(path)?)
        .map_err(|e| Error::format(path, format!("not UTF-8 text: {e}")))
}

/// The SHA-256 of `bytes`, as 64 lowercase hex digits: the content key of
/// inputs whose results are reused.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    let d = sha2::Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// `flock(LOCK_EX | LOCK_NB)`: `Ok(false)` when another open file holds it.
/// (std's `File::try_lock` needs Rust 1.89; the crate supports 1.80.)
#[cfg(unix)]
fn try_lock_exclusive(f: &File) -> std::io::Result<bool> {
    use std::os::unix::io::AsRawFd;
    // SAFETY: flock on a file descriptor this `File` owns and keeps open;
    // the lock goes away when the descriptor is closed.
    let r = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if r == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

#[cfg(not(unix))]
fn try_lock_exclusive(_f: &File) -> std::io::Result<bool> {
    Ok(true)
}

/// An exclusive lock on an output (a directory or a file), held until drop
/// or process exit.
#[derive(Debug)]
pub struct OutputLock {
    _file: File,
    path: PathBuf,
}

impl OutputLock {
    /// The lock file of an output directory: `{dir}/.spikingrtnh.lock`.
    pub fn dir_lock_path(dir: &Path) -> PathBuf {
        dir.join(".spikingrtnh.lock")
    }

    /// The lock file of an output file: `{file}.lock`.
    pub fn file_lock_path(file: &Path) -> PathBuf {
        let mut s = file.as_os_str().to_owned();
        s.push(".lock");
        PathBuf::from(s)
    }

    /// Locks output directory `dir` (creating it); refuses if another
    /// process holds the lock.
    pub fn dir(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        Self::acquire(&Self::dir_lock_path(dir), dir)
    }

    /// Locks output file `file` through `{file}.lock` (creating its
    /// directory); refuses if another process holds the lock.
    pub fn file(file: &Path) -> Result<Self> {
        if let Some(d) = file.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
        }
        Self::acquire(&Self::file_lock_path(file), file)
    }

    fn acquire(lock: &Path, output: &Path) -> Result<Self> {
        write_target(lock)?;
        let f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(lock)
            .map_err(|e| Error::io(lock, e))?;
        match try_lock_exclusive(&f) {
            Ok(true) => Ok(OutputLock {
                _file: f,
                path: lock.to_path_buf(),
            }),
            Ok(false) => Err(Error::Locked {
                path: output.to_path_buf(),
                lock: lock.to_path_buf(),
            }),
            Err(e) => Err(Error::io(lock, e)),
        }
    }

    /// The lock file held.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// The keys whose values differ between a stored manifest's `(key, value)`
/// table and the current one's, as `key: stored -> now`, in table order.
pub fn differing<const N: usize>(
    stored: [(&str, String); N],
    now: [(&str, String); N],
) -> Vec<String> {
    stored
        .into_iter()
        .zip(now)
        .filter(|((_, a), (_, b))| a != b)
        .map(|((k, a), (_, b))| format!("{k}: {a} -> {b}"))
        .collect()
}

/// The manifest stored at `path` (JSON), or `None` when there is none yet;
/// `what` names its kind in the error for a file that does not parse. Every
/// resumable output checks its manifest through this before reusing work.
pub fn read_manifest<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<Option<T>> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text).map(Some).map_err(|e| {
            Error::format(
                path,
                format!("not a {what} manifest ({e}); use another output directory or delete it"),
            )
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(Error::io(path, e)),
    }
}

#[cfg(test)]
mod tests {
    use super::differing;

    #[test]
    fn differing_lists_the_changed_keys_in_table_order() {
        let table = |seed: u64, weather: &str, steps: u64| {
            [
                ("seed", seed.to_string()),
                ("weather", weather.to_string()),
                ("steps", steps.to_string()),
            ]
        };
        assert!(differing(table(1, "fog", 3), table(1, "fog", 3)).is_empty());
        assert_eq!(
            differing(table(1, "fog", 3), table(2, "fog", 1)),
            ["seed: 1 -> 2", "steps: 3 -> 1"]
        );
    }
}
