//! The one path every file the program writes goes through.
//!
//! A write first *claims* its target: the target must be absent or a regular file (never a
//! link, folder, device or pipe), and an existing file is replaced only where the caller owns it
//! ([`Overwrite::Replace`]: `--force`, or a file of the caller's own run). The claim is a
//! temporary file `.NAME.offsafe-tmp` beside the target, held under an exclusive advisory lock
//! for as long as the claim lives: a second writer of the same path is refused while the first
//! works, so two processes cannot both report that they wrote it. Committing writes the bytes
//! to the temporary file, syncs it and renames it over the target, so a reader sees the old file
//! or the new one, never a part. A claim dropped without a commit (an error, a full disk)
//! removes its temporary file; one left by a killed process is found, reused and removed by the
//! next claim of the same target.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use sha2::Digest;

use crate::error::{Error, Result};

/// What a claim does with an existing regular file at its target.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Overwrite {
    /// An existing file is an error (a user-named output without `--force`).
    Refuse,
    /// An existing regular file is replaced (`--force`, or a file the caller's run owns).
    Replace,
}

impl Overwrite {
    /// `Replace` with `--force`, else `Refuse`.
    pub fn forced(force: bool) -> Self {
        if force { Self::Replace } else { Self::Refuse }
    }
}

fn write_error(path: &Path, source: std::io::Error) -> Error {
    Error::Write { path: path.display().to_string(), source }
}

/// Refuses a target that is a link or not a regular file, and an existing one unless `overwrite`.
pub fn check_target(path: &Path, overwrite: Overwrite) -> Result<()> {
    match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(write_error(path, e)),
        Ok(m) if m.file_type().is_symlink() => Err(Error::Invalid(format!(
            "{} is a symbolic link: offsafe does not write through links; give the path it points to, or remove the link",
            path.display()
        ))),
        Ok(m) if !m.is_file() => Err(Error::Invalid(format!(
            "{} exists and is not a regular file (a folder, device or pipe): refusing to replace it",
            path.display()
        ))),
        Ok(_) if overwrite == Overwrite::Refuse => {
            Err(Error::Invalid(format!("{} already exists: pass --force to replace it", path.display())))
        }
        Ok(_) => Ok(()),
    }
}

/// The temporary file a claim of `path` holds.
pub fn temporary_path(path: &Path) -> PathBuf {
    let name = path.file_name().map_or_else(|| "output".into(), |n| n.to_string_lossy().to_string());
    path.with_file_name(format!(".{name}.offsafe-tmp"))
}

/// A target claimed for writing; see the module documentation.
pub struct Claim {
    target: PathBuf,
    temporary: PathBuf,
    overwrite: Overwrite,
    /// The locked temporary file; `None` once committed.
    file: Option<File>,
}

impl Claim {
    pub fn new(path: &Path, overwrite: Overwrite) -> Result<Self> {
        Self::try_new(path, overwrite)?.ok_or_else(|| {
            Error::Invalid(format!(
                "another process is writing {} (it holds {}): wait for it to finish",
                path.display(),
                temporary_path(path).display()
            ))
        })
    }

    /// [`Self::new`], or None while another process holds the claim.
    fn try_new(path: &Path, overwrite: Overwrite) -> Result<Option<Self>> {
        check_target(path, overwrite)?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| write_error(dir, e))?;
        }
        let temporary = temporary_path(path);
        loop {
            if std::fs::symlink_metadata(&temporary).is_ok_and(|m| !m.is_file()) {
                return Err(Error::Invalid(format!(
                    "{} exists and is not a regular file: remove it to write {}",
                    temporary.display(),
                    path.display()
                )));
            }
            let file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&temporary)
                .map_err(|e| write_error(&temporary, e))?;
            match file.try_lock() {
                Ok(()) => {}
                Err(std::fs::TryLockError::WouldBlock) => return Ok(None),
                Err(std::fs::TryLockError::Error(e)) => return Err(write_error(&temporary, e)),
            }
            // Its previous holder may have renamed or removed the file between our open and
            // our lock: then the lock is on a file that is no longer the claim, so open again.
            if same_file(&file, &temporary) {
                // What a killed writer left is ours now: start it afresh.
                file.set_len(0).map_err(|e| write_error(&temporary, e))?;
                return Ok(Some(Self { target: path.to_path_buf(), temporary, overwrite, file: Some(file) }));
            }
        }
    }

    pub fn path(&self) -> &Path {
        &self.target
    }

    /// Writes `bytes` to the target atomically and gives up the claim.
    pub fn commit(mut self, bytes: &[u8]) -> Result<()> {
        let file = self.file.as_mut().expect("a claim commits once");
        file.write_all(bytes).and_then(|()| file.sync_all()).map_err(|e| write_error(&self.temporary, e))?;
        // The target may have changed since the claim (another program, a `--force` writer).
        check_target(&self.target, self.overwrite)?;
        std::fs::rename(&self.temporary, &self.target).map_err(|e| write_error(&self.target, e))?;
        if let Some(dir) = self.target.parent().filter(|d| !d.as_os_str().is_empty()) {
            // The rename is durable once the folder is synced; a folder that cannot be opened
            // for it (some file systems) keeps the rename as the OS does.
            let _ = File::open(dir).and_then(|d| d.sync_all());
        }
        // Released only now, after the rename, so no second claim sees a half-written target.
        self.file = None;
        Ok(())
    }
}

impl Drop for Claim {
    fn drop(&mut self) {
        if self.file.is_some() {
            // Removed while still locked, so a waiting claim re-opens a fresh file.
            let _ = std::fs::remove_file(&self.temporary);
        }
    }
}

#[cfg(unix)]
fn same_file(file: &File, path: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (file.metadata(), std::fs::symlink_metadata(path)) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

#[cfg(not(unix))]
fn same_file(_file: &File, path: &Path) -> bool {
    path.is_file()
}

/// Writes `bytes` to `path` through a claim.
pub fn write(path: &Path, bytes: &[u8], overwrite: Overwrite) -> Result<()> {
    Claim::new(path, overwrite)?.commit(bytes)
}

/// Makes `path` hold `bytes` where several processes may write the same file at once (the
/// tasks of a job array, each writing the benchmark file they share): a file that already holds
/// them is left as it is, and a claim another process holds is waited for (up to `patience`)
/// rather than refused.
pub fn write_shared(path: &Path, bytes: &[u8], patience: std::time::Duration) -> Result<()> {
    let start = std::time::Instant::now();
    loop {
        if std::fs::read(path).ok().as_deref() == Some(bytes) {
            return Ok(());
        }
        if let Some(claim) = Claim::try_new(path, Overwrite::Replace)? {
            return claim.commit(bytes);
        }
        if start.elapsed() >= patience {
            return Claim::new(path, Overwrite::Replace)?.commit(bytes);
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// `<path>.sha256`: the manifest beside a file.
pub fn manifest_path(path: &Path) -> PathBuf {
    let mut p = path.as_os_str().to_owned();
    p.push(".sha256");
    PathBuf::from(p)
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    crate::envs::registry::hex(&sha2::Sha256::digest(bytes))
}

/// A file and its `.sha256` manifest claimed together (both refused or both taken).
pub struct ManifestClaim {
    file: Claim,
    manifest: Claim,
}

impl ManifestClaim {
    pub fn new(path: &Path, overwrite: Overwrite) -> Result<Self> {
        let file = Claim::new(path, overwrite)?;
        let manifest = Claim::new(&manifest_path(path), overwrite)?;
        Ok(Self { file, manifest })
    }

    /// Writes the file, then its manifest; returns the SHA-256 (hex).
    pub fn commit(self, bytes: &[u8]) -> Result<String> {
        let digest = sha256_hex(bytes);
        let name = self.file.path().file_name().map_or_else(|| "file".into(), |n| n.to_string_lossy().to_string());
        self.file.commit(bytes)?;
        self.manifest.commit(format!("{digest}  {name}\n").as_bytes())?;
        Ok(digest)
    }
}

/// Writes `bytes` to `path` and its `.sha256` manifest; returns the SHA-256 (hex).
pub fn write_with_manifest(path: &Path, bytes: &[u8], overwrite: Overwrite) -> Result<String> {
    ManifestClaim::new(path, overwrite)?.commit(bytes)
}
