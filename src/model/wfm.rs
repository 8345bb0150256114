//! Parser for the Candide `.wfm` wireframe format (Candide-3.1.6 and compatible).
//!
//! The format is line based. Lines starting with `#` are comments; a comment naming a
//! section (`# VERTEX LIST:`, `# FACE LIST:`, `# ANIMATION UNITS LIST:`,
//! `# SHAPE UNITS LIST:`, `# ANIMATION PARAMETERS:`, `# SHAPE PARAMETERS:`, `# TEXTURE:`,
//! `# GLOBAL MOTION:`) opens it, and the next data line is its entry count. Units
//! (animation and shape) are each preceded by one or more comment lines (the first names
//! the unit: `# AUV11 Jaw drop (AU26/27)`, `# FAP 3 open_jaw`, `# Head height`; further ones
//! such as `# MNS` are kept as notes), then a count line, then `vertex dx dy dz` lines.
//! Blank lines are ignored. Every error names the file, the line and what was expected.

use std::path::{Path, PathBuf};

use thiserror::Error;

/// Errors from reading a `.wfm` file.
#[derive(Debug, Error)]
pub enum WfmError {
    /// The file could not be read.
    #[error("{path}: cannot read the Candide model: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A line does not hold what the format requires there.
    #[error("{file}:{line}: {message}")]
    Syntax {
        /// The file (as given).
        file: String,
        /// 1-based line number (0 when the file ended early).
        line: usize,
        /// What was expected and what was found.
        message: String,
    },
}

/// One animation or shape unit: a named sparse displacement field over the vertices.
#[derive(Debug, Clone, PartialEq)]
pub struct Unit {
    /// Short id: `AUV11`, `FAP3`; for shape units the whole name (`Head height`).
    pub id: String,
    /// Description after the id (`Jaw drop (AU26/27)`, `open_jaw`); may be empty.
    pub description: String,
    /// Further comment lines before the unit (`MNS`, `XXX`, ...), without `#`.
    pub notes: Vec<String>,
    /// `(vertex index, displacement)` pairs, in file order.
    pub displacements: Vec<(usize, [f64; 3])>,
    /// 1-based line of the unit's first comment line.
    pub line: usize,
}

impl Unit {
    /// True when `name` names this unit: its id (ignoring case and spaces: `fap 23`,
    /// `FAP23`), its description (ignoring case and a trailing `(...)`), or the
    /// full comment text.
    pub fn matches(&self, name: &str) -> bool {
        let squash = |s: &str| -> String {
            s.chars()
                .filter(|c| !c.is_whitespace())
                .flat_map(char::to_lowercase)
                .collect()
        };
        let want = squash(name);
        if want.is_empty() {
            return false;
        }
        let desc = self
            .description
            .split('(')
            .next()
            .unwrap_or("")
            .trim()
            .to_string();
        squash(&self.id) == want
            || squash(&self.description) == want
            || (!desc.is_empty() && squash(&desc) == want)
            || squash(&format!("{} {}", self.id, self.description)) == want
    }
}

/// The global motion block: rotation (radians), scale and translation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlobalMotion {
    /// Rotation about x, y, z.
    pub rotation: [f64; 3],
    /// Scale along x, y, z.
    pub scale: [f64; 3],
    /// Translation.
    pub translation: [f64; 3],
}

impl Default for GlobalMotion {
    fn default() -> Self {
        Self {
            rotation: [0.0; 3],
            scale: [1.0; 3],
            translation: [0.0; 3],
        }
    }
}

/// A parsed `.wfm` file.
#[derive(Debug, Clone, PartialEq)]
pub struct Wfm {
    /// First comment line of the file (`Candide-3.1.6`).
    pub title: String,
    /// Vertex coordinates.
    pub vertices: Vec<[f64; 3]>,
    /// Triangles as vertex index triples, in file order.
    pub faces: Vec<[usize; 3]>,
    /// Animation units, in file order.
    pub animation_units: Vec<Unit>,
    /// Names listed after the animation units as not implemented (`FAP43 shift_tongue_tip`).
    pub not_implemented: Vec<String>,
    /// Shape units, in file order.
    pub shape_units: Vec<Unit>,
    /// Stored animation parameter values `(unit index, value)`.
    pub animation_parameters: Vec<(usize, f64)>,
    /// Stored shape parameter values `(unit index, value)`.
    pub shape_parameters: Vec<(usize, f64)>,
    /// Texture coordinates, one per vertex when present.
    pub texture: Vec<[f64; 2]>,
    /// Global motion block.
    pub global_motion: GlobalMotion,
}

#[derive(Debug)]
enum Line<'a> {
    Comment(&'a str),
    Data(Vec<&'a str>),
}

struct Cursor<'a> {
    file: String,
    lines: Vec<(usize, Line<'a>)>,
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn new(text: &'a str, file: &str) -> Self {
        let lines = text
            .lines()
            .enumerate()
            .filter_map(|(i, l)| {
                let t = l.trim();
                if t.is_empty() {
                    None
                } else if let Some(c) = t.strip_prefix('#') {
                    Some((i + 1, Line::Comment(c.trim())))
                } else {
                    Some((i + 1, Line::Data(t.split_whitespace().collect())))
                }
            })
            .collect();
        Self {
            file: file.to_string(),
            lines,
            pos: 0,
        }
    }

    fn err(&self, line: usize, message: impl Into<String>) -> WfmError {
        WfmError::Syntax {
            file: self.file.clone(),
            line,
            message: message.into(),
        }
    }

    fn last_line(&self) -> usize {
        self.lines.last().map(|(n, _)| *n).unwrap_or(0)
    }

    fn peek(&self) -> Option<&(usize, Line<'a>)> {
        self.lines.get(self.pos)
    }

    /// Skips comments, returns the next data line or an error saying what was wanted.
    fn data(&mut self, what: &str) -> Result<(usize, Vec<&'a str>), WfmError> {
        while let Some((n, l)) = self.lines.get(self.pos) {
            self.pos += 1;
            match l {
                Line::Comment(c) if is_section(c).is_some() => {
                    return Err(self.err(
                        *n,
                        format!("expected {what}, found the section header `# {c}`: the count before it is larger than the entries given"),
                    ))
                }
                Line::Comment(_) => continue,
                Line::Data(t) => return Ok((*n, t.clone())),
            }
        }
        Err(self.err(
            self.last_line(),
            format!("the file ends where {what} was expected (truncated file?)"),
        ))
    }

    fn count(&mut self, section: &str) -> Result<(usize, usize), WfmError> {
        let (n, t) = self.data(&format!("the entry count of {section}"))?;
        if t.len() != 1 {
            return Err(self.err(
                n,
                format!(
                    "expected the entry count of {section} (one integer), found `{}`",
                    t.join(" ")
                ),
            ));
        }
        let c = t[0].parse::<usize>().map_err(|_| {
            self.err(
                n,
                format!(
                    "expected the entry count of {section} (a non-negative integer), found `{}`",
                    t[0]
                ),
            )
        })?;
        Ok((n, c))
    }
}

const SECTIONS: [&str; 8] = [
    "VERTEX LIST",
    "FACE LIST",
    "ANIMATION UNITS LIST",
    "SHAPE UNITS LIST",
    "ANIMATION PARAMETERS",
    "SHAPE PARAMETERS",
    "TEXTURE",
    "GLOBAL MOTION",
];

fn is_section(comment: &str) -> Option<usize> {
    let c = comment.trim_end_matches(':').trim();
    SECTIONS.iter().position(|s| s.eq_ignore_ascii_case(c))
}

fn num(cur: &Cursor<'_>, line: usize, tok: &str, what: &str) -> Result<f64, WfmError> {
    match tok.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(cur.err(
            line,
            format!("expected {what} (a finite number), found `{tok}`"),
        )),
    }
}

fn index(
    cur: &Cursor<'_>,
    line: usize,
    tok: &str,
    limit: usize,
    what: &str,
) -> Result<usize, WfmError> {
    let i = tok.parse::<usize>().map_err(|_| {
        cur.err(
            line,
            format!("expected {what} (a non-negative integer), found `{tok}`"),
        )
    })?;
    if i >= limit {
        return Err(cur.err(
            line,
            format!(
                "{what} {i} is out of range: the model has {limit} (valid 0..={})",
                limit.saturating_sub(1)
            ),
        ));
    }
    Ok(i)
}

fn fields(cur: &Cursor<'_>, line: usize, t: &[&str], n: usize, what: &str) -> Result<(), WfmError> {
    if t.len() != n {
        return Err(cur.err(
            line,
            format!(
                "expected {what} ({n} fields), found {} field(s): `{}`",
                t.len(),
                t.join(" ")
            ),
        ));
    }
    Ok(())
}

/// Reads and parses a `.wfm` file.
pub fn read_wfm(path: &Path) -> Result<Wfm, WfmError> {
    let bytes = std::fs::read(path).map_err(|source| WfmError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    // The file carries Latin-1 author names in comments: decode lossily, data is ASCII.
    let text = String::from_utf8_lossy(&bytes);
    parse_wfm(&text, &path.display().to_string())
}

/// Parses `.wfm` text; `file` names the source in error messages.
pub fn parse_wfm(text: &str, file: &str) -> Result<Wfm, WfmError> {
    let mut cur = Cursor::new(text, file);
    let title = match cur.peek() {
        Some((_, Line::Comment(c))) => c.to_string(),
        _ => String::new(),
    };
    let mut wfm = Wfm {
        title,
        vertices: Vec::new(),
        faces: Vec::new(),
        animation_units: Vec::new(),
        not_implemented: Vec::new(),
        shape_units: Vec::new(),
        animation_parameters: Vec::new(),
        shape_parameters: Vec::new(),
        texture: Vec::new(),
        global_motion: GlobalMotion::default(),
    };
    if cur.lines.is_empty() {
        return Err(cur.err(
            1,
            "the file is empty (no data and no comment lines): expected a Candide .wfm model such as candide3.wfm",
        ));
    }
    let mut seen = [false; 8];
    // The last counted section: its name, entry count and the line of the count, to
    // explain data found after it.
    let mut last: Option<(&str, usize, usize)> = None;
    while let Some((n, l)) = cur.peek() {
        let n = *n;
        let sec = match l {
            Line::Comment(c) => is_section(c),
            Line::Data(t) => {
                let after = match last {
                    Some((name, count, line)) => format!(
                        " ({name} announced {count} entries (line {line}): if this line is one of them, that count is too small)"
                    ),
                    None => String::new(),
                };
                return Err(cur.err(
                    n,
                    format!(
                        "unexpected data `{}` outside any section: expected a section header such as `# VERTEX LIST:`{after}",
                        t.join(" ")
                    ),
                ));
            }
        };
        cur.pos += 1;
        let Some(sec) = sec else { continue };
        if seen[sec] {
            return Err(cur.err(n, format!("section `{}` appears twice", SECTIONS[sec])));
        }
        seen[sec] = true;
        match sec {
            0 => {
                let (cl, c) = cur.count("VERTEX LIST")?;
                last = Some(("VERTEX LIST", c, cl));
                for k in 0..c {
                    let (ln, t) = cur.data(&format!("vertex {k} of {c} (`x y z`)"))?;
                    fields(&cur, ln, &t, 3, "a vertex `x y z`")?;
                    let mut v = [0.0; 3];
                    for (j, tok) in t.iter().enumerate() {
                        v[j] = num(&cur, ln, tok, "a vertex coordinate")?;
                    }
                    wfm.vertices.push(v);
                }
            }
            1 => {
                if !seen[0] {
                    return Err(cur.err(
                        n,
                        "FACE LIST before VERTEX LIST: the vertices must come first",
                    ));
                }
                let (cl, c) = cur.count("FACE LIST")?;
                last = Some(("FACE LIST", c, cl));
                let nv = wfm.vertices.len();
                for k in 0..c {
                    let (ln, t) = cur.data(&format!("face {k} of {c} (`a b c`)"))?;
                    fields(&cur, ln, &t, 3, "a triangle `a b c`")?;
                    let mut f = [0usize; 3];
                    for (j, tok) in t.iter().enumerate() {
                        f[j] = index(&cur, ln, tok, nv, "vertex index")?;
                    }
                    wfm.faces.push(f);
                }
            }
            2 | 3 => {
                if !seen[0] {
                    return Err(
                        cur.err(n, "units before VERTEX LIST: the vertices must come first")
                    );
                }
                let name = SECTIONS[sec];
                let (cl, c) = cur.count(name)?;
                last = Some((name, c, cl));
                let units = parse_units(&mut cur, c, name, wfm.vertices.len(), sec == 2)?;
                if sec == 2 {
                    wfm.animation_units = units.0;
                    wfm.not_implemented = units.1;
                } else {
                    wfm.shape_units = units.0;
                }
            }
            4 | 5 => {
                let name = SECTIONS[sec];
                let (cl, c) = cur.count(name)?;
                last = Some((name, c, cl));
                let limit = if sec == 4 {
                    wfm.animation_units.len()
                } else {
                    wfm.shape_units.len()
                };
                let mut out = Vec::with_capacity(c);
                for k in 0..c {
                    let (ln, t) = cur.data(&format!("parameter {k} of {c} (`unit value`)"))?;
                    fields(&cur, ln, &t, 2, "a parameter `unit value`")?;
                    let u = index(&cur, ln, t[0], limit, "unit index")?;
                    out.push((u, num(&cur, ln, t[1], "a parameter value")?));
                }
                if sec == 4 {
                    wfm.animation_parameters = out;
                } else {
                    wfm.shape_parameters = out;
                }
            }
            6 => {
                let (cl, c) = cur.count("TEXTURE")?;
                last = Some(("TEXTURE", c, cl));
                for k in 0..c {
                    let (ln, t) = cur.data(&format!("texture coordinate {k} of {c} (`u v`)"))?;
                    fields(&cur, ln, &t, 2, "a texture coordinate `u v`")?;
                    wfm.texture.push([
                        num(&cur, ln, t[0], "a texture coordinate")?,
                        num(&cur, ln, t[1], "a texture coordinate")?,
                    ]);
                }
            }
            _ => {
                let mut rows = [[0.0; 3]; 3];
                for (k, what) in ["rotation", "scale", "translation"].iter().enumerate() {
                    let (ln, t) = cur.data(&format!("the global {what} `x y z`"))?;
                    fields(&cur, ln, &t, 3, &format!("the global {what} `x y z`"))?;
                    for j in 0..3 {
                        rows[k][j] = num(&cur, ln, t[j], &format!("a global {what} value"))?;
                    }
                }
                last = None;
                wfm.global_motion = GlobalMotion {
                    rotation: rows[0],
                    scale: rows[1],
                    translation: rows[2],
                };
            }
        }
    }
    for (k, req) in ["VERTEX LIST", "FACE LIST"].iter().enumerate() {
        if !seen[k] {
            return Err(cur.err(
                cur.last_line(),
                format!("the file has no `# {req}:` section: is this a Candide .wfm file?"),
            ));
        }
    }
    Ok(wfm)
}

type Units = (Vec<Unit>, Vec<String>);

fn parse_units(
    cur: &mut Cursor<'_>,
    count: usize,
    section: &str,
    nv: usize,
    animation: bool,
) -> Result<Units, WfmError> {
    let mut units = Vec::with_capacity(count);
    let mut not_impl = Vec::new();
    for k in 0..count {
        // Comment lines naming the unit.
        let mut comments: Vec<(usize, String)> = Vec::new();
        loop {
            match cur.peek() {
                Some((n, Line::Comment(c))) => {
                    if is_section(c).is_some() {
                        return Err(cur.err(
                            *n,
                            format!("{section} announced {count} units but only {k} were given before `# {c}`"),
                        ));
                    }
                    comments.push((*n, c.to_string()));
                    cur.pos += 1;
                }
                Some((_, Line::Data(_))) => break,
                None => {
                    return Err(cur.err(
                        cur.last_line(),
                        format!(
                            "the file ends inside {section}: {count} units announced, {k} given"
                        ),
                    ))
                }
            }
        }
        let Some((first_line, name)) = comments.first().cloned() else {
            let (n, _) = cur.peek().map(|(n, _)| (*n, ())).unwrap_or((0, ()));
            return Err(cur.err(
                n,
                format!("unit {k} of {section} has no name: expected a `# NAME` comment line before its count"),
            ));
        };
        let (ln, c) = cur.count(&format!("unit `{name}`"))?;
        let mut disp = Vec::with_capacity(c);
        for j in 0..c {
            let (dl, t) = cur.data(&format!(
                "displacement {j} of {c} of unit `{name}` (`vertex dx dy dz`)"
            ))?;
            fields(
                cur,
                dl,
                &t,
                4,
                &format!("a displacement `vertex dx dy dz` of unit `{name}`"),
            )?;
            let v = index(cur, dl, t[0], nv, "vertex index")?;
            let mut d = [0.0; 3];
            for i in 0..3 {
                d[i] = num(cur, dl, t[i + 1], "a displacement")?;
            }
            disp.push((v, d));
        }
        let _ = ln;
        let (id, description) = split_name(&name, animation);
        units.push(Unit {
            id,
            description,
            notes: comments[1..].iter().map(|(_, c)| c.clone()).collect(),
            displacements: disp,
            line: first_line,
        });
    }
    if animation {
        // Trailing comment block `# FAPs not implemented:` lists names only.
        let mut in_list = false;
        while let Some((_, Line::Comment(c))) = cur.peek() {
            if is_section(c).is_some() {
                break;
            }
            if c.to_ascii_lowercase().contains("not implemented") {
                in_list = true;
            } else if in_list && !c.is_empty() {
                not_impl.push(c.to_string());
            }
            cur.pos += 1;
        }
    }
    Ok((units, not_impl))
}

/// Splits `AUV11 Jaw drop (AU26/27)` into (`AUV11`, `Jaw drop (AU26/27)`) and
/// `FAP 3 open_jaw` into (`FAP3`, `open_jaw`); shape unit names stay whole.
fn split_name(name: &str, animation: bool) -> (String, String) {
    if !animation {
        return (name.to_string(), String::new());
    }
    let mut t = name.split_whitespace();
    let first = t.next().unwrap_or("").to_string();
    let mut id = first.clone();
    let rest: Vec<&str> = t.collect();
    let mut rest_start = 0;
    // `FAP 3 open_jaw`: the number is a separate token.
    if first.chars().all(|c| c.is_ascii_alphabetic())
        && rest
            .first()
            .is_some_and(|s| s.chars().all(|c| c.is_ascii_digit()))
    {
        id.push_str(rest[0]);
        rest_start = 1;
    }
    (id, rest[rest_start..].join(" "))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err_of(text: &str) -> (usize, String) {
        match parse_wfm(text, "t.wfm").unwrap_err() {
            WfmError::Syntax { line, message, .. } => (line, message),
            e => panic!("unexpected {e}"),
        }
    }

    const TINY: &str = "# tiny\n# VERTEX LIST:\n3\n0 0 0\n1 0 0\n0 1 0\n\n# FACE LIST:\n1\n0 1 2\n# ANIMATION UNITS LIST:\n1\n# AUV0 Test unit (AU1)\n1\n2 0 0.5 0\n# SHAPE UNITS LIST:\n1\n# Width\n2\n1 0.1 0 0\n0 -0.1 0 0\n# ANIMATION PARAMETERS:\n0\n# SHAPE PARAMETERS:\n1\n0 0.5\n# TEXTURE:\n0\n# GLOBAL MOTION:\n0 0 0\n1 1 1\n0 0 0\n";

    #[test]
    fn parses_a_tiny_model() {
        let w = parse_wfm(TINY, "t.wfm").unwrap();
        assert_eq!(w.vertices.len(), 3);
        assert_eq!(w.faces, vec![[0, 1, 2]]);
        assert_eq!(w.animation_units[0].id, "AUV0");
        assert!(w.animation_units[0].matches("test unit"));
        assert!(w.animation_units[0].matches("auv0"));
        assert_eq!(w.shape_units[0].id, "Width");
        assert_eq!(w.shape_parameters, vec![(0, 0.5)]);
    }

    #[test]
    fn truncated_vertex_list() {
        let text = "# VERTEX LIST:\n3\n0 0 0\n1 0 0\n";
        let (line, msg) = err_of(text);
        assert_eq!(line, 4);
        assert!(msg.contains("vertex 2 of 3"), "{msg}");
        assert!(msg.contains("truncated"), "{msg}");
    }

    #[test]
    fn count_larger_than_entries() {
        let text = "# VERTEX LIST:\n3\n0 0 0\n1 0 0\n# FACE LIST:\n0\n";
        let (line, msg) = err_of(text);
        assert_eq!(line, 5);
        assert!(msg.contains("count before it is larger"), "{msg}");
    }

    #[test]
    fn vertex_index_out_of_range() {
        let text = TINY.replace("0 1 2\n", "0 1 7\n");
        let (line, msg) = err_of(&text);
        assert_eq!(line, 10);
        assert!(msg.contains("vertex index 7 is out of range"), "{msg}");
    }

    #[test]
    fn non_numeric_field() {
        let text = TINY.replace("1 0 0\n0 1 0", "1 zero 0\n0 1 0");
        let (line, msg) = err_of(&text);
        assert_eq!(line, 5);
        assert!(msg.contains("found `zero`"), "{msg}");
        let text = TINY.replace("1 0 0\n0 1 0", "1 NaN 0\n0 1 0");
        assert!(err_of(&text).1.contains("finite"));
    }

    #[test]
    fn wrong_field_count_and_unit_count() {
        let text = TINY.replace("2 0 0.5 0\n", "2 0 0.5\n");
        let (line, msg) = err_of(&text);
        assert_eq!(line, 15);
        assert!(msg.contains("4 fields"), "{msg}");
        let text = TINY.replace(
            "# ANIMATION UNITS LIST:\n1\n",
            "# ANIMATION UNITS LIST:\n2\n",
        );
        let (line, msg) = err_of(&text);
        assert_eq!(line, 16);
        assert!(msg.contains("announced 2 units but only 1"), "{msg}");
    }

    #[test]
    fn not_a_model() {
        let (_, msg) = err_of("# hello\n");
        assert!(msg.contains("no `# VERTEX LIST:`"), "{msg}");
        let (line, msg) = err_of("1 2 3\n");
        assert_eq!(line, 1);
        assert!(msg.contains("outside any section"), "{msg}");
    }
}
