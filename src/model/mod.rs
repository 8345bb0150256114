//! The Candide-3 face model: file parsing, geometry `g(b)`, pose and projection.
//!
//! `g = g_base + S·σ + A·τ_a`: `g_base` are the 113 vertices of the file, `S` its 14 shape
//! units (static per person, `σ`), `A` the animation units selected by a [`ParamMap`] (the
//! 9 tracked parameters `τ_a`). The state `b ∈ R^15 = [θx, θy, θz, tx, ty, tz, τ_a]` then
//! rotates, translates and projects the model (see [`camera`] for every convention).

pub mod camera;
pub mod wfm;

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use thiserror::Error;

pub use camera::{euler_from_rotation, rotation, Camera};
pub use wfm::{parse_wfm, read_wfm, Unit, Wfm, WfmError};

/// Number of Candide-3 vertices.
pub const N_VERTICES: usize = 113;
/// Number of animation parameters tracked.
pub const N_ANIM: usize = 9;
/// Number of pose parameters (3 rotations, 3 translations).
pub const N_POSE: usize = 6;
/// State length: rx, ry, rz (radians), tx, ty, tz (model units), 9 animation parameters.
pub const N_STATE: usize = N_POSE + N_ANIM;
/// Column names of the animation parameters, in state order.
pub const ANIM_NAMES: [&str; N_ANIM] = [
    "upper_lip_raiser",
    "jaw_drop",
    "mouth_stretch",
    "lip_corner_depressor",
    "brow_lowerer",
    "outer_brow_raiser",
    "eyes_closed",
    "eyeball_yaw_left",
    "eyeball_yaw_right",
];
/// Names of all 15 state entries, in order (as in states.csv).
pub const STATE_NAMES: [&str; N_STATE] = [
    "rx",
    "ry",
    "rz",
    "tx",
    "ty",
    "tz",
    "upper_lip_raiser",
    "jaw_drop",
    "mouth_stretch",
    "lip_corner_depressor",
    "brow_lowerer",
    "outer_brow_raiser",
    "eyes_closed",
    "eyeball_yaw_left",
    "eyeball_yaw_right",
];

/// The state vector b.
pub type State = [f64; N_STATE];

/// Errors of the model module.
#[derive(Debug, Error)]
pub enum ModelError {
    /// The `.wfm` file is unreadable or malformed.
    #[error(transparent)]
    Wfm(#[from] WfmError),
    /// No model file was found.
    #[error("no Candide-3 model file found; looked at: {}. Give one with --model PATH or FACETRACK_MODEL=PATH (Candide-3.1.6, candide3.wfm)", looked.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))]
    NotFound {
        /// Every place looked at, in order.
        looked: Vec<PathBuf>,
    },
    /// A parameter names a unit the model does not have.
    #[error("{file}: the model has no animation unit named `{unit}` (for parameter `{param}`); units are named like `AUV11`, `FAP23` or by description, e.g. `Jaw drop`")]
    UnknownUnit {
        /// The model file.
        file: String,
        /// The parameter.
        param: String,
        /// The unit name asked for.
        unit: String,
    },
    /// The model does not have the Candide-3 layout the tracker relies on.
    #[error("{file}: expected a Candide-3 model with {expected} {what}, found {found}")]
    Layout {
        /// The model file.
        file: String,
        /// What was counted.
        what: &'static str,
        /// Expected count.
        expected: usize,
        /// Found count.
        found: usize,
    },
}

/// Finds the model file: `explicit` (a flag or graph parameter) if given, else
/// `FACETRACK_MODEL`, else `models/candide3.wfm`, else `../shared/models/candide3.wfm`
/// (each relative to the current directory and then to this crate's source folder).
pub fn resolve_model_path(explicit: Option<&Path>) -> Result<PathBuf, ModelError> {
    let mut looked = Vec::new();
    if let Some(p) = explicit {
        if p.is_file() {
            return Ok(p.to_path_buf());
        }
        looked.push(p.to_path_buf());
        return Err(ModelError::NotFound { looked });
    }
    if let Some(p) = std::env::var_os("FACETRACK_MODEL") {
        let p = PathBuf::from(p);
        if p.is_file() {
            return Ok(p);
        }
        looked.push(p);
        return Err(ModelError::NotFound { looked });
    }
    let rel = ["models/candide3.wfm", "../shared/models/candide3.wfm"];
    let bases = [
        PathBuf::from("."),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")),
    ];
    for base in &bases {
        for r in rel {
            let p = base.join(r);
            if p.is_file() {
                return Ok(p);
            }
            looked.push(p);
        }
    }
    Err(ModelError::NotFound { looked })
}

/// One tracked animation parameter: which unit it drives and with what scale.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ParamSpec {
    /// Column name (`jaw_drop`).
    pub name: String,
    /// Unit name in the model file (`AUV11`, `FAP23`, or a description).
    pub unit: String,
    /// Displacement per parameter unit = `scale` × the unit's displacement.
    pub scale: f64,
}

/// The mapping from the 9 tracked parameters to model units.
///
/// Defaults follow the paper's list: (1) upper lip raiser = AUV0, (2) jaw drop = AUV11,
/// (3) mouth stretch = AUV2, (4) lip corner depressor = AUV14, (5) brow lowerer = AUV3,
/// (6) outer brow raiser = AUV5, (7) eyes closed = AUV6, (8) left eyeball yaw = FAP23,
/// (9) right eyeball yaw = FAP24. AUV units keep their file scale (a value of 1 is the
/// unit's full displacement: eyes closed at 1 shuts the lids); the FAP units move the pupil
/// by one model unit per value, so they are scaled by 0.1 (a value of 1 moves the pupil by
/// 0.1, half of its travel to the eye corner).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ParamMap {
    /// The 9 parameters in state order.
    pub params: Vec<ParamSpec>,
}

impl Default for ParamMap {
    fn default() -> Self {
        let units = [
            ("AUV0", 1.0),
            ("AUV11", 1.0),
            ("AUV2", 1.0),
            ("AUV14", 1.0),
            ("AUV3", 1.0),
            ("AUV5", 1.0),
            ("AUV6", 1.0),
            ("FAP23", 0.1),
            ("FAP24", 0.1),
        ];
        Self {
            params: ANIM_NAMES
                .iter()
                .zip(units)
                .map(|(n, (u, s))| ParamSpec {
                    name: n.to_string(),
                    unit: u.to_string(),
                    scale: s,
                })
                .collect(),
        }
    }
}

/// The face model ready for geometry: base vertices, shape units, the 9 animation bases.
#[derive(Debug, Clone)]
pub struct FaceModel {
    /// The parsed file.
    pub wfm: Wfm,
    /// Where it came from.
    pub source: String,
    /// SHA-256 of the file's bytes (hex), recorded in trained models.
    pub sha256: String,
    /// Dense animation bases, one per tracked parameter: `N_VERTICES` displacements each.
    pub anim_basis: Vec<Vec<Vector3<f64>>>,
    /// The same animation bases, sparse: only the vertices each parameter moves (the hot
    /// path of the tracker, which poses the model 18 times per frame).
    pub anim_sparse: Vec<Vec<(usize, Vector3<f64>)>>,
    /// Dense shape bases, one per shape unit.
    pub shape_basis: Vec<Vec<Vector3<f64>>>,
    /// The parameter map used.
    pub params: ParamMap,
    /// Sign of each triangle's area in the frontal neutral projection (+1 / −1): a
    /// triangle faces the camera when its projected area keeps this sign (the file's
    /// winding is not consistent).
    pub face_sign: Vec<f64>,
}

fn dense(unit: &Unit, n: usize, scale: f64) -> Vec<Vector3<f64>> {
    let mut d = vec![Vector3::zeros(); n];
    for (v, x) in &unit.displacements {
        d[*v] += Vector3::new(x[0], x[1], x[2]) * scale;
    }
    d
}

impl FaceModel {
    /// Loads the model file at `path` with the default parameter map.
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let bytes = std::fs::read(path).map_err(|source| WfmError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let text = String::from_utf8_lossy(&bytes);
        let source = path.display().to_string();
        let wfm = parse_wfm(&text, &source)?;
        use sha2::Digest;
        let sha256 = sha2::Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        Self::from_wfm(wfm, source, sha256, ParamMap::default())
    }

    /// Loads the model found by [`resolve_model_path`].
    pub fn load_default(explicit: Option<&Path>) -> Result<Self, ModelError> {
        Self::load(&resolve_model_path(explicit)?)
    }

    /// Builds the model from a parsed file and a parameter map.
    pub fn from_wfm(
        wfm: Wfm,
        source: String,
        sha256: String,
        params: ParamMap,
    ) -> Result<Self, ModelError> {
        if wfm.vertices.len() != N_VERTICES {
            return Err(ModelError::Layout {
                file: source,
                what: "vertices",
                expected: N_VERTICES,
                found: wfm.vertices.len(),
            });
        }
        if params.params.len() != N_ANIM {
            return Err(ModelError::Layout {
                file: source,
                what: "tracked animation parameters in the parameter map",
                expected: N_ANIM,
                found: params.params.len(),
            });
        }
        let mut anim_basis = Vec::with_capacity(N_ANIM);
        for p in &params.params {
            let unit = wfm
                .animation_units
                .iter()
                .find(|u| u.matches(&p.unit))
                .ok_or_else(|| ModelError::UnknownUnit {
                    file: source.clone(),
                    param: p.name.clone(),
                    unit: p.unit.clone(),
                })?;
            anim_basis.push(dense(unit, N_VERTICES, p.scale));
        }
        let anim_sparse = anim_basis
            .iter()
            .map(|basis: &Vec<Vector3<f64>>| {
                basis
                    .iter()
                    .enumerate()
                    .filter(|(_, d)| d.norm_squared() > 0.0)
                    .map(|(i, d)| (i, *d))
                    .collect()
            })
            .collect();
        let shape_basis = wfm
            .shape_units
            .iter()
            .map(|u| dense(u, N_VERTICES, 1.0))
            .collect();
        let face_sign = wfm
            .faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| wfm.vertices[i]);
                let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
                if area >= 0.0 {
                    1.0
                } else {
                    -1.0
                }
            })
            .collect();
        Ok(Self {
            wfm,
            source,
            sha256,
            anim_basis,
            anim_sparse,
            shape_basis,
            params,
            face_sign,
        })
    }

    /// Number of shape units.
    pub fn n_shape(&self) -> usize {
        self.shape_basis.len()
    }

    /// Triangles.
    pub fn faces(&self) -> &[[usize; 3]] {
        &self.wfm.faces
    }

    /// The static geometry of a person: `g_base + S·σ` (`sigma` may be shorter than the
    /// number of shape units; missing entries are 0).
    pub fn shape(&self, sigma: &[f64]) -> Vec<Vector3<f64>> {
        let mut g: Vec<Vector3<f64>> = self
            .wfm
            .vertices
            .iter()
            .map(|v| Vector3::new(v[0], v[1], v[2]))
            .collect();
        for (s, basis) in sigma.iter().zip(&self.shape_basis) {
            if *s != 0.0 {
                for (gv, d) in g.iter_mut().zip(basis) {
                    *gv += d * *s;
                }
            }
        }
        g
    }

    /// `g_s + A·τ_a` into `out` (model frame, before pose).
    pub fn animate(&self, gs: &[Vector3<f64>], tau: &[f64], out: &mut [Vector3<f64>]) {
        out.copy_from_slice(gs);
        for (t, basis) in tau.iter().zip(&self.anim_sparse) {
            if *t != 0.0 {
                for (i, d) in basis {
                    out[*i] += d * *t;
                }
            }
        }
    }

    /// Posed vertices in camera-aligned model space (`R·g + (tx, ty, 0)`) for state `b`.
    pub fn posed(&self, gs: &[Vector3<f64>], b: &State, out: &mut [Vector3<f64>]) {
        self.animate(gs, &b[N_POSE..], out);
        let r = rotation(b[0], b[1], b[2]);
        let t = Vector3::new(b[3], b[4], 0.0);
        for p in out.iter_mut() {
            *p = r * *p + t;
        }
    }

    /// Projects all vertices for state `b`; vertices behind the camera get NaN.
    pub fn project(&self, gs: &[Vector3<f64>], b: &State, cam: &Camera, out: &mut [[f64; 2]]) {
        let mut posed = vec![Vector3::zeros(); gs.len()];
        self.posed(gs, b, &mut posed);
        for (o, q) in out.iter_mut().zip(&posed) {
            *o = cam.project(q, b[5]).unwrap_or([f64::NAN, f64::NAN]);
        }
    }

    /// Per-triangle front-facing flags for projected vertices `pts`.
    pub fn front_facing(&self, pts: &[[f64; 2]]) -> Vec<bool> {
        (0..self.wfm.faces.len())
            .map(|f| self.is_front_facing(f, pts))
            .collect()
    }

    /// Whether triangle `face` faces the camera for projected vertices `pts`.
    #[inline]
    pub fn is_front_facing(&self, face: usize, pts: &[[f64; 2]]) -> bool {
        let [a, b, c] = self.wfm.faces[face].map(|i| pts[i]);
        // Image v grows downwards: flip the sign to compare with the model frame.
        let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        -area * self.face_sign[face] > 0.0
    }

    /// Cosine between triangle `face`'s outward normal and its direction to the camera,
    /// for vertices `posed` in camera-aligned model space (see [`FaceModel::posed`]) and
    /// distance `tz`: 1 facing the camera, 0 seen edge-on, negative facing away.
    pub fn facing_cos(&self, face: usize, posed: &[Vector3<f64>], tz: f64) -> f64 {
        let [a, b, c] = self.wfm.faces[face].map(|i| posed[i]);
        let n = (b - a).cross(&(c - a)) * self.face_sign[face];
        let centre = (a + b + c) / 3.0;
        let to_cam = Vector3::new(0.0, 0.0, tz) - centre;
        let d = n.norm() * to_cam.norm();
        if d > 0.0 {
            n.dot(&to_cam) / d
        } else {
            0.0
        }
    }

    /// Whether triangle `face` is seen at a cosine of at least `min_cos` (> 0), as
    /// [`FaceModel::facing_cos`] but without a square root or a division (hot path).
    #[inline]
    pub fn faces_camera_within(
        &self,
        face: usize,
        posed: &[Vector3<f64>],
        tz: f64,
        min_cos: f64,
    ) -> bool {
        let [a, b, c] = self.wfm.faces[face].map(|i| posed[i]);
        let n = (b - a).cross(&(c - a)) * self.face_sign[face];
        let to_cam = Vector3::new(0.0, 0.0, 3.0 * tz) - (a + b + c);
        let d = n.dot(&to_cam);
        d > 0.0 && d * d >= min_cos * min_cos * n.norm_squared() * to_cam.norm_squared()
    }

    /// Width of the neutral model between its outermost vertices (x extent), model units:
    /// the "face width" that translation errors are quoted against.
    pub fn face_width(&self) -> f64 {
        let xs = self.wfm.vertices.iter().map(|v| v[0]);
        let (lo, hi) = xs.fold((f64::MAX, f64::MIN), |(l, h), x| (l.min(x), h.max(x)));
        hi - lo
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> FaceModel {
        FaceModel::load_default(None).expect("the Candide-3 model (../shared/models)")
    }

    #[test]
    fn parses_candide_3_1_6_whole() {
        let m = model();
        let w = &m.wfm;
        assert_eq!(w.title, "Candide-3.1.6");
        assert_eq!(w.vertices.len(), 113);
        assert_eq!(w.faces.len(), 184);
        assert_eq!(w.animation_units.len(), 65);
        assert_eq!(
            w.animation_units
                .iter()
                .filter(|u| u.id.starts_with("AUV"))
                .count(),
            11
        );
        assert_eq!(
            w.animation_units
                .iter()
                .filter(|u| u.id.starts_with("FAP"))
                .count(),
            54
        );
        assert_eq!(w.shape_units.len(), 14);
        assert_eq!(w.not_implemented.len(), 12);
        assert_eq!(w.global_motion.scale, [1.0, 1.0, 1.0]);
        let jaw = w
            .animation_units
            .iter()
            .find(|u| u.matches("Jaw drop"))
            .unwrap();
        assert_eq!(jaw.id, "AUV11");
        assert_eq!(jaw.displacements.len(), 12);
        assert_eq!(jaw.displacements[0], (40, [0.0, -0.26, -0.05]));
        let fap3 = w
            .animation_units
            .iter()
            .find(|u| u.matches("FAP3"))
            .unwrap();
        assert_eq!(fap3.description, "open_jaw");
        assert_eq!(fap3.notes, vec!["MNS".to_string()]);
        assert!(w.animation_units.iter().any(|u| u.matches("fap 23")));
        assert_eq!(w.shape_units[0].id, "Head height");
        assert_eq!(w.shape_units[13].id, "Chin width");
        assert_eq!(w.vertices[5], [0.0, -0.222, 0.21]);
        assert_eq!(m.sha256.len(), 64);
        assert!((m.face_width() - 1.22).abs() < 1e-12);
    }

    #[test]
    fn parameter_map_picks_the_papers_units() {
        let m = model();
        // eyes closed = AUV6: vertex 21 moves down by 0.062 per unit.
        assert!((m.anim_basis[6][21].y + 0.062).abs() < 1e-12);
        // eyeball yaw left = FAP23 scaled 0.1: vertex 67 moves +x by 0.1.
        assert!((m.anim_basis[7][67].x - 0.1).abs() < 1e-12);
        assert!(m.anim_basis[8][67].x.abs() < 1e-12 && (m.anim_basis[8][69].x - 0.1).abs() < 1e-12);
        let mut pm = ParamMap::default();
        pm.params[0].unit = "AUV99".into();
        let e = FaceModel::from_wfm(m.wfm.clone(), "x.wfm".into(), String::new(), pm).unwrap_err();
        assert!(
            e.to_string().contains("no animation unit named `AUV99`"),
            "{e}"
        );
    }

    #[test]
    fn projection_of_known_vertices() {
        let m = model();
        let gs = m.shape(&[]);
        let cam = Camera::for_image(640, 480);
        let mut b = [0.0; N_STATE];
        b[5] = 10.0;
        let mut pts = vec![[0.0; 2]; N_VERTICES];
        m.project(&gs, &b, &cam, &mut pts);
        // Vertex 5 (nose tip) at (0, -0.222, 0.21): d = 9.79.
        assert!((pts[5][0] - 319.5).abs() < 1e-9);
        assert!((pts[5][1] - (239.5 + 640.0 * 0.222 / 9.79)).abs() < 1e-9);
        // Vertex 29 (0.609, 0.148, -0.328) after a 90° yaw goes to x = -0.328, z = -0.609.
        b[1] = std::f64::consts::FRAC_PI_2;
        b[3] = 0.5;
        m.project(&gs, &b, &cam, &mut pts);
        let d = 10.0 + 0.609;
        assert!((pts[29][0] - (319.5 + 640.0 * (-0.328 + 0.5) / d)).abs() < 1e-9);
        assert!((pts[29][1] - (239.5 - 640.0 * 0.148 / d)).abs() < 1e-9);
    }

    #[test]
    fn shape_and_animation_are_linear() {
        let m = model();
        let mut sigma = vec![0.0; m.n_shape()];
        sigma[0] = 0.5; // Head height: vertex 0 moves up by 0.1.
        let gs = m.shape(&sigma);
        assert!((gs[0].y - (1.061 + 0.1)).abs() < 1e-12);
        let mut out = vec![Vector3::zeros(); N_VERTICES];
        let mut tau = [0.0; N_ANIM];
        tau[1] = 0.5; // Jaw drop: vertex 8 moves by (0, -0.13, -0.025).
        m.animate(&gs, &tau, &mut out);
        assert!((out[8] - (gs[8] + Vector3::new(0.0, -0.13, -0.025))).norm() < 1e-12);
    }

    #[test]
    fn front_facing_follows_yaw() {
        let m = model();
        let gs = m.shape(&[]);
        let cam = Camera::for_image(640, 480);
        let mut b = [0.0; N_STATE];
        b[5] = 10.0;
        let mut pts = vec![[0.0; 2]; N_VERTICES];
        m.project(&gs, &b, &cam, &mut pts);
        let front = m.front_facing(&pts);
        assert!(
            front.iter().all(|&f| f),
            "all triangles face the camera when frontal"
        );
        b[1] = std::f64::consts::PI; // turned away: nearly all back-facing
        m.project(&gs, &b, &cam, &mut pts);
        let n = m.front_facing(&pts).iter().filter(|&&f| f).count();
        assert!(n < 10, "{n} triangles still front-facing when turned away");
    }

    #[test]
    fn facing_cosine_follows_yaw() {
        let m = model();
        let gs = m.shape(&[]);
        let mut b = [0.0; N_STATE];
        b[5] = 10.0;
        let mut posed = vec![Vector3::zeros(); N_VERTICES];
        // Triangle 0 (0, 11, 1) on the forehead; at 60° yaw its cosine drops.
        m.posed(&gs, &b, &mut posed);
        let c0 = m.facing_cos(0, &posed, b[5]);
        b[1] = 60f64.to_radians();
        m.posed(&gs, &b, &mut posed);
        let c60 = m.facing_cos(0, &posed, b[5]);
        assert!(c0 > 0.3 && c60 < c0 - 0.2, "{c0} {c60}");
        // The fast test agrees with the cosine on every triangle, both ways.
        for f in 0..m.faces().len() {
            let c = m.facing_cos(f, &posed, b[5]);
            for t in [0.1, 0.2, 0.5] {
                if (c - t).abs() > 1e-9 {
                    assert_eq!(
                        m.faces_camera_within(f, &posed, b[5], t),
                        c >= t,
                        "face {f} cos {c} t {t}"
                    );
                }
            }
        }
    }

    #[test]
    fn missing_model_lists_where_it_looked() {
        let e = resolve_model_path(Some(Path::new("/nonexistent/candide3.wfm"))).unwrap_err();
        let s = e.to_string();
        assert!(
            s.contains("/nonexistent/candide3.wfm") && s.contains("--model"),
            "{s}"
        );
    }
}
