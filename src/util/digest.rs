//! Content digests (SHA-256, hex) of files and folders: what a stage's skip key records of its
//! inputs, so a rerun skips only work whose inputs are byte for byte the same.

use anyhow::{Context, Result};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// Every file under `dir` (recursively), sorted by path relative to `dir`.
fn files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("reading {}", d.display()))? {
            let p = e?.path();
            if p.is_dir() {
                todo.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The digest of `dir`'s files and their relative paths, leaving out files named in `skip`
/// (a stage's own markers). A missing folder is an error naming it.
pub fn dir(dir: &Path, skip: &[&str]) -> Result<String> {
    let mut h = Sha256::new();
    for p in files(dir)? {
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if skip.contains(&name) {
            continue;
        }
        let rel = p
            .strip_prefix(dir)
            .unwrap_or(&p)
            .to_string_lossy()
            .into_owned();
        let read = || format!("reading {}", p.display());
        let mut file = std::fs::File::open(&p).with_context(read)?;
        let len = file.metadata().with_context(read)?.len();
        h.update((rel.len() as u64).to_le_bytes());
        h.update(rel.as_bytes());
        h.update(len.to_le_bytes());
        // streamed: a paper-size dataset is ~100 MB
        std::io::copy(&mut file, &mut h).with_context(read)?;
    }
    Ok(format!("{:x}", h.finalize()))
}

/// A pipeline stage's own markers, which are not its content.
pub const STAGE_MARKERS: [&str; 2] = ["stage.json", "stage.started.json"];

/// The digest of a finished stage's folder (its markers left out): what the stages reading it
/// record as their input.
pub fn stage(dir: &Path) -> Result<String> {
    self::dir(dir, &STAGE_MARKERS)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_changed_byte_a_renamed_file_and_a_skipped_marker() {
        let t = tempfile::tempdir().unwrap();
        let d = t.path();
        std::fs::create_dir(d.join("sub")).unwrap();
        std::fs::write(d.join("a.bin"), [1u8, 2, 3]).unwrap();
        std::fs::write(d.join("sub/b.bin"), [4u8]).unwrap();
        let base = super::dir(d, &["stage.json"]).unwrap();
        assert_eq!(base.len(), 64);
        std::fs::write(d.join("stage.json"), "{}").unwrap();
        assert_eq!(
            super::dir(d, &["stage.json"]).unwrap(),
            base,
            "markers are not content"
        );
        std::fs::write(d.join("a.bin"), [1u8, 2, 4]).unwrap();
        let changed = super::dir(d, &["stage.json"]).unwrap();
        assert_ne!(changed, base);
        std::fs::write(d.join("a.bin"), [1u8, 2, 3]).unwrap();
        std::fs::rename(d.join("sub/b.bin"), d.join("sub/c.bin")).unwrap();
        assert_ne!(super::dir(d, &["stage.json"]).unwrap(), base);
        assert!(super::dir(&d.join("missing"), &[]).is_err());
    }
}
