//! The built-in default models: the repository's tiny π0 and π0.5 checkpoints, compiled into
//! the binary by `build.rs`, so that `a4a-server serve` works from anywhere with no
//! configuration. Checkpoint loaders read directories, so the files are written to a private
//! temporary directory (mode 0700) that lives as long as the server.
//!
//! The directory is named `a4a-embedded-<pid>-<nanos>`: a server that was killed before it
//! could remove its own leaves one behind, and the next start removes those whose process is
//! gone (Linux, where `/proc` tells; elsewhere they stay).

use std::path::{Path, PathBuf};

type Files = &'static [(&'static str, &'static [u8])];

/// Name prefix of the directories written out.
const DIR_PREFIX: &str = "a4a-embedded-";

/// `(name, repository path, files)` of every embedded checkpoint.
const EMBEDDED: &[(&str, &str, Files)] = include!(concat!(env!("OUT_DIR"), "/embedded_models.rs"));

/// Names of the embedded models, in serving order.
pub fn names() -> Vec<&'static str> {
    EMBEDDED.iter().map(|(name, _, _)| *name).collect()
}

/// The embedded checkpoints written out to disk; the directory is removed on drop.
#[derive(Debug)]
pub struct Materialized {
    root: PathBuf,
    /// `(name, directory)` per model.
    pub models: Vec<(String, PathBuf)>,
}

impl Materialized {
    /// Writes every embedded checkpoint under a fresh directory in the system temp dir.
    pub fn create() -> std::io::Result<Self> {
        Self::create_in(&std::env::temp_dir())
    }

    /// Writes every embedded checkpoint under a fresh directory in `parent`, first removing
    /// the directories of earlier servers that no longer run.
    pub fn create_in(parent: &Path) -> std::io::Result<Self> {
        remove_stale(parent);
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        let root = parent.join(format!("{DIR_PREFIX}{}-{nanos}", std::process::id()));
        private_dir(&root)?;
        // Built first so that a failed write still removes what was written.
        let mut out = Materialized { root, models: Vec::with_capacity(EMBEDDED.len()) };
        for (name, _, files) in EMBEDDED {
            let dir = out.root.join(name);
            private_dir(&dir)?;
            for (file, bytes) in *files {
                std::fs::write(dir.join(file), bytes)?;
            }
            out.models.push((name.to_string(), dir));
        }
        Ok(out)
    }

    /// The directory holding the checkpoints.
    pub fn root(&self) -> &Path {
        &self.root
    }
}

impl Drop for Materialized {
    fn drop(&mut self) {
        if let Err(e) = std::fs::remove_dir_all(&self.root)
            && e.kind() != std::io::ErrorKind::NotFound
        {
            tracing::warn!(dir = %self.root.display(), error = %e, "cannot remove the embedded checkpoints");
        }
    }
}

/// Creates `dir` readable by its owner only (a fresh directory: fails if it exists).
fn private_dir(dir: &Path) -> std::io::Result<()> {
    let mut builder = std::fs::DirBuilder::new();
    #[cfg(unix)]
    std::os::unix::fs::DirBuilderExt::mode(&mut builder, 0o700);
    builder.create(dir)
}

/// The pid in a directory name this module wrote, if `name` is one.
fn pid_of(name: &str) -> Option<u32> {
    let (pid, nanos) = name.strip_prefix(DIR_PREFIX)?.split_once('-')?;
    nanos.parse::<u128>().ok()?;
    pid.parse().ok()
}

/// Removes the directories under `parent` left by servers that are gone: named by this
/// module, real directories (not links), owned by this user, of a pid without a process.
fn remove_stale(parent: &Path) {
    if !Path::new("/proc/self").is_dir() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    let me = std::process::id();
    for entry in entries.flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(pid_of) else {
            continue;
        };
        if pid == me || Path::new(&format!("/proc/{pid}")).exists() {
            continue;
        }
        let Ok(meta) = entry.path().symlink_metadata() else {
            continue;
        };
        if !meta.is_dir() || !owned_by_me(&meta) {
            continue;
        }
        match std::fs::remove_dir_all(entry.path()) {
            Ok(()) => {
                tracing::info!(dir = %entry.path().display(), pid, "removed the embedded checkpoints of a server that is gone")
            }
            Err(e) => {
                tracing::warn!(dir = %entry.path().display(), error = %e, "cannot remove stale embedded checkpoints")
            }
        }
    }
}

#[cfg(unix)]
fn owned_by_me(meta: &std::fs::Metadata) -> bool {
    use std::os::unix::fs::MetadataExt;
    // The owner of a file this process creates is its effective uid; std has no getuid.
    std::fs::metadata("/proc/self").is_ok_and(|me| me.uid() == meta.uid())
}

#[cfg(not(unix))]
fn owned_by_me(_: &std::fs::Metadata) -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_names_of_this_module_carry_a_pid() {
        assert_eq!(pid_of("a4a-embedded-123-456"), Some(123));
        assert_eq!(pid_of("a4a-embedded-123"), None);
        assert_eq!(pid_of("a4a-embedded-x-456"), None);
        assert_eq!(pid_of("a4a-embedded-123-45x"), None);
        assert_eq!(pid_of("other-123-456"), None);
    }
}
