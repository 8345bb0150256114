//! The list of videos of a batch: a manifest file or a folder.
//!
//! A **manifest file** has one video per line. `#` starts a comment line; blank lines
//! are skipped. A line may end with ` init=SPEC` (`auto`, `FILE.ron`, `FILE.pts` or
//! `FILE.csv`, as `track --init`), which overrides the batch's `--init` for that video.
//! Relative paths (of the video and of its init) are relative to the manifest's folder,
//! so a manifest means the same from any working directory.
//!
//! A **folder** stands for its video files (extensions in [`VIDEO_EXTENSIONS`], any
//! case), not recursively, in name order.
//!
//! **Output names.** Each video's outputs go to `DIR/NAME/`, where NAME is the video's
//! file stem (`clips/a.mp4` → `a`). When two or more entries of one manifest share a
//! stem (two `a.mp4` in different folders, or `a.mp4` and `a.avi`), each of them is
//! named `STEM-HASH` instead, HASH being the first 8 hex digits of the SHA-256 of the
//! path as written in the manifest (for a folder: the file name). The rule depends only
//! on the manifest's text, so every shard, every rerun and every queue worker names a
//! video the same, and no entry keeps the bare stem on the strength of coming first.
//! A stem ending in `.partial` (the suffix of unfinished outputs) is hashed too.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use thiserror::Error;

/// The file extensions a folder manifest takes as videos (compared ignoring case).
pub const VIDEO_EXTENSIONS: &[&str] = &[
    "mp4", "avi", "mov", "mkv", "webm", "m4v", "mpg", "mpeg", "wmv", "flv",
];

/// Errors of [`load`].
#[derive(Debug, Error)]
pub enum ManifestError {
    /// The manifest (file or folder) cannot be read.
    #[error("{}: cannot read the manifest: {source}", path.display())]
    Read {
        /// The manifest.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A line is not a video entry.
    #[error("{}:{line}: {message}", path.display())]
    Line {
        /// The manifest.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong and how to fix it.
        message: String,
    },
    /// The same video is listed twice.
    #[error("{}:{line}: `{video}` is already listed on line {first}; list each video once", path.display())]
    Duplicate {
        /// The manifest.
        path: PathBuf,
        /// 1-based line of the repetition.
        line: usize,
        /// 1-based line of the first listing.
        first: usize,
        /// The path as written.
        video: String,
    },
    /// Nothing to do.
    #[error("{}: no videos listed (a manifest file has one video path per line; a folder is searched for .{} files)", path.display(), VIDEO_EXTENSIONS.join(", ."))]
    Empty {
        /// The manifest.
        path: PathBuf,
    },
}

/// One video of a batch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Entry {
    /// The video, resolved against the manifest's folder.
    pub input: PathBuf,
    /// Its own `init=` (resolved likewise), overriding the batch's `--init`.
    pub init: Option<String>,
    /// The name of its output folder (see the module documentation).
    pub name: String,
    /// The path as written in the manifest (for a folder: the file name).
    pub written: String,
    /// 1-based line in the manifest (for a folder: the position in name order).
    pub line: usize,
}

/// Reads a manifest file or a folder of videos (see the module documentation).
pub fn load(path: &Path) -> Result<Vec<Entry>, ManifestError> {
    let read = |source| ManifestError::Read {
        path: path.to_path_buf(),
        source,
    };
    let raw = if path.is_dir() {
        folder(path).map_err(read)?
    } else {
        let text = std::fs::read_to_string(path).map_err(read)?;
        parse(&text, path)?
    };
    if raw.is_empty() {
        return Err(ManifestError::Empty {
            path: path.to_path_buf(),
        });
    }
    Ok(name_entries(raw))
}

/// An entry before naming: line, path as written, resolved input, init.
type Raw = (usize, String, PathBuf, Option<String>);

fn folder(dir: &Path) -> std::io::Result<Vec<Raw>> {
    let mut names = Vec::new();
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let p = e.path();
        let is_video = p
            .extension()
            .and_then(|x| x.to_str())
            .is_some_and(|x| VIDEO_EXTENSIONS.contains(&x.to_ascii_lowercase().as_str()));
        if is_video && p.is_file() {
            names.push(e.file_name().to_string_lossy().into_owned());
        }
    }
    names.sort();
    Ok(names
        .into_iter()
        .enumerate()
        .map(|(i, n)| (i + 1, n.clone(), dir.join(&n), None))
        .collect())
}

/// Parses the text of a manifest file `path` (for the errors and the base folder).
pub fn parse(text: &str, path: &Path) -> Result<Vec<Raw>, ManifestError> {
    let base = path.parent().unwrap_or(Path::new(""));
    let resolve = |s: &str| {
        let p = Path::new(s);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            base.join(p)
        }
    };
    let mut out: Vec<Raw> = Vec::new();
    let mut seen: HashMap<String, usize> = HashMap::new();
    for (i, l) in text.lines().enumerate() {
        let line = i + 1;
        let l = l.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let bad = |message: String| ManifestError::Line {
            path: path.to_path_buf(),
            line,
            message,
        };
        let (video, init) = match l.rsplit_once(" init=") {
            Some((v, spec)) => {
                let spec = spec.trim();
                if spec.is_empty() {
                    return Err(bad(
                        "`init=` needs a value: auto, FILE.ron, FILE.pts or FILE.csv".into(),
                    ));
                }
                let init = if spec == "auto" {
                    spec.to_string()
                } else {
                    resolve(spec).display().to_string()
                };
                (v.trim(), Some(init))
            }
            None if l.starts_with("init=") => {
                return Err(bad(
                    "a line is `VIDEO` or `VIDEO init=SPEC`: the video path is missing".into(),
                ))
            }
            None => (l, None),
        };
        if let Some(first) = seen.get(video) {
            return Err(ManifestError::Duplicate {
                path: path.to_path_buf(),
                line,
                first: *first,
                video: video.to_string(),
            });
        }
        if Path::new(video).file_stem().is_none() {
            return Err(bad(format!("`{video}` is not a file path")));
        }
        seen.insert(video.to_string(), line);
        out.push((line, video.to_string(), resolve(video), init));
    }
    Ok(out)
}

/// The first 8 hex digits of the SHA-256 of `s`.
fn hash8(s: &str) -> String {
    let d = Sha256::digest(s.as_bytes());
    d[..4].iter().map(|b| format!("{b:02x}")).collect()
}

fn stem(written: &str) -> String {
    Path::new(written)
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn name_entries(raw: Vec<Raw>) -> Vec<Entry> {
    let mut count: HashMap<String, usize> = HashMap::new();
    for (_, w, _, _) in &raw {
        *count.entry(stem(w)).or_default() += 1;
    }
    raw.into_iter()
        .map(|(line, written, input, init)| {
            let s = stem(&written);
            let name = if count[&s] > 1 || s.ends_with(".partial") || s.starts_with('.') {
                format!("{s}-{}", hash8(&written))
            } else {
                s
            };
            Entry {
                input,
                init,
                name,
                written,
                line,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entries(text: &str) -> Result<Vec<Entry>, ManifestError> {
        parse(text, Path::new("/data/list.txt")).map(name_entries)
    }

    #[test]
    fn lines_comments_init_and_relative_paths() {
        let e = entries("# clips\n\nclips/a.mp4\n  /abs/b.avi init=b.ron  \nc d.mkv init=auto\n")
            .unwrap();
        assert_eq!(e.len(), 3);
        assert_eq!(e[0].input, PathBuf::from("/data/clips/a.mp4"));
        assert_eq!(
            (e[0].name.as_str(), e[0].line, e[0].init.as_deref()),
            ("a", 3, None)
        );
        assert_eq!(e[1].input, PathBuf::from("/abs/b.avi"));
        assert_eq!(e[1].init.as_deref(), Some("/data/b.ron"));
        assert_eq!(
            (e[2].name.as_str(), e[2].init.as_deref()),
            ("c d", Some("auto"))
        );
    }

    #[test]
    fn colliding_stems_all_get_the_hash_of_their_written_path() {
        let e = entries("x/a.mp4\ny/a.mp4\na.avi\nb.mp4\nq.partial.mp4\n").unwrap();
        let names: Vec<&str> = e.iter().map(|e| e.name.as_str()).collect();
        // sha256("x/a.mp4"), sha256("y/a.mp4"), sha256("a.avi"): fixed by the rule.
        assert_eq!(names[0], format!("a-{}", hash8("x/a.mp4")));
        assert_eq!(names[1], format!("a-{}", hash8("y/a.mp4")));
        assert_eq!(names[2], format!("a-{}", hash8("a.avi")));
        assert_eq!(names[3], "b");
        assert_eq!(names[4], format!("q.partial-{}", hash8("q.partial.mp4")));
        assert_eq!(hash8("abc"), "ba7816bf", "SHA-256 of `abc` starts ba7816bf");
        let mut unique = names.clone();
        unique.sort();
        unique.dedup();
        assert_eq!(unique.len(), names.len());
        // The same entry is named the same whatever else the manifest holds around it.
        let again = entries("b.mp4\ny/a.mp4\nx/a.mp4\n").unwrap();
        assert_eq!(again[2].name, names[0]);
    }

    #[test]
    fn bad_lines_name_the_line_and_the_fix() {
        let e = entries("a.mp4\nb.mp4\na.mp4\n").unwrap_err().to_string();
        assert_eq!(
            e,
            "/data/list.txt:3: `a.mp4` is already listed on line 1; list each video once"
        );
        let e = entries("a.mp4 init=\n").unwrap_err().to_string();
        assert!(
            e.starts_with("/data/list.txt:1: `init=` needs a value"),
            "{e}"
        );
        let e = entries("\ninit=x.ron\n").unwrap_err().to_string();
        assert!(e.starts_with("/data/list.txt:2: a line is `VIDEO`"), "{e}");
    }

    #[test]
    fn empty_and_missing_manifests_are_errors() {
        let d = std::env::temp_dir().join(format!("ft-manifest-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let f = d.join("list.txt");
        std::fs::write(&f, "# nothing yet\n").unwrap();
        let e = load(&f).unwrap_err().to_string();
        assert!(e.contains("list.txt: no videos listed"), "{e}");
        let e = load(&d.join("missing.txt")).unwrap_err().to_string();
        assert!(e.contains("missing.txt: cannot read the manifest"), "{e}");
        // A folder: its videos in name order, other files ignored.
        for n in ["b.MP4", "a.avi", "notes.txt"] {
            std::fs::write(d.join(n), b"").unwrap();
        }
        let e = load(&d).unwrap();
        let names: Vec<&str> = e.iter().map(|e| e.written.as_str()).collect();
        assert_eq!(names, ["a.avi", "b.MP4"]);
        assert_eq!(e[1].input, d.join("b.MP4"));
        std::fs::remove_dir_all(&d).unwrap();
    }
}
