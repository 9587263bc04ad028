//! Output folders of the commands: nothing a command did not create is ever deleted or
//! overwritten (issue 12, data-specs/README.md "Input policy").
//!
//! Each command describes the files it owns ([`Owned`]). A folder that is missing, empty, or
//! holds only such files (its own previous output) is fine; anything else is refused with an
//! error naming the folder and the first foreign entry, unless the user passes `--force`.
//! Before a run, the owned files of a previous run are removed ([`clear_owned`]), so the folder
//! only ever holds the outputs of one run.

use std::path::{Path, PathBuf};

use crate::error::{PipelineError, Result};

/// The files a command writes into its output folder.
#[derive(Debug, Clone, Copy)]
pub struct Owned<'a> {
    /// The command, for messages (`export`, `eval --checkpoint`).
    pub command: &'a str,
    /// Files at the top of the folder, by exact name.
    pub files: &'a [&'a str],
    /// Files at the top of the folder, by extension (without the dot).
    pub extensions: &'a [&'a str],
    /// Sub-folders it owns, each with the extension of the files it writes there.
    pub dirs: &'a [(&'a str, &'a str)],
}

fn io(path: &Path, e: std::io::Error) -> PipelineError {
    cobev_data::DataError::io(path, e).into()
}

impl Owned<'_> {
    fn owns_file(&self, name: &str) -> bool {
        self.files.contains(&name)
            || Path::new(name)
                .extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| self.extensions.contains(&e))
    }

    /// The entries of `dir` this command owns, or the first entry it does not own.
    fn scan(&self, dir: &Path) -> Result<std::result::Result<Vec<PathBuf>, PathBuf>> {
        let mut owned = Vec::new();
        let entries = match std::fs::read_dir(dir) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Ok(owned)),
            Err(e) => return Err(io(dir, e)),
        };
        let mut names: Vec<PathBuf> = Vec::new();
        for e in entries {
            names.push(e.map_err(|e| io(dir, e))?.path());
        }
        names.sort();
        for p in names {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().to_string())
                .unwrap_or_default();
            let meta = std::fs::symlink_metadata(&p).map_err(|e| io(&p, e))?;
            if meta.is_file() && self.owns_file(&name) {
                owned.push(p);
                continue;
            }
            let sub = self.dirs.iter().find(|(d, _)| *d == name);
            match sub {
                Some((_, ext)) if meta.is_dir() => {
                    let mut inner = Vec::new();
                    for e in std::fs::read_dir(&p).map_err(|e| io(&p, e))? {
                        inner.push(e.map_err(|e| io(&p, e))?.path());
                    }
                    inner.sort();
                    for q in inner {
                        let m = std::fs::symlink_metadata(&q).map_err(|e| io(&q, e))?;
                        let ok =
                            m.is_file() && q.extension().and_then(|e| e.to_str()) == Some(*ext);
                        if !ok {
                            return Ok(Err(q));
                        }
                        owned.push(q);
                    }
                }
                _ => return Ok(Err(p)),
            }
        }
        Ok(Ok(owned))
    }

    /// Checks that `dir` may receive this command's output: missing, empty, or holding only
    /// files this command writes. Otherwise an error naming the folder and the first foreign
    /// entry, unless `force`. Returns the owned files already there (a previous run's).
    pub fn check(&self, dir: &Path, force: bool) -> Result<Vec<PathBuf>> {
        if dir.exists() && !dir.is_dir() {
            return Err(PipelineError::invalid(format!(
                "{}: exists and is not a folder; `{}` writes a folder there",
                dir.display(),
                self.command
            )));
        }
        match self.scan(dir)? {
            Ok(owned) => Ok(owned),
            Err(foreign) if !force => Err(PipelineError::invalid(format!(
                "{}: not empty and not an output of `cobev {}` ({} is not one of its files); \
                 refusing to replace or mix with it — choose another --out, empty it, or pass \
                 --force",
                dir.display(),
                self.command,
                foreign.display()
            ))),
            Err(_) => {
                // Forced: still only the command's own files are ever removed.
                let mut owned = Vec::new();
                if let Ok(entries) = std::fs::read_dir(dir) {
                    for e in entries.flatten() {
                        let p = e.path();
                        let name = e.file_name().to_string_lossy().to_string();
                        if p.is_file() && self.owns_file(&name) {
                            owned.push(p);
                        }
                    }
                }
                Ok(owned)
            }
        }
    }

    /// [`Self::check`], then removes the owned files of a previous run so that the folder ends
    /// up holding this run's outputs only. Sub-folders it owns are emptied of their files.
    pub fn clear_owned(&self, dir: &Path, force: bool) -> Result<()> {
        for p in self.check(dir, force)? {
            std::fs::remove_file(&p).map_err(|e| io(&p, e))?;
        }
        if force {
            for (d, ext) in self.dirs {
                let sub = dir.join(d);
                if let Ok(entries) = std::fs::read_dir(&sub) {
                    for e in entries.flatten() {
                        let p = e.path();
                        if p.is_file() && p.extension().and_then(|e| e.to_str()) == Some(*ext) {
                            std::fs::remove_file(&p).map_err(|e| io(&p, e))?;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

/// `cobev export` (bundle mode): the bundle's files.
pub const EXPORT_BUNDLE: Owned<'static> = Owned {
    command: "export",
    files: &[
        crate::deploy::export::BUNDLE_WEIGHTS,
        crate::deploy::export::BUNDLE_TABLES,
        crate::deploy::export::BUNDLE_MODEL,
        crate::deploy::export::BUNDLE_INFO,
    ],
    extensions: &[],
    dirs: &[],
};

/// `cobev export --weights-only`: a checkpoint folder.
pub const EXPORT_WEIGHTS: Owned<'static> = Owned {
    command: "export --weights-only",
    files: &[
        crate::training::checkpoint::MODEL_FILE,
        crate::training::checkpoint::STATE_FILE,
    ],
    extensions: &[],
    dirs: &[],
};

/// `cobev eval --checkpoint`: the report and `pred/*.txt`.
pub const EVAL_CHECKPOINT: Owned<'static> = Owned {
    command: "eval --checkpoint",
    files: &["eval.json", "eval.txt"],
    extensions: &[],
    dirs: &[("pred", "txt")],
};

/// `cobev perturb`: the robustness table.
pub const PERTURB: Owned<'static> = Owned {
    command: "perturb",
    files: &["robustness.json", "robustness.txt"],
    extensions: &[],
    dirs: &[],
};

/// `cobev infer`: `<stem>.txt` and `<stem>.png` per image.
pub const INFER: Owned<'static> = Owned {
    command: "infer",
    files: &[],
    extensions: &["txt", "png"],
    dirs: &[],
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn own_output_is_accepted_foreign_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("e");
        assert!(EVAL_CHECKPOINT.check(&out, false).unwrap().is_empty());
        std::fs::create_dir_all(out.join("pred")).unwrap();
        std::fs::write(out.join("pred/000001.txt"), "").unwrap();
        std::fs::write(out.join("eval.json"), "{}").unwrap();
        assert_eq!(EVAL_CHECKPOINT.check(&out, false).unwrap().len(), 2);
        std::fs::write(out.join("notes.md"), "mine").unwrap();
        let e = EVAL_CHECKPOINT.check(&out, false).unwrap_err().to_string();
        assert!(e.contains("notes.md") && e.contains("--force"), "{e}");
        // Forced: the owned files go, the user's stay.
        EVAL_CHECKPOINT.clear_owned(&out, true).unwrap();
        assert!(out.join("notes.md").is_file());
        assert!(!out.join("eval.json").exists() && !out.join("pred/000001.txt").exists());
    }
}
