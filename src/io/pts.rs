//! Reader for 68-point landmark files in the menpo / iBUG `.pts` format.
//!
//! ```text
//! version: 1
//! n_points: 68
//! {
//! 357.417253 308.455774
//! ... (68 lines "x y")
//! }
//! ```
//!
//! **Coordinates.** The iBUG / 300-W annotations are 1-based (Matlab convention: the
//! centre of the top-left pixel is (1, 1)); menpo subtracts 1 on import and so does this
//! reader: the points returned are 0-based pixel coordinates in the convention of
//! [`crate::model::camera`] (pixel `(i, j)` has its centre at `(i, j)`). The one pixel
//! matters little for a fit of a face hundreds of pixels wide, but it keeps the fitted
//! state unbiased. Point `k` of the returned vector is iBUG point `k` (0-based: 0..=16
//! jaw line from the subject's right to their left, 17..=26 brows, 27..=35 nose, 36..=47
//! eyes, 48..=67 mouth).

use std::path::{Path, PathBuf};

use thiserror::Error;

/// Number of points in an iBUG 68-point annotation.
pub const N_PTS: usize = 68;

/// Offset subtracted from every coordinate read (1-based file → 0-based pixel centres).
pub const PTS_ORIGIN: f64 = 1.0;

/// Errors reading a `.pts` file. Every message names the file (and line) and what was
/// expected there.
#[derive(Debug, Error)]
pub enum PtsError {
    /// The file could not be read.
    #[error("{path}: cannot read the landmark file: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A line does not hold what the format requires there.
    #[error("{source_name}:{line}: {message} (expected a menpo/iBUG .pts file: `version: 1`, `n_points: 68`, `{{`, 68 lines `x y`, `}}`)")]
    Syntax {
        /// The file (or other source) name.
        source_name: String,
        /// 1-based line number (the line after the last one at end of file).
        line: usize,
        /// What is wrong.
        message: String,
    },
}

/// Reads a 68-point `.pts` file; returns 0-based pixel coordinates (see the module doc).
pub fn read_pts(path: impl AsRef<Path>) -> Result<Vec<[f64; 2]>, PtsError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|source| PtsError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_pts(&text, &path.display().to_string())
}

/// Parses the text of a 68-point `.pts` file; `source` names it in errors. Returns 0-based
/// pixel coordinates (1 is subtracted from the file's values, see the module doc).
pub fn parse_pts(text: &str, source: &str) -> Result<Vec<[f64; 2]>, PtsError> {
    let err = |line: usize, message: String| PtsError::Syntax {
        source_name: source.to_string(),
        line,
        message,
    };
    // Non-blank lines with their 1-based numbers.
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let end_line = text.lines().count() + 1;

    let mut header = |key: &str| -> Result<(usize, String), PtsError> {
        match lines.next() {
            Some((n, l)) => match l.split_once(':') {
                Some((k, v)) if k.trim().eq_ignore_ascii_case(key) => Ok((n, v.trim().to_string())),
                _ => Err(err(
                    n,
                    format!("expected the header `{key}: ...`, found `{l}`"),
                )),
            },
            None => Err(err(end_line, format!("missing header `{key}: ...`"))),
        }
    };
    let (n, version) = header("version")?;
    if version != "1" {
        return Err(err(
            n,
            format!("unsupported version `{version}`; only `version: 1` is read"),
        ));
    }
    let (n, count) = header("n_points")?;
    let count: usize = count.parse().map_err(|_| {
        err(
            n,
            format!("`n_points` must be a whole number, found `{count}`"),
        )
    })?;
    if count != N_PTS {
        return Err(err(
            n,
            format!("expected `n_points: {N_PTS}` (iBUG 68-point markup), found {count}"),
        ));
    }
    match lines.next() {
        Some((_, "{")) => {}
        Some((n, l)) => {
            return Err(err(
                n,
                format!("expected `{{` opening the points, found `{l}`"),
            ))
        }
        None => return Err(err(end_line, "missing `{` opening the points".into())),
    }
    let mut pts = Vec::with_capacity(N_PTS);
    loop {
        match lines.next() {
            Some((n, "}")) => {
                if pts.len() != N_PTS {
                    return Err(err(
                        n,
                        format!(
                            "found {} points before `}}` but the header says {N_PTS}",
                            pts.len()
                        ),
                    ));
                }
                break;
            }
            Some((n, l)) => {
                if pts.len() == N_PTS {
                    return Err(err(
                        n,
                        format!("expected `}}` after {N_PTS} points, found `{l}`"),
                    ));
                }
                let mut it = l.split_whitespace();
                let mut num = |what: &str| -> Result<f64, PtsError> {
                    let tok = it.next().ok_or_else(|| {
                        err(
                            n,
                            format!(
                                "point {}: missing the {what} coordinate in `{l}`",
                                pts.len()
                            ),
                        )
                    })?;
                    tok.parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite())
                        .ok_or_else(|| {
                            err(
                                n,
                                format!(
                                    "point {}: the {what} coordinate `{tok}` is not a finite number",
                                    pts.len()
                                ),
                            )
                        })
                };
                let x = num("x")?;
                let y = num("y")?;
                if let Some(extra) = it.next() {
                    return Err(err(
                        n,
                        format!(
                            "point {}: expected two numbers `x y`, found extra `{extra}`",
                            pts.len()
                        ),
                    ));
                }
                pts.push([x - PTS_ORIGIN, y - PTS_ORIGIN]);
            }
            None => {
                return Err(err(
                    end_line,
                    format!(
                        "missing `}}` closing the points (read {} of {N_PTS})",
                        pts.len()
                    ),
                ))
            }
        }
    }
    if let Some((n, l)) = lines.next() {
        return Err(err(n, format!("unexpected text after `}}`: `{l}`")));
    }
    Ok(pts)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(name: &str) -> PathBuf {
        crate::io::samples_dir().join(name)
    }

    fn good_text() -> String {
        let mut s = String::from("version: 1\nn_points:  68\n{\n");
        for i in 0..68 {
            s += &format!("{}.5 {}\n", i + 1, 2 * i + 1);
        }
        s + "}\n"
    }

    #[test]
    fn parses_and_shifts_to_zero_based() {
        let p = parse_pts(&good_text(), "t.pts").unwrap();
        assert_eq!(p.len(), 68);
        assert_eq!(p[0], [0.5, 0.0]);
        assert_eq!(p[67], [67.5, 134.0]);
    }

    #[test]
    fn reads_the_menpo_samples() {
        for (name, w, h) in [
            ("einstein.pts", 817.0, 1024.0),
            ("breakingbad.pts", 1920.0, 1080.0),
            ("takeo.pts", 150.0, 225.0),
        ] {
            let p = read_pts(sample(name)).unwrap();
            assert_eq!(p.len(), 68, "{name}");
            assert!(
                p.iter()
                    .all(|q| q[0] > 0.0 && q[0] < w && q[1] > 0.0 && q[1] < h),
                "{name}: points inside the image"
            );
            // Jaw point 0 is on the image left of point 16, the chin (8) below the eyes.
            assert!(p[0][0] < p[16][0] && p[8][1] > p[36][1], "{name}");
        }
        let p = read_pts(sample("einstein.pts")).unwrap();
        assert!((p[0][0] - 356.417253).abs() < 1e-9 && (p[0][1] - 307.455774).abs() < 1e-9);
    }

    fn syntax(text: &str) -> (usize, String) {
        match parse_pts(text, "f.pts").unwrap_err() {
            PtsError::Syntax { line, message, .. } => (line, message),
            e => panic!("{e}"),
        }
    }

    #[test]
    fn missing_header() {
        let (line, m) = syntax("n_points: 68\n{\n}\n");
        assert_eq!(line, 1);
        assert!(m.contains("`version: ...`"), "{m}");
        let (line, m) = syntax("");
        assert_eq!(line, 1);
        assert!(m.contains("missing header `version"), "{m}");
        let (line, m) = syntax("version: 1\n{\n");
        assert_eq!(line, 2);
        assert!(m.contains("n_points"), "{m}");
        let e = parse_pts("version: 2\n", "f.pts").unwrap_err().to_string();
        assert!(e.starts_with("f.pts:1: unsupported version"), "{e}");
    }

    #[test]
    fn wrong_count() {
        let (line, m) = syntax(&good_text().replace("n_points:  68", "n_points: 49"));
        assert_eq!(line, 2);
        assert!(
            m.contains("expected `n_points: 68`") && m.contains("49"),
            "{m}"
        );
        // Header says 68 but only 67 lines.
        let t = good_text().replace("68.5 135\n", "");
        let (line, m) = syntax(&t);
        assert_eq!(line, 71);
        assert!(m.contains("found 67 points"), "{m}");
        // 69 lines.
        let t = good_text().replace("}\n", "1 2\n}\n");
        let (line, m) = syntax(&t);
        assert_eq!(line, 72);
        assert!(m.contains("expected `}` after 68 points"), "{m}");
    }

    #[test]
    fn non_numeric() {
        let t = good_text().replace("3.5 5\n", "3.5 five\n");
        let e = parse_pts(&t, "f.pts").unwrap_err().to_string();
        assert!(
            e.starts_with("f.pts:6: point 2: the y coordinate `five` is not a finite number"),
            "{e}"
        );
        let t = good_text().replace("3.5 5\n", "3.5\n");
        let (line, m) = syntax(&t);
        assert_eq!(line, 6);
        assert!(m.contains("missing the y coordinate"), "{m}");
        let t = good_text().replace("3.5 5\n", "3.5 5 7\n");
        assert!(syntax(&t).1.contains("extra `7`"));
        let t = good_text().replace("3.5 5\n", "NaN 5\n");
        assert!(syntax(&t).1.contains("not a finite number"));
    }

    #[test]
    fn missing_braces() {
        let t = good_text().replace("{\n", "");
        let (line, m) = syntax(&t);
        assert_eq!(line, 3);
        assert!(m.contains("expected `{`"), "{m}");
        let t = good_text().replace("}\n", "");
        let (line, m) = syntax(&t);
        assert_eq!(line, 72);
        assert!(m.contains("missing `}`"), "{m}");
        let (line, m) = syntax("version: 1\nn_points: 68\n");
        assert_eq!(line, 3);
        assert!(m.contains("missing `{`"), "{m}");
    }

    #[test]
    fn io_error_names_the_file() {
        let e = read_pts("/nonexistent/x.pts").unwrap_err().to_string();
        assert!(e.starts_with("/nonexistent/x.pts: cannot read"), "{e}");
    }
}
