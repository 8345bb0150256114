//! Reading and writing `states.csv`, the per-frame tracking output, and `gt.csv`, the
//! ground truth, which uses the same layout.
//!
//! # Layout
//!
//! Plain comma-separated text, UTF-8, no quoting: one header line, then one line per
//! frame with exactly [`N_COLUMNS`] (246) fields, in this order:
//!
//! | columns | meaning | unit in the file | unit in memory ([`StateRow`]) |
//! | --- | --- | --- | --- |
//! | `frame` | frame number, strictly increasing from line to line | integer ≥ 0 | `u64` |
//! | `status` | `init` (frame 0), `tracked`, `lost`, `reacquired`; `gt` in ground truth | word | [`Status`] |
//! | `rx`, `ry`, `rz` | head rotation about x, y, z | **degrees** | **radians** |
//! | `tx`, `ty`, `tz` | head translation | model units | model units |
//! | `upper_lip_raiser` … `eyeball_yaw_right` | the 9 animation parameters, in the order of [`ANIM_NAMES`] | unitless | unitless |
//! | `res_pose`, `res_upper`, `res_mouth` | fitting residuals of the pose, upper-face and mouth stages (0 in ground truth) | as computed | as computed |
//! | `v0_x`, `v0_y`, …, `v112_x`, `v112_y` | image position of each Candide-3 vertex | pixels | pixels |
//!
//! The first 20 columns are thus
//! `frame,status,rx,ry,rz,tx,ty,tz,upper_lip_raiser,jaw_drop,mouth_stretch,lip_corner_depressor,brow_lowerer,outer_brow_raiser,eyes_closed,eyeball_yaw_left,eyeball_yaw_right,res_pose,res_upper,res_mouth`,
//! followed by `2 × N_VERTICES` = 226 vertex columns; [`header`] gives the whole line.
//!
//! # Numbers
//!
//! Decimal point `.`; a number may use exponent notation (`1.5e-7`). A value that is not
//! finite is written `nan`, `inf` or `-inf`. The writer ([`format_row`],
//! [`StatesWriter`]) writes state values and residuals with 12 significant digits (so a
//! value read back is within 1e-11 relative of the one written, apart from the
//! degree/radian conversion) and vertex positions with 4 decimals (1e-4 px).
//!
//! # What the reader accepts
//!
//! [`parse_states`] and [`read_states`] accept `\n` or `\r\n` line ends, a UTF-8 byte
//! order mark, spaces around fields, and a last line with or without a line end; blank
//! lines are allowed only at the end of the file. They reject, with an error naming the
//! file, the line and the column, what was expected and what was found: a header that
//! differs from [`header`], a line with the wrong number of fields (a short last line is
//! reported as a truncated file), a field that does not parse, an unknown status, frame
//! numbers that do not strictly increase, and an empty file. A file holding only the
//! header is valid and has no rows. No input makes them panic.

use std::fmt::Write as _;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::model::{ANIM_NAMES, N_ANIM, N_STATE, N_VERTICES};

/// Number of residual columns (`res_pose`, `res_upper`, `res_mouth`).
pub const N_RESIDUALS: usize = 3;
/// Names of the six pose columns, in state order: rotations (degrees in the file) then
/// translations (model units).
pub const POSE_COLUMNS: [&str; 6] = ["rx", "ry", "rz", "tx", "ty", "tz"];
/// Names of the residual columns.
pub const RESIDUAL_COLUMNS: [&str; N_RESIDUALS] = ["res_pose", "res_upper", "res_mouth"];
/// Index of the first vertex column (`v0_x`).
pub const FIRST_VERTEX_COLUMN: usize = 2 + N_STATE + N_RESIDUALS;
/// Number of fields on every line: `frame`, `status`, the state, the residuals and
/// x, y for every vertex (246).
pub const N_COLUMNS: usize = FIRST_VERTEX_COLUMN + 2 * N_VERTICES;

// The state is the six pose values followed by the animation parameters.
const _: () = assert!(N_STATE == POSE_COLUMNS.len() + N_ANIM);

/// Significant digits written for state values and residuals.
const STATE_DIGITS: i32 = 12;
/// Decimals written for vertex positions (pixels).
const PIXEL_DECIMALS: usize = 4;
/// Longest field value quoted in an error message, in characters.
const MAX_QUOTED: usize = 40;

pub use crate::track::status::{ParseStatusError, Status, STATUS_EXPECTED};

/// One line of `states.csv` / `gt.csv`: the model state of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct StateRow {
    /// Frame number (0-based).
    pub frame: u64,
    /// Tracking status.
    pub status: Status,
    /// rx, ry, rz in **radians** (degrees in the file), tx, ty, tz in model units, then
    /// the animation parameters in the order of [`ANIM_NAMES`].
    pub state: [f64; N_STATE],
    /// Residuals of the pose, upper-face and mouth fits (0 in ground truth).
    pub residuals: [f64; N_RESIDUALS],
    /// Image position (x, y) in pixels of each of the [`N_VERTICES`] vertices.
    pub vertices: Vec<[f64; 2]>,
}

/// Error reading or writing a states file. Every message names the file (and line and
/// column where there is one), says what was expected and what was found.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    /// The file could not be opened, read or written.
    #[error("`{}`: {source}", path.display())]
    Io {
        /// File (or output) concerned.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not UTF-8 text.
    #[error("{file}:{line}: not UTF-8 text; a states file is plain ASCII CSV")]
    NotUtf8 {
        /// File name.
        file: String,
        /// Line of the first invalid byte (1-based).
        line: usize,
    },
    /// The file has no content at all, not even the header.
    #[error(
        "{file}: the file is empty; expected the header line `frame,status,rx,ry,rz,…` \
         and then one line per frame (was the tracker stopped before it wrote anything?)"
    )]
    Empty {
        /// File name.
        file: String,
    },
    /// The header line differs from [`header`].
    #[error(
        "{file}:1: header column {index}: expected {}, found {}; the first line must be \
         exactly the states.csv header `frame,status,rx,ry,rz,tx,ty,tz,<9 animation \
         parameters>,res_pose,res_upper,res_mouth,v0_x,v0_y,…,v{}_x,v{}_y`",
        quote_or_end(expected.as_deref()),
        quote_or_end(found.as_deref()),
        N_VERTICES - 1,
        N_VERTICES - 1
    )]
    Header {
        /// File name.
        file: String,
        /// 0-based index of the first differing column.
        index: usize,
        /// Column name expected there (`None`: the header should end there).
        expected: Option<String>,
        /// Column name found there (`None`: the header ends too early).
        found: Option<String>,
    },
    /// A field does not parse.
    #[error("{file}:{line}: column `{column}`: expected {expected}, found `{value}`")]
    Field {
        /// File name.
        file: String,
        /// Line (1-based; the header is line 1).
        line: usize,
        /// Column name.
        column: String,
        /// The field as found (shortened if long).
        value: String,
        /// What the column must hold.
        expected: &'static str,
    },
    /// A line (other than an incomplete last line) has the wrong number of fields.
    #[error(
        "{file}:{line}: expected {expected} comma-separated fields (one per header column), \
         found {got}"
    )]
    FieldCount {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// Number of fields required ([`N_COLUMNS`]).
        expected: usize,
        /// Number of fields found.
        got: usize,
    },
    /// The last line has too few fields: the file was cut off while being written.
    #[error(
        "{file}:{line}: last line is incomplete ({got} of {expected} fields): the file looks \
         truncated (was the tracker interrupted while writing?); delete that line or \
         re-run the tracker"
    )]
    Truncated {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
        /// Number of fields required ([`N_COLUMNS`]).
        expected: usize,
        /// Number of fields found.
        got: usize,
    },
    /// A blank line before the last frame.
    #[error(
        "{file}:{line}: blank line; a states file has the header on line 1 and then one \
         line per frame, with no blank lines between them: delete it"
    )]
    BlankLine {
        /// File name.
        file: String,
        /// Line (1-based).
        line: usize,
    },
    /// Frame numbers do not strictly increase.
    #[error(
        "{file}:{line}: frame {frame} does not come after frame {previous_frame} on line \
         {previous_line}; frame numbers must strictly increase (sort the rows and remove \
         duplicates)"
    )]
    FrameOrder {
        /// File name.
        file: String,
        /// Line of the offending row (1-based).
        line: usize,
        /// Its frame number.
        frame: u64,
        /// Line of the row before it.
        previous_line: usize,
        /// Frame number of the row before it.
        previous_frame: u64,
    },
    /// A row given to [`StatesWriter::write`] does not have [`N_VERTICES`] vertices.
    #[error("{file}: row for frame {frame} has {got} vertices, expected {expected}")]
    VertexCount {
        /// Output name.
        file: String,
        /// Frame of the row.
        frame: u64,
        /// Number required ([`N_VERTICES`]).
        expected: usize,
        /// Number found.
        got: usize,
    },
}

fn quote_or_end(name: Option<&str>) -> String {
    match name {
        Some(n) => format!("`{n}`"),
        None => "the end of the line".to_owned(),
    }
}

/// Name of column `index` (0-based); `column N` past the last column.
pub fn column_name(index: usize) -> String {
    match index {
        0 => "frame".to_owned(),
        1 => "status".to_owned(),
        i if i < 2 + POSE_COLUMNS.len() => POSE_COLUMNS[i - 2].to_owned(),
        i if i < 2 + N_STATE => ANIM_NAMES[i - 2 - POSE_COLUMNS.len()].to_owned(),
        i if i < FIRST_VERTEX_COLUMN => RESIDUAL_COLUMNS[i - 2 - N_STATE].to_owned(),
        i if i < N_COLUMNS => {
            let v = (i - FIRST_VERTEX_COLUMN) / 2;
            let axis = if (i - FIRST_VERTEX_COLUMN).is_multiple_of(2) {
                'x'
            } else {
                'y'
            };
            format!("v{v}_{axis}")
        }
        i => format!("column {i}"),
    }
}

/// All [`N_COLUMNS`] column names, in file order.
pub fn column_names() -> Vec<String> {
    (0..N_COLUMNS).map(column_name).collect()
}

/// The header line, without a line end.
pub fn header() -> String {
    column_names().join(",")
}

/// Appends `row` to `out` as one line ending in `\n`.
///
/// Rotations are converted to degrees. State values and residuals get 12 significant
/// digits, vertex positions 4 decimals; trailing zeros are dropped. Non-finite values are
/// written `nan`, `inf`, `-inf`. The line always has [`N_COLUMNS`] fields: if `vertices`
/// is shorter than [`N_VERTICES`] the missing positions are written `nan`, and vertices
/// past [`N_VERTICES`] are left out ([`StatesWriter::write`] rejects such rows instead).
pub fn format_row(row: &StateRow, out: &mut String) {
    out.push_str(&row.frame.to_string());
    out.push(',');
    out.push_str(row.status.as_str());
    for (k, &v) in row.state.iter().enumerate() {
        out.push(',');
        push_significant(out, if k < 3 { v.to_degrees() } else { v });
    }
    for &r in &row.residuals {
        out.push(',');
        push_significant(out, r);
    }
    for i in 0..N_VERTICES {
        let [x, y] = row.vertices.get(i).copied().unwrap_or([f64::NAN; 2]);
        out.push(',');
        push_fixed(out, x, PIXEL_DECIMALS);
        out.push(',');
        push_fixed(out, y, PIXEL_DECIMALS);
    }
    out.push('\n');
}

/// Writes `nan`, `inf`, `-inf`; returns false for a finite value.
fn push_non_finite(out: &mut String, v: f64) -> bool {
    if v.is_nan() {
        out.push_str("nan");
    } else if v == f64::INFINITY {
        out.push_str("inf");
    } else if v == f64::NEG_INFINITY {
        out.push_str("-inf");
    } else {
        return false;
    }
    true
}

/// Writes `v` with `decimals` decimals, trailing zeros (and a bare `.`) removed, `-0` as `0`.
fn push_fixed(out: &mut String, v: f64, decimals: usize) {
    if push_non_finite(out, v) {
        return;
    }
    let start = out.len();
    let _ = write!(out, "{v:.decimals$}");
    trim_fraction(out, start);
}

/// Drops trailing zeros of the fraction written since `start`, and `-` from a zero.
fn trim_fraction(out: &mut String, start: usize) {
    if out[start..].contains('.') {
        while out.ends_with('0') {
            out.pop();
        }
        if out.ends_with('.') {
            out.pop();
        }
    }
    if &out[start..] == "-0" {
        out.truncate(start);
        out.push('0');
    }
}

/// Writes `v` with [`STATE_DIGITS`] significant digits, in fixed notation for magnitudes
/// in [1e-4, 1e15) and exponent notation otherwise.
fn push_significant(out: &mut String, v: f64) {
    if push_non_finite(out, v) {
        return;
    }
    if v == 0.0 {
        out.push('0');
        return;
    }
    let a = v.abs();
    if (1e-4..1e15).contains(&a) {
        // floor(log10 a) is in -4..=14 here, so the cast cannot overflow.
        let magnitude = a.log10().floor() as i32;
        let decimals = (STATE_DIGITS - 1 - magnitude).max(0) as usize;
        push_fixed(out, v, decimals);
    } else {
        let start = out.len();
        let _ = write!(out, "{:.*e}", (STATE_DIGITS - 1) as usize, v);
        // Trim zeros at the end of the mantissa: 1.50000e-7 -> 1.5e-7.
        if let Some(e) = out[start..].find('e') {
            let exponent = out.split_off(start + e);
            trim_fraction(out, start);
            out.push_str(&exponent);
        }
    }
}

/// Writes `states.csv` one row at a time.
///
/// [`new`](Self::new) writes the header; every [`write`](Self::write) builds the whole
/// line in memory and hands it to the output with a single `write_all`, so a reader never
/// sees a partly written line from a live writer unless the output itself splits it. The
/// writer refuses rows whose frame does not come after the previous one and rows without
/// exactly [`N_VERTICES`] vertices, so what it writes always reads back. Call
/// [`flush`](Self::flush) or [`finish`](Self::finish) at the end: buffered errors are
/// lost on drop.
pub struct StatesWriter<W: Write> {
    out: W,
    name: String,
    line: String,
    /// Number of lines written, header included.
    lines: usize,
    /// Frame and line of the last row written.
    last: Option<(u64, usize)>,
}

impl<W: Write> StatesWriter<W> {
    /// Wraps `out` and writes the header. Errors name the output `<output>`.
    pub fn new(out: W) -> Result<Self, CsvError> {
        Self::with_name(out, "<output>")
    }

    /// Wraps `out`, naming it `name` in error messages, and writes the header.
    pub fn with_name(out: W, name: impl Into<String>) -> Result<Self, CsvError> {
        let mut w = StatesWriter {
            out,
            name: name.into(),
            line: String::with_capacity(16 * N_COLUMNS),
            lines: 0,
            last: None,
        };
        w.line.push_str(&header());
        w.line.push('\n');
        w.emit()?;
        Ok(w)
    }

    /// Writes one row as one whole line.
    pub fn write(&mut self, row: &StateRow) -> Result<(), CsvError> {
        if row.vertices.len() != N_VERTICES {
            return Err(CsvError::VertexCount {
                file: self.name.clone(),
                frame: row.frame,
                expected: N_VERTICES,
                got: row.vertices.len(),
            });
        }
        let line = self.lines + 1;
        if let Some((previous_frame, previous_line)) = self.last {
            if row.frame <= previous_frame {
                return Err(CsvError::FrameOrder {
                    file: self.name.clone(),
                    line,
                    frame: row.frame,
                    previous_line,
                    previous_frame,
                });
            }
        }
        self.line.clear();
        format_row(row, &mut self.line);
        self.emit()?;
        self.last = Some((row.frame, line));
        Ok(())
    }

    /// Flushes the output.
    pub fn flush(&mut self) -> Result<(), CsvError> {
        self.out.flush().map_err(|source| self.io_error(source))
    }

    /// Flushes and returns the output.
    pub fn finish(mut self) -> Result<W, CsvError> {
        self.flush()?;
        Ok(self.out)
    }

    fn emit(&mut self) -> Result<(), CsvError> {
        match self.out.write_all(self.line.as_bytes()) {
            Ok(()) => {
                self.lines += 1;
                Ok(())
            }
            Err(source) => Err(self.io_error(source)),
        }
    }

    fn io_error(&self, source: std::io::Error) -> CsvError {
        CsvError::Io {
            path: PathBuf::from(&self.name),
            source,
        }
    }
}

impl StatesWriter<std::io::BufWriter<std::fs::File>> {
    /// Continues the states file at `path` that a killed writer left: a partly written
    /// last line is cut off, the rows before it are checked (they must read back), and
    /// new rows are appended after them. Returns the writer and the rows kept. A missing
    /// or empty file is created with its header.
    pub fn resume(path: &Path) -> Result<(Self, Vec<StateRow>), CsvError> {
        let io = |source| CsvError::Io {
            path: path.to_path_buf(),
            source,
        };
        let bytes = match std::fs::read(path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
            Err(e) => return Err(io(e)),
        };
        let whole = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        if whole == 0 {
            return Ok((Self::create(path)?, Vec::new()));
        }
        let rows = match std::str::from_utf8(&bytes[..whole]) {
            Ok(text) => parse_states(text, &path.display().to_string())?,
            Err(e) => {
                let line = bytes[..e.valid_up_to()]
                    .iter()
                    .filter(|&&b| b == b'\n')
                    .count()
                    + 1;
                return Err(CsvError::NotUtf8 {
                    file: path.display().to_string(),
                    line,
                });
            }
        };
        let file = std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(io)?;
        file.set_len(whole as u64).map_err(io)?;
        let mut file = file;
        std::io::Seek::seek(&mut file, std::io::SeekFrom::End(0)).map_err(io)?;
        let lines = rows.len() + 1;
        let w = StatesWriter {
            out: std::io::BufWriter::new(file),
            name: path.display().to_string(),
            line: String::with_capacity(16 * N_COLUMNS),
            lines,
            last: rows.last().map(|r| (r.frame, lines)),
        };
        Ok((w, rows))
    }

    /// Creates (or truncates) the file at `path` and writes the header.
    pub fn create(path: &Path) -> Result<Self, CsvError> {
        let file = std::fs::File::create(path).map_err(|source| CsvError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::with_name(std::io::BufWriter::new(file), path.display().to_string())
    }
}

/// Reads a states file (`states.csv` or `gt.csv`); messages name the file by `path`.
pub fn read_states(path: &Path) -> Result<Vec<StateRow>, CsvError> {
    let bytes = std::fs::read(path).map_err(|source| CsvError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let name = path.display().to_string();
    match std::str::from_utf8(&bytes) {
        Ok(text) => parse_states(text, &name),
        Err(e) => {
            let valid = bytes.get(..e.valid_up_to()).unwrap_or_default();
            let line = valid.iter().filter(|&&b| b == b'\n').count() + 1;
            Err(CsvError::NotUtf8 { file: name, line })
        }
    }
}

/// Parses the text of a states file; `source` is the file name used in messages.
pub fn parse_states(text: &str, source: &str) -> Result<Vec<StateRow>, CsvError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let lines: Vec<&str> = text.lines().collect();
    let Some(last) = lines.iter().rposition(|l| !l.trim().is_empty()) else {
        return Err(CsvError::Empty {
            file: source.to_owned(),
        });
    };
    let mut numbered = lines
        .iter()
        .take(last + 1)
        .enumerate()
        .map(|(i, l)| (i + 1, *l));
    if let Some((line, header_line)) = numbered.next() {
        if header_line.trim().is_empty() {
            return Err(CsvError::BlankLine {
                file: source.to_owned(),
                line,
            });
        }
        check_header(header_line, source)?;
    }
    let mut rows = Vec::with_capacity(last);
    let mut previous: Option<(u64, usize)> = None;
    let mut fields = Vec::with_capacity(N_COLUMNS);
    for (line_no, line) in numbered {
        if line.trim().is_empty() {
            return Err(CsvError::BlankLine {
                file: source.to_owned(),
                line: line_no,
            });
        }
        fields.clear();
        fields.extend(line.split(',').map(str::trim));
        let row = parse_row(&fields, source, line_no, line_no == last + 1)?;
        if let Some((previous_frame, previous_line)) = previous {
            if row.frame <= previous_frame {
                return Err(CsvError::FrameOrder {
                    file: source.to_owned(),
                    line: line_no,
                    frame: row.frame,
                    previous_line,
                    previous_frame,
                });
            }
        }
        previous = Some((row.frame, line_no));
        rows.push(row);
    }
    Ok(rows)
}

fn check_header(line: &str, file: &str) -> Result<(), CsvError> {
    let mut found = line.split(',').map(str::trim);
    let mut index = 0;
    loop {
        let expected = (index < N_COLUMNS).then(|| column_name(index));
        match (expected, found.next()) {
            (None, None) => return Ok(()),
            (Some(e), Some(g)) if e == g => index += 1,
            (expected, got) => {
                return Err(CsvError::Header {
                    file: file.to_owned(),
                    index,
                    expected,
                    found: got.map(shorten),
                })
            }
        }
    }
}

fn shorten(value: &str) -> String {
    if value.chars().count() <= MAX_QUOTED {
        value.to_owned()
    } else {
        let mut s: String = value.chars().take(MAX_QUOTED).collect();
        s.push('…');
        s
    }
}

const NUMBER_EXPECTED: &str = "a number";
const FRAME_EXPECTED: &str = "a frame number (an integer, 0 or more)";

/// Parses the fields of one data line (already split and trimmed).
fn parse_row(
    fields: &[&str],
    file: &str,
    line: usize,
    is_last: bool,
) -> Result<StateRow, CsvError> {
    if fields.len() != N_COLUMNS {
        let (expected, got, file) = (N_COLUMNS, fields.len(), file.to_owned());
        return Err(if is_last && got < expected {
            CsvError::Truncated {
                file,
                line,
                expected,
                got,
            }
        } else {
            CsvError::FieldCount {
                file,
                line,
                expected,
                got,
            }
        });
    }
    let field_error = |column: usize, expected: &'static str| CsvError::Field {
        file: file.to_owned(),
        line,
        column: column_name(column),
        value: shorten(fields.get(column).copied().unwrap_or_default()),
        expected,
    };
    let number = |column: usize| -> Result<f64, CsvError> {
        fields
            .get(column)
            .and_then(|s| s.parse::<f64>().ok())
            .ok_or_else(|| field_error(column, NUMBER_EXPECTED))
    };

    let frame = fields
        .first()
        .and_then(|s| s.parse::<u64>().ok())
        .ok_or_else(|| field_error(0, FRAME_EXPECTED))?;
    let status = fields
        .get(1)
        .and_then(|s| s.parse::<Status>().ok())
        .ok_or_else(|| field_error(1, STATUS_EXPECTED))?;
    let mut state = [0.0; N_STATE];
    for (k, slot) in state.iter_mut().enumerate() {
        let v = number(2 + k)?;
        *slot = if k < 3 { v.to_radians() } else { v };
    }
    let mut residuals = [0.0; N_RESIDUALS];
    for (k, slot) in residuals.iter_mut().enumerate() {
        *slot = number(2 + N_STATE + k)?;
    }
    let mut vertices = Vec::with_capacity(N_VERTICES);
    for i in 0..N_VERTICES {
        let c = FIRST_VERTEX_COLUMN + 2 * i;
        vertices.push([number(c)?, number(c + 1)?]);
    }
    Ok(StateRow {
        frame,
        status,
        state,
        residuals,
        vertices,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const HEADER_25: &str = "frame,status,rx,ry,rz,tx,ty,tz,upper_lip_raiser,jaw_drop,\
        mouth_stretch,lip_corner_depressor,brow_lowerer,outer_brow_raiser,eyes_closed,\
        eyeball_yaw_left,eyeball_yaw_right,res_pose,res_upper,res_mouth,v0_x,v0_y,v1_x,v1_y,v2_x";

    fn row(frame: u64, status: Status) -> StateRow {
        let f = frame as f64;
        let mut state = [0.0; N_STATE];
        for (k, s) in state.iter_mut().enumerate() {
            *s = (k as f64 + 1.0) * 0.0123 * (f + 1.0) * if k % 2 == 0 { 1.0 } else { -1.0 };
        }
        StateRow {
            frame,
            status,
            state,
            residuals: [0.5 + f, 1.25e-7, 3.0e12],
            vertices: (0..N_VERTICES)
                .map(|i| [100.0 + i as f64 * 1.2345 + f, 200.0 - i as f64 * 0.5])
                .collect(),
        }
    }

    #[test]
    fn resume_cuts_a_partial_line_and_appends() {
        let dir = std::env::temp_dir().join(format!("ft-csv-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("states.csv");
        // A writer killed in the middle of row 2: rows 0 and 1 whole, then half a line.
        let mut text = text_of(&[row(0, Status::Init), row(1, Status::Tracked)]);
        let mut third = String::new();
        format_row(&row(2, Status::Tracked), &mut third);
        text.push_str(&third[..third.len() / 2]);
        std::fs::write(&path, &text).unwrap();
        let (mut w, kept) = StatesWriter::resume(&path).unwrap();
        assert_eq!(kept.iter().map(|r| r.frame).collect::<Vec<_>>(), [0, 1]);
        // Frame order holds across the restart.
        assert!(matches!(
            w.write(&row(1, Status::Tracked)),
            Err(CsvError::FrameOrder { frame: 1, .. })
        ));
        w.write(&row(2, Status::Lost)).unwrap();
        w.finish().unwrap();
        let back = read_states(&path).unwrap();
        assert_eq!(back.iter().map(|r| r.frame).collect::<Vec<_>>(), [0, 1, 2]);
        assert_eq!(back[2].status, Status::Lost);
        // No file yet: created with its header.
        std::fs::remove_file(&path).unwrap();
        let (w, kept) = StatesWriter::resume(&path).unwrap();
        assert!(kept.is_empty());
        w.finish().unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), header() + "\n");
        // A damaged row before the cut is one clear error naming the file and line.
        std::fs::write(&path, header() + "\n0,init,x\n").unwrap();
        let err = StatesWriter::resume(&path).err().unwrap().to_string();
        assert!(err.contains("states.csv:2:"), "{err}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    fn text_of(rows: &[StateRow]) -> String {
        let mut s = header();
        s.push('\n');
        for r in rows {
            format_row(r, &mut s);
        }
        s
    }

    /// Equal to `rel` relative (absolute below 1), NaN equal to NaN.
    fn close(a: f64, b: f64, rel: f64) -> bool {
        (a.is_nan() && b.is_nan()) || a == b || (a - b).abs() <= rel * a.abs().max(1.0)
    }

    fn assert_rows_close(a: &StateRow, b: &StateRow, state_rel: f64, px: f64) {
        assert_eq!(a.frame, b.frame);
        assert_eq!(a.status, b.status);
        for k in 0..N_STATE {
            assert!(
                close(a.state[k], b.state[k], state_rel),
                "state {k}: {} vs {}",
                a.state[k],
                b.state[k]
            );
        }
        for k in 0..N_RESIDUALS {
            assert!(
                close(a.residuals[k], b.residuals[k], state_rel),
                "residual {k}"
            );
        }
        assert_eq!(a.vertices.len(), b.vertices.len());
        for (va, vb) in a.vertices.iter().zip(&b.vertices) {
            for c in 0..2 {
                assert!(
                    (va[c].is_nan() && vb[c].is_nan())
                        || va[c] == vb[c]
                        || (va[c] - vb[c]).abs() <= px,
                    "{va:?} vs {vb:?}"
                );
            }
        }
    }

    fn data_line(frame: u64) -> String {
        let mut s = String::new();
        format_row(&row(frame, Status::Tracked), &mut s);
        s
    }

    /// A file with frames 0, 1, 2 where line `line_no` (1-based; 1 = header) is replaced.
    fn with_line(line_no: usize, replacement: &str) -> String {
        let mut lines: Vec<String> = vec![header()];
        lines.extend((0..3).map(|f| data_line(f).trim_end().to_owned()));
        lines[line_no - 1] = replacement.to_owned();
        lines.join("\n") + "\n"
    }

    fn replace_field(line: &str, column: usize, value: &str) -> String {
        let mut f: Vec<&str> = line.trim_end().split(',').collect();
        f[column] = value;
        f.join(",")
    }

    #[test]
    fn header_columns() {
        let h = header();
        assert!(h.starts_with(HEADER_25), "{h}");
        assert_eq!(h.split(',').count(), 246);
        assert_eq!(N_COLUMNS, 20 + 226);
        assert!(h.ends_with(",v112_x,v112_y"));
        assert_eq!(column_names().len(), N_COLUMNS);
        assert_eq!(column_name(3), "ry");
        assert_eq!(column_name(FIRST_VERTEX_COLUMN + 5), "v2_y");
    }

    #[test]
    fn status_words() {
        for s in Status::ALL {
            assert_eq!(s.as_str().parse::<Status>(), Ok(s));
            assert_eq!(s.to_string(), s.as_str());
            let json = serde_json::to_string(&s).unwrap();
            assert_eq!(json, format!("\"{}\"", s.as_str()));
            assert_eq!(serde_json::from_str::<Status>(&json).unwrap(), s);
        }
        let e = "Tracked".parse::<Status>().unwrap_err();
        assert_eq!(e, ParseStatusError("Tracked".into()));
        assert!(e.to_string().contains("`tracked`"));
    }

    #[test]
    fn round_trip() {
        let mut rows: Vec<StateRow> = Status::ALL
            .iter()
            .enumerate()
            .map(|(i, &s)| row(i as u64 * 3, s))
            .collect();
        // Awkward values: tiny, huge, negative zero, non-finite, exact degrees.
        rows[1].state[0] = 1e-12;
        rows[1].state[1] = -123456.789;
        rows[1].state[2] = 179.5f64.to_radians();
        rows[1].state[3] = -0.0;
        rows[1].state[4] = 1e20;
        rows[1].state[5] = f64::NAN;
        rows[1].state[6] = f64::INFINITY;
        rows[1].state[7] = f64::NEG_INFINITY;
        rows[1].state[8] = 0.1 + 0.2;
        rows[1].residuals = [f64::MIN_POSITIVE, f64::MAX, -7.0e-5];
        rows[2].vertices[0] = [f64::NAN, f64::INFINITY];
        rows[2].vertices[1] = [-0.00001, 1e9 + 0.25];
        let text = text_of(&rows);
        let back = parse_states(&text, "states.csv").unwrap();
        assert_eq!(back.len(), rows.len());
        for (a, b) in rows.iter().zip(&back) {
            assert_rows_close(a, b, 1e-9, 5e-5 + 1e-9);
        }
        // Without the final line end too.
        let back2 = parse_states(text.trim_end(), "states.csv").unwrap();
        assert_eq!(back.len(), back2.len());
        for (a, b) in back.iter().zip(&back2) {
            assert_rows_close(a, b, 0.0, 0.0);
        }
        // Writing what was read gives the same text.
        assert_eq!(text_of(&back), text);
    }

    #[test]
    fn number_formats() {
        let fmt = |v: f64| {
            let mut s = String::new();
            push_significant(&mut s, v);
            s
        };
        assert_eq!(fmt(0.0), "0");
        assert_eq!(fmt(-0.0), "0");
        assert_eq!(fmt(1.5), "1.5");
        assert_eq!(fmt(-2.0), "-2");
        assert_eq!(fmt(0.1 + 0.2), "0.3");
        assert_eq!(fmt(1.25e-7), "1.25e-7");
        assert_eq!(fmt(3e20), "3e20");
        assert_eq!(fmt(f64::NAN), "nan");
        assert_eq!(fmt(f64::INFINITY), "inf");
        assert_eq!(fmt(f64::NEG_INFINITY), "-inf");
        assert_eq!(fmt(123.456789012345), "123.456789012");
        let mut s = String::new();
        push_fixed(&mut s, 312.50004, 4);
        s.push(' ');
        push_fixed(&mut s, -0.00001, 4);
        s.push(' ');
        push_fixed(&mut s, 7.0, 4);
        assert_eq!(s, "312.5 0 7");
    }

    #[test]
    fn format_row_pads_missing_vertices() {
        let mut r = row(4, Status::Lost);
        r.vertices.truncate(2);
        let mut s = String::new();
        format_row(&r, &mut s);
        assert!(s.ends_with(",nan,nan\n"));
        assert_eq!(s.trim_end().split(',').count(), N_COLUMNS);
        r.vertices = vec![[1.0, 2.0]; N_VERTICES + 5];
        s.clear();
        format_row(&r, &mut s);
        assert_eq!(s.trim_end().split(',').count(), N_COLUMNS);
    }

    #[test]
    fn rotations_are_degrees_in_file() {
        let mut r = row(0, Status::Init);
        r.state[0] = 90f64.to_radians();
        r.state[1] = -0.5f64.to_radians();
        r.state[3] = 0.25;
        let mut s = String::new();
        format_row(&r, &mut s);
        let f: Vec<&str> = s.split(',').collect();
        assert_eq!(&f[..4], &["0", "init", "90", "-0.5"]);
        assert_eq!(f[5], "0.25");
    }

    /// Records each `write` call, to check each row reaches the output in one piece.
    struct Chunks(Vec<Vec<u8>>);
    impl Write for Chunks {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0.push(buf.to_vec());
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn writer_writes_whole_lines() {
        let mut w = StatesWriter::new(Chunks(Vec::new())).unwrap();
        let rows = [
            row(0, Status::Init),
            row(1, Status::Tracked),
            row(5, Status::Lost),
        ];
        for r in &rows {
            w.write(r).unwrap();
        }
        let chunks = w.finish().unwrap().0;
        assert_eq!(chunks.len(), 4);
        assert_eq!(chunks[0], format!("{}\n", header()).into_bytes());
        for (c, r) in chunks[1..].iter().zip(&rows) {
            let line = std::str::from_utf8(c).unwrap();
            assert_eq!(line.matches('\n').count(), 1);
            assert!(line.ends_with('\n'));
            let mut expected = String::new();
            format_row(r, &mut expected);
            assert_eq!(line, expected);
        }
        let text: Vec<u8> = chunks.concat();
        let back = parse_states(std::str::from_utf8(&text).unwrap(), "x").unwrap();
        assert_eq!(back.len(), 3);
        assert_rows_close(&back[2], &rows[2], 1e-9, 5e-5);
    }

    #[test]
    fn writer_rejects_bad_rows() {
        let mut w = StatesWriter::with_name(Vec::new(), "out.csv").unwrap();
        w.write(&row(3, Status::Init)).unwrap();
        let e = w.write(&row(3, Status::Tracked)).unwrap_err();
        assert!(matches!(
            e,
            CsvError::FrameOrder {
                line: 3,
                frame: 3,
                previous_line: 2,
                previous_frame: 3,
                ..
            }
        ));
        assert!(e
            .to_string()
            .starts_with("out.csv:3: frame 3 does not come after frame 3 on line 2"));
        let mut short = row(4, Status::Tracked);
        short.vertices.pop();
        let e = w.write(&short).unwrap_err();
        assert!(matches!(
            e,
            CsvError::VertexCount {
                frame: 4,
                expected: 113,
                got: 112,
                ..
            }
        ));
        w.write(&row(4, Status::Tracked)).unwrap();
        let out = w.finish().unwrap();
        let back = parse_states(std::str::from_utf8(&out).unwrap(), "out.csv").unwrap();
        assert_eq!(back.iter().map(|r| r.frame).collect::<Vec<_>>(), [3, 4]);
    }

    #[test]
    fn writer_reports_io_errors() {
        struct Broken;
        impl Write for Broken {
            fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
                Err(std::io::Error::other("disk full"))
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Err(std::io::Error::other("disk full"))
            }
        }
        let e = StatesWriter::with_name(Broken, "states.csv").err().unwrap();
        assert_eq!(e.to_string(), "`states.csv`: disk full");
    }

    fn temp_path(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("facetrack-states-{}-{name}", std::process::id()))
    }

    #[test]
    fn file_round_trip_and_io_errors() {
        let path = temp_path("rt.csv");
        let rows = [row(0, Status::Init), row(1, Status::Reacquired)];
        let mut w = StatesWriter::create(&path).unwrap();
        for r in &rows {
            w.write(r).unwrap();
        }
        w.flush().unwrap();
        drop(w);
        let back = read_states(&path).unwrap();
        assert_eq!(back.len(), 2);
        assert_rows_close(&back[1], &rows[1], 1e-9, 5e-5);

        std::fs::write(&path, b"frame,status\n\xff\xfe").unwrap();
        let e = read_states(&path).unwrap_err();
        assert!(matches!(e, CsvError::NotUtf8 { line: 2, .. }), "{e}");
        std::fs::remove_file(&path).unwrap();

        let e = read_states(&path).unwrap_err();
        assert!(matches!(e, CsvError::Io { .. }));
        assert!(e.to_string().contains("facetrack-states-"), "{e}");
        let e = StatesWriter::create(&path.join("no/such/dir.csv"))
            .err()
            .unwrap();
        assert!(matches!(e, CsvError::Io { .. }));
    }

    #[test]
    fn accepts_crlf_bom_spaces_trailing_blank_lines() {
        let text = text_of(&[row(0, Status::Init), row(1, Status::Tracked)]);
        let expected = parse_states(&text, "a").unwrap();
        let crlf = text.replace('\n', "\r\n");
        assert_eq!(parse_states(&crlf, "a").unwrap(), expected);
        let bom = format!("\u{feff}{text}\n\n  \n");
        assert_eq!(parse_states(&bom, "a").unwrap(), expected);
        let spaced = text.replace(',', " , ");
        assert_eq!(parse_states(&spaced, "a").unwrap(), expected);
        // Header only: valid, no rows.
        assert!(parse_states(&header(), "a").unwrap().is_empty());
        assert!(parse_states(&format!("{}\n", header()), "a")
            .unwrap()
            .is_empty());
    }

    #[test]
    fn error_wrong_header() {
        let bad = header().replacen(",ry,", ",yaw,", 1);
        let e = parse_states(&with_line(1, &bad), "gt.csv").unwrap_err();
        match &e {
            CsvError::Header {
                file,
                index,
                expected,
                found,
            } => {
                assert_eq!(file, "gt.csv");
                assert_eq!(*index, 3);
                assert_eq!(expected.as_deref(), Some("ry"));
                assert_eq!(found.as_deref(), Some("yaw"));
            }
            other => panic!("{other:?}"),
        }
        assert!(
            e.to_string()
                .starts_with("gt.csv:1: header column 3: expected `ry`, found `yaw`;"),
            "{e}"
        );
        // Too short and too long.
        let e = parse_states("frame,status,rx\n", "gt.csv").unwrap_err();
        assert!(matches!(
            &e,
            CsvError::Header {
                index: 3,
                found: None,
                ..
            }
        ));
        assert!(
            e.to_string()
                .contains("expected `ry`, found the end of the line"),
            "{e}"
        );
        let e = parse_states(&format!("{},extra\n", header()), "gt.csv").unwrap_err();
        assert!(matches!(
            &e,
            CsvError::Header {
                index: 246,
                expected: None,
                ..
            }
        ));
        assert!(
            e.to_string()
                .contains("expected the end of the line, found `extra`"),
            "{e}"
        );
        // Some other file entirely.
        let e = parse_states("a;b;c\n1;2;3\n", "x.csv").unwrap_err();
        assert!(e
            .to_string()
            .starts_with("x.csv:1: header column 0: expected `frame`, found `a;b;c`"));
    }

    #[test]
    fn error_non_numeric_field() {
        let line = replace_field(&data_line(1), 3, "abc");
        let e = parse_states(&with_line(3, &line), "gt.csv").unwrap_err();
        assert_eq!(
            e.to_string(),
            "gt.csv:3: column `ry`: expected a number, found `abc`"
        );
        let line = replace_field(&data_line(1), FIRST_VERTEX_COLUMN + 3, "");
        let e = parse_states(&with_line(3, &line), "gt.csv").unwrap_err();
        assert_eq!(
            e.to_string(),
            "gt.csv:3: column `v1_y`: expected a number, found ``"
        );
        let long = "9".repeat(30) + &"x".repeat(30);
        let line = replace_field(&data_line(1), 10, &long);
        let e = parse_states(&with_line(3, &line), "gt.csv").unwrap_err();
        match e {
            CsvError::Field { column, value, .. } => {
                assert_eq!(column, "mouth_stretch");
                assert_eq!(value.chars().count(), MAX_QUOTED + 1);
            }
            other => panic!("{other:?}"),
        }
        for bad in ["-1", "1.5", "x", ""] {
            let line = replace_field(&data_line(1), 0, bad);
            let e = parse_states(&with_line(3, &line), "s.csv").unwrap_err();
            assert_eq!(
                e.to_string(),
                format!("s.csv:3: column `frame`: expected {FRAME_EXPECTED}, found `{bad}`")
            );
        }
    }

    #[test]
    fn error_unknown_status() {
        let line = replace_field(&data_line(1), 1, "Tracked");
        let e = parse_states(&with_line(3, &line), "states.csv").unwrap_err();
        assert_eq!(
            e.to_string(),
            "states.csv:3: column `status`: expected one of `init`, `tracked`, `lost`, \
             `reacquired`, `gt`, `corrected`, found `Tracked`"
        );
    }

    #[test]
    fn error_field_count() {
        let line = data_line(1).trim_end().to_owned() + ",1";
        let e = parse_states(&with_line(3, &line), "s.csv").unwrap_err();
        assert!(matches!(
            e,
            CsvError::FieldCount {
                line: 3,
                expected: 246,
                got: 247,
                ..
            }
        ));
        assert!(e
            .to_string()
            .starts_with("s.csv:3: expected 246 comma-separated fields"));
        // A short line that is not the last one is a field-count error, not truncation.
        let short: String = data_line(1)
            .split(',')
            .take(100)
            .collect::<Vec<_>>()
            .join(",");
        let e = parse_states(&with_line(3, &short), "s.csv").unwrap_err();
        assert!(
            matches!(
                e,
                CsvError::FieldCount {
                    line: 3,
                    got: 100,
                    ..
                }
            ),
            "{e}"
        );
        // A long last line is a field-count error too.
        let e = parse_states(&with_line(4, &line), "s.csv").unwrap_err();
        assert!(
            matches!(
                e,
                CsvError::FieldCount {
                    line: 4,
                    got: 247,
                    ..
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn error_truncated_last_line() {
        let full = text_of(&[row(0, Status::Init), row(1, Status::Tracked)]);
        // Cut the last line in the middle, at a comma and just after one.
        let cut = full.len() - 700;
        let cut = full[..cut].rfind(',').unwrap();
        for text in [
            &full[..cut],
            &full[..cut + 1],
            &format!("{}\n", &full[..cut]),
        ] {
            let e = parse_states(text, "states.csv").unwrap_err();
            match &e {
                CsvError::Truncated {
                    line,
                    expected,
                    got,
                    ..
                } => {
                    assert_eq!((*line, *expected), (3, 246));
                    assert!(*got < 246);
                }
                other => panic!("{other:?}"),
            }
            assert!(
                e.to_string()
                    .starts_with("states.csv:3: last line is incomplete"),
                "{e}"
            );
            assert!(e.to_string().contains("truncated"));
        }
    }

    #[test]
    fn error_frames_not_increasing() {
        for frame in [0, 1] {
            let line = replace_field(&data_line(2), 0, &frame.to_string());
            let e = parse_states(&with_line(4, &line), "gt.csv").unwrap_err();
            assert!(
                matches!(
                    e,
                    CsvError::FrameOrder {
                        line: 4,
                        previous_line: 3,
                        previous_frame: 1,
                        ..
                    }
                ),
                "{e}"
            );
            assert_eq!(
                e.to_string(),
                format!(
                    "gt.csv:4: frame {frame} does not come after frame 1 on line 3; frame \
                     numbers must strictly increase (sort the rows and remove duplicates)"
                )
            );
        }
    }

    #[test]
    fn error_empty_and_blank_lines() {
        for text in ["", "\n", " \r\n\n\t\n", "\u{feff}"] {
            let e = parse_states(text, "gt.csv").unwrap_err();
            assert!(
                matches!(&e, CsvError::Empty { file } if file == "gt.csv"),
                "{e:?}"
            );
            assert!(e.to_string().starts_with("gt.csv: the file is empty"));
        }
        let text = with_line(3, "");
        let e = parse_states(&text, "gt.csv").unwrap_err();
        assert!(matches!(e, CsvError::BlankLine { line: 3, .. }), "{e}");
        let e = parse_states(&format!("\n{}", with_line(1, &header())), "gt.csv").unwrap_err();
        assert!(matches!(e, CsvError::BlankLine { line: 1, .. }), "{e}");
    }

    #[test]
    fn never_panics_on_damaged_input() {
        let text = text_of(&[row(0, Status::Init), row(1, Status::Tracked)]);
        // Every prefix (at char boundaries).
        for cut in (0..=text.len()).filter(|&i| text.is_char_boundary(i)) {
            let _ = parse_states(&text[..cut], "p");
        }
        // Single-byte damage at many positions.
        let bytes = text.as_bytes();
        for pos in (0..bytes.len()).step_by(7) {
            for b in [b',', b'\n', b'x', b'-', b'.', b'e', b' '] {
                let mut damaged = bytes.to_vec();
                damaged[pos] = b;
                if let Ok(t) = std::str::from_utf8(&damaged) {
                    let _ = parse_states(t, "p");
                }
            }
        }
        // Odd content.
        for t in [",", ",,,,\n,,,", "\r", "é,ü\n\u{0}", "frame\u{feff},status"] {
            let _ = parse_states(t, "p");
        }
    }
}
