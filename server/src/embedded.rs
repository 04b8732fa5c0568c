//! The built-in default models: the repository's tiny π0 and π0.5 checkpoints, compiled into
//! the binary by `build.rs`, so that `a4a-server serve` works from anywhere with no
//! configuration. Checkpoint loaders read directories, so the files are written to a private
//! temporary directory that lives as long as the server.

use std::path::{Path, PathBuf};

type Files = &'static [(&'static str, &'static [u8])];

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
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        let root = std::env::temp_dir().join(format!("a4a-embedded-{}-{nanos}", std::process::id()));
        // Built first so that a failed write still removes what was written.
        let mut out = Materialized { root, models: Vec::with_capacity(EMBEDDED.len()) };
        for (name, _, files) in EMBEDDED {
            let dir = out.root.join(name);
            std::fs::create_dir_all(&dir)?;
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
