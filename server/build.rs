//! Embeds the repository's tiny checkpoints (`fixtures/pi0/{pi0_tiny,pi05_tiny}`) into the
//! binary: `a4a-server serve` with no model configured serves them. A checkpoint directory
//! that does not exist is simply not embedded.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::{env, fs};

/// Embedded models: name and directory relative to the workspace root.
const EMBEDDED: &[(&str, &str)] = &[("pi0_tiny", "fixtures/pi0/pi0_tiny"), ("pi05_tiny", "fixtures/pi0/pi05_tiny")];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest = PathBuf::from(env::var("CARGO_MANIFEST_DIR")?);
    let root = manifest.parent().ok_or("server crate has no parent directory")?.to_path_buf();
    let mut code = String::from("&[\n");
    for (name, rel) in EMBEDDED {
        let dir = root.join(rel);
        watch(&dir);
        if !dir.is_dir() {
            continue;
        }
        let mut files: Vec<PathBuf> =
            fs::read_dir(&dir)?.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file()).collect();
        files.sort();
        writeln!(code, "    ({name:?}, {rel:?}, &[")?;
        for f in files {
            let file_name = f.file_name().and_then(|n| n.to_str()).ok_or("non-UTF-8 file name")?;
            println!("cargo:rerun-if-changed={}", f.display());
            writeln!(code, "        ({file_name:?}, include_bytes!({:?})),", f.display().to_string())?;
        }
        code.push_str("    ]),\n");
    }
    code.push_str("]\n");
    fs::write(PathBuf::from(env::var("OUT_DIR")?).join("embedded_models.rs"), code)?;
    Ok(())
}

/// Reruns when the directory changes; while it is missing, cargo reruns this script on every
/// build, which is cheap and picks the checkpoint up as soon as it appears.
fn watch(dir: &Path) {
    println!("cargo:rerun-if-changed={}", dir.display());
}
