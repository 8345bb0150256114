//! Initialisation files (`init.ron`): the state b0 of frame 0 and the person's shape.
//!
//! ```ron
//! Init(
//!     rotation_deg: (0.0, 5.0, 0.0),   // rx, ry, rz in degrees (see model::camera)
//!     translation: (0.0, 0.1, 4.3),    // tx, ty, tz in model units
//!     animation: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], // the 9 parameters
//!     shape_units: [0.0, ...],         // up to 14 shape unit values (missing = 0)
//!     camera: Some((focal: 640.0, cx: 319.5, cy: 239.5)), // None: focal = image width
//! )
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::model::{Camera, State, N_ANIM, N_STATE};

/// Errors reading or writing init files.
#[derive(Debug, Error)]
pub enum InitError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The RON is malformed or has the wrong fields.
    #[error("{path}:{line}:{col}: {message} (expected an `Init(rotation_deg: (..), translation: (..), animation: [..9 values], shape_units: [..], camera: None)` file)")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        col: usize,
        /// What the parser said.
        message: String,
    },
    /// A value is out of its valid range.
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong and what to do.
        message: String,
    },
}

/// The contents of an init file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename = "Init", deny_unknown_fields)]
pub struct Init {
    /// rx, ry, rz in degrees.
    pub rotation_deg: (f64, f64, f64),
    /// tx, ty, tz in model units (tz > 0 is the distance to the camera).
    pub translation: (f64, f64, f64),
    /// The 9 animation parameters.
    #[serde(default)]
    pub animation: Vec<f64>,
    /// Shape unit values (missing ones are 0).
    #[serde(default)]
    pub shape_units: Vec<f64>,
    /// The camera; `None` uses the default for the video size.
    #[serde(default)]
    pub camera: Option<Camera>,
}

impl Init {
    /// An init from a state (radians inside) and shape.
    pub fn from_state(b: &State, shape_units: &[f64], camera: Option<Camera>) -> Self {
        Self {
            rotation_deg: (b[0].to_degrees(), b[1].to_degrees(), b[2].to_degrees()),
            translation: (b[3], b[4], b[5]),
            animation: b[6..].to_vec(),
            shape_units: shape_units.to_vec(),
            camera,
        }
    }

    /// The state b0 (radians).
    pub fn state(&self) -> State {
        let mut b = [0.0; N_STATE];
        b[0] = self.rotation_deg.0.to_radians();
        b[1] = self.rotation_deg.1.to_radians();
        b[2] = self.rotation_deg.2.to_radians();
        b[3] = self.translation.0;
        b[4] = self.translation.1;
        b[5] = self.translation.2;
        for (i, a) in self.animation.iter().take(N_ANIM).enumerate() {
            b[6 + i] = *a;
        }
        b
    }

    /// Reads and validates an init file.
    pub fn read(path: &Path) -> Result<Self, InitError> {
        let text = std::fs::read_to_string(path).map_err(|source| InitError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and validates init text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, InitError> {
        let init: Init = ron::from_str(text).map_err(|e| InitError::Parse {
            path: path.to_path_buf(),
            line: e.span.start.line,
            col: e.span.start.col,
            message: e.code.to_string(),
        })?;
        // Range errors name the line of the field they are about (the first line that
        // has `field:`), so that the message points into the file.
        let invalid = |field: &str, message: String| InitError::Invalid {
            path: path.to_path_buf(),
            message: match field_line(text, field) {
                Some(line) => format!("line {line}: {message}"),
                None => message,
            },
        };
        if init.animation.len() > N_ANIM {
            return Err(invalid(
                "animation",
                format!(
                    "`animation` has {} values; the tracker has {N_ANIM} animation parameters: remove the extra values",
                    init.animation.len()
                ),
            ));
        }
        let fields: [(&str, Vec<f64>); 4] = [
            (
                "rotation_deg",
                vec![
                    init.rotation_deg.0,
                    init.rotation_deg.1,
                    init.rotation_deg.2,
                ],
            ),
            (
                "translation",
                vec![init.translation.0, init.translation.1, init.translation.2],
            ),
            ("animation", init.animation.clone()),
            ("shape_units", init.shape_units.clone()),
        ];
        for (field, values) in &fields {
            if let Some((i, v)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(invalid(
                    field,
                    format!(
                        "`{field}` value {} of {} is {v}: every value must be a finite number",
                        i + 1,
                        values.len()
                    ),
                ));
            }
        }
        let b = init.state();
        if b[5] <= 0.0 {
            return Err(invalid(
                "translation",
                format!(
                    "translation tz = {} puts the face behind the camera: tz is the distance to the camera and must be > 0",
                    b[5]
                ),
            ));
        }
        if let Some(c) = init.camera {
            if !(c.focal > 0.0 && c.focal.is_finite() && c.cx.is_finite() && c.cy.is_finite()) {
                return Err(invalid(
                    "camera",
                    format!(
                        "camera focal length must be > 0 and finite and cx, cy finite, found focal {}, cx {}, cy {}",
                        c.focal, c.cx, c.cy
                    ),
                ));
            }
        }
        Ok(init)
    }

    /// Writes the init file.
    pub fn write(&self, path: &Path) -> Result<(), InitError> {
        let text =
            ron::ser::to_string_pretty(self, ron::ser::PrettyConfig::default()).map_err(|e| {
                InitError::Invalid {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                }
            })?;
        std::fs::write(path, text + "\n").map_err(|source| InitError::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// The 1-based line of the first `field:` in `text` (outside `//` comments), if any.
fn field_line(text: &str, field: &str) -> Option<usize> {
    text.lines()
        .position(|l| {
            let code = l.split("//").next().unwrap_or("");
            code.match_indices(field).any(|(i, _)| {
                let before = code[..i].chars().next_back();
                let after = code[i + field.len()..].trim_start();
                !before.is_some_and(|c| c.is_alphanumeric() || c == '_') && after.starts_with(':')
            })
        })
        .map(|i| i + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let mut b = [0.0; N_STATE];
        b[1] = 0.1;
        b[5] = 4.5;
        b[7] = 0.3;
        let init = Init::from_state(&b, &[0.1, -0.2], None);
        let dir = std::env::temp_dir().join(format!("ft-init-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("init.ron");
        init.write(&p).unwrap();
        let back = Init::read(&p).unwrap();
        let bb = back.state();
        for i in 0..N_STATE {
            assert!((bb[i] - b[i]).abs() < 1e-12);
        }
        assert_eq!(back.shape_units, vec![0.1, -0.2]);

        let e = Init::parse(
            "Init(rotation_deg: (0, 0, 0), translation: (0, 0, 4), colour: 1)",
            &p,
        )
        .unwrap_err();
        assert!(matches!(e, InitError::Parse { line: 1, .. }), "{e}");
        let e =
            Init::parse("Init(rotation_deg: (0, 0, 0), translation: (0, 0, -4))", &p).unwrap_err();
        assert!(e.to_string().contains("behind the camera"), "{e}");
        let e = Init::parse(
            "Init(\n rotation_deg: (0, 0),\n translation: (0, 0, 4))",
            &p,
        )
        .unwrap_err();
        assert!(matches!(e, InitError::Parse { line: 2, .. }), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
