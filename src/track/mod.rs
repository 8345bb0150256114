//! The tracker (paper §3): train on frame 0, then track frame by frame.
//!
//! **Training** ([`Tracker::train`]): for each SFI, `m` perturbations `Δb` of that SFI's
//! parameters around `b0` ([`perturbations`]) give patches `x_k = W(g(b0 + Δb_k), Y0)`;
//! `Q1 = x_k − x_ref`, `Q2 = −Δb_k` (the correction that undoes the perturbation) and
//! Weenink's CCA ([`crate::cca`]) gives `G` with `correction = (x − x_ref)·G`.
//!
//! **Tracking** ([`Tracker::track`]): starting from `b_{t−1}`, for each SFI in order
//! (default pose, upper face, mouth) `iterations` times (default 5):
//! `b[params] ← b[params] + (W(g(b), Y_t) − x_ref)·G`; then, once the frame's state is
//! final, every reference is updated `x_ref ← α·x_ref + (1 − α)·W(g(b_t), Y_t)` (α = 0.99).

mod config;
pub mod correct;
pub mod health;
pub mod lids;
pub mod status;
pub mod store;

use nalgebra::{DMatrix, Vector3};
use thiserror::Error;

use crate::cca::{self, CcaError, CcaOptions, LinearMap};
use crate::frame::FrameView;
use crate::model::{Camera, FaceModel, State, N_POSE, N_STATE, N_VERTICES};
use crate::warp::{Template, WarpError};
pub use config::{SfiConfig, TrackerConfig};
pub use status::Status;

/// Errors of the tracker.
#[derive(Debug, Error)]
pub enum TrackError {
    /// Building or applying a warp failed.
    #[error(transparent)]
    Warp(#[from] WarpError),
    /// CCA training failed.
    #[error("training SFI `{sfi}`: {source}")]
    Cca {
        /// SFI name.
        sfi: String,
        /// The CCA error.
        #[source]
        source: CcaError,
    },
    /// The configuration is inconsistent.
    #[error("tracker configuration: {0}")]
    Config(String),
    /// The initial state is unusable.
    #[error("initial state: {0}")]
    Init(String),
}

/// State index of `eyes_closed`.
pub const EYES_CLOSED: usize = 12;
/// State index of `eyeball_yaw_left`.
pub const EYEBALL_YAW_LEFT: usize = 13;
/// State index of `eyeball_yaw_right`.
pub const EYEBALL_YAW_RIGHT: usize = 14;

pub use crate::rng::SplitMix64;

/// The training perturbations of one SFI: `count` rows of `scale.len()` values on a
/// symmetric non-regular grid. Row 0 is zero; then every parameter alone at every level
/// and both signs; then combinations of 2 or 3 parameters at random levels and signs,
/// each added together with its negation, until `count` rows (so the set is symmetric
/// about 0 and its mean is 0). `scale` is the range of each parameter.
pub fn perturbations(scale: &[f64], levels: &[f64], count: usize, seed: u64) -> Vec<Vec<f64>> {
    let p = scale.len();
    let mut rows = vec![vec![0.0; p]];
    'single: for &l in levels {
        for (i, s) in scale.iter().enumerate() {
            for sign in [1.0, -1.0] {
                if rows.len() >= count {
                    break 'single;
                }
                let mut r = vec![0.0; p];
                r[i] = sign * l * s;
                rows.push(r);
            }
        }
    }
    let mut rng = SplitMix64::new(seed);
    while rows.len() + 1 < count {
        let k = if p < 2 {
            1
        } else {
            2 + rng.below(2.min(p - 1))
        };
        let mut r = vec![0.0; p];
        let mut chosen = 0;
        while chosen < k {
            let i = rng.below(p);
            if r[i] == 0.0 {
                let l = levels[rng.below(levels.len())];
                let sign = if rng.next_u64() & 1 == 0 { 1.0 } else { -1.0 };
                r[i] = sign * l * scale[i];
                chosen += 1;
            }
        }
        rows.push(r.iter().map(|v| -v).collect());
        rows.push(r);
    }
    rows.truncate(count);
    rows
}

/// One trained SFI: template, corrected parameters, linear map and reference patch.
#[derive(Debug, Clone)]
pub struct TrainedSfi {
    /// The template.
    pub template: Template,
    /// State indices corrected.
    pub params: Vec<usize>,
    /// The linear map G (residual → correction of `params`).
    pub g: LinearMap,
    /// The current reference patch x_ref.
    pub x_ref: Vec<f32>,
}

/// Result of tracking one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackResult {
    /// The state b_t.
    pub state: State,
    /// Per-SFI RMS residual `‖x − x_ref‖/√n` at the final state.
    pub residuals: Vec<f64>,
    /// Frame status.
    pub status: Status,
    /// Patch samples that fell outside the frame at the final state.
    pub outside: usize,
}

/// Amplitudes of the sensitivity experiment's pose noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseNoise {
    /// Rotation noise amplitude, radians (paper: 3°).
    pub rot: f64,
    /// Translation noise amplitude, model units (paper: 10 % of the head width).
    pub trans: f64,
}

/// Checks that an initial state is usable: finite, in front of the camera.
fn check_b0(b0: &State) -> Result<(), TrackError> {
    if b0.iter().any(|v| !v.is_finite()) || b0[5] <= 0.0 {
        return Err(TrackError::Init(format!(
            "b0 must be finite with tz > 0, got {b0:?}"
        )));
    }
    Ok(())
}

/// Reusable buffers of the tracking loop.
#[derive(Debug, Clone)]
struct Scratch {
    verts: Vec<Vector3<f64>>,
    pts: Vec<[f64; 2]>,
    patch: Vec<Vec<f32>>,
    delta: Vec<f64>,
    /// Per SFI: the eyeball pixels of its template (empty unless `mask_lids`).
    eyes: Vec<lids::EyePixels>,
    /// Per SFI: pixels covered by the lids at the reference update's state.
    occluded: Vec<Vec<bool>>,
    /// Per SFI: the reference as installed (trained on frame 0, or loaded); empty unless
    /// `ref_anchor` > 0.
    ref0: Vec<Vec<f32>>,
}

/// The tracker: a person's geometry, the camera, the trained SFIs and the current state.
#[derive(Debug, Clone)]
pub struct Tracker {
    model: FaceModel,
    gs: Vec<Vector3<f64>>,
    shape_units: Vec<f64>,
    camera: Camera,
    config: TrackerConfig,
    sfis: Vec<TrainedSfi>,
    state: State,
    b0: State,
    scratch: Scratch,
}

impl Tracker {
    /// Trains the tracker on frame 0 at state `b0` (paper §3.1–3.2).
    pub fn train(
        model: &FaceModel,
        frame0: &FrameView<'_>,
        b0: &State,
        shape_units: &[f64],
        camera: Camera,
        config: TrackerConfig,
    ) -> Result<Self, TrackError> {
        config.validate()?;
        check_b0(b0)?;
        let mut t = Self::untrained(model, shape_units, camera, config, *b0)?;
        // The SFIs are trained independently (each has its own perturbations and
        // seeds), so on threads of their own: the same matrices as one after the other
        // ([`Tracker::train_sfi`]), in less time on more than one core.
        let sfis = std::thread::scope(|s| {
            let handles: Vec<_> = (1..t.config.sfis.len())
                .map(|k| {
                    let config = t.config.clone();
                    s.spawn(move || {
                        Self::train_sfi(model, frame0, b0, shape_units, camera, config, k)
                    })
                })
                .collect();
            let mut sfis = vec![t.train_one(0, frame0, b0)];
            for h in handles {
                sfis.push(
                    h.join()
                        .unwrap_or_else(|panic| std::panic::resume_unwind(panic)),
                );
            }
            sfis.into_iter().collect::<Result<Vec<_>, _>>()
        })?;
        t.install(sfis);
        Ok(t)
    }

    /// Trains SFI `k` of `config` alone on frame 0 at state `b0`: exactly what
    /// [`Tracker::train`] does for that SFI (same perturbations and seeds), so that a
    /// pipeline stage can train only its own SFI.
    pub fn train_sfi(
        model: &FaceModel,
        frame0: &FrameView<'_>,
        b0: &State,
        shape_units: &[f64],
        camera: Camera,
        config: TrackerConfig,
        k: usize,
    ) -> Result<TrainedSfi, TrackError> {
        let mut t = Self::untrained_for_sfi(model, b0, shape_units, camera, config, k)?;
        t.train_one(k, frame0, b0)
    }

    /// SFI `k`'s template and frame-0 reference `x_ref = W(g(b0), Y_0)`, without training
    /// (its G maps everything to zero): what a stage that only updates references needs.
    /// The reference is the one [`Tracker::train_sfi`] computes, bit for bit.
    pub fn reference_sfi(
        model: &FaceModel,
        frame0: &FrameView<'_>,
        b0: &State,
        shape_units: &[f64],
        camera: Camera,
        config: TrackerConfig,
        k: usize,
    ) -> Result<TrainedSfi, TrackError> {
        let mut t = Self::untrained_for_sfi(model, b0, shape_units, camera, config, k)?;
        let sc = t.config.sfis[k].clone();
        let template = Template::new(&t.model, &sc.spec)?;
        let mut x_ref = vec![0.0f32; template.len()];
        t.warp_into(&template, frame0, b0, &mut x_ref)?;
        Self::reference_sfi_from(model, &t.config, k, x_ref)
    }

    /// SFI `k`'s template with the reference `x_ref` and no G (a restarted
    /// reference-update stage takes its references from its checkpoint).
    pub fn reference_sfi_from(
        model: &FaceModel,
        config: &TrackerConfig,
        k: usize,
        x_ref: Vec<f32>,
    ) -> Result<TrainedSfi, TrackError> {
        let sc = config.sfis.get(k).cloned().ok_or_else(|| {
            TrackError::Config(format!(
                "SFI index {k} out of range: the configuration has {} SFIs",
                config.sfis.len()
            ))
        })?;
        let template = Template::new(model, &sc.spec)?;
        let n = template.len();
        if x_ref.len() != n {
            return Err(TrackError::Config(format!(
                "reference for SFI `{}` has {} values, the template has {n}",
                sc.spec.name,
                x_ref.len()
            )));
        }
        let p = sc.params.len();
        Ok(TrainedSfi {
            template,
            params: sc.params,
            g: LinearMap {
                n_inputs: n,
                n_outputs: p,
                gt: vec![0.0; n * p],
                rank: 0,
                correlations: Vec::new(),
            },
            x_ref,
        })
    }

    /// An untrained tracker after checking `config`, `b0` and the SFI index `k`.
    fn untrained_for_sfi(
        model: &FaceModel,
        b0: &State,
        shape_units: &[f64],
        camera: Camera,
        config: TrackerConfig,
        k: usize,
    ) -> Result<Self, TrackError> {
        config.validate()?;
        check_b0(b0)?;
        if k >= config.sfis.len() {
            return Err(TrackError::Config(format!(
                "SFI index {k} out of range: the configuration has {} SFIs",
                config.sfis.len()
            )));
        }
        Self::untrained(model, shape_units, camera, config, *b0)
    }

    fn train_one(
        &mut self,
        k: usize,
        frame0: &FrameView<'_>,
        b0: &State,
    ) -> Result<TrainedSfi, TrackError> {
        let sc = self.config.sfis[k].clone();
        let template = Template::new(&self.model, &sc.spec)?;
        let n = template.len();
        let mut x_ref = vec![0.0f32; n];
        self.warp_into(&template, frame0, b0, &mut x_ref)?;
        let scale: Vec<f64> = sc
            .params
            .iter()
            .map(|&i| {
                if i == 5 {
                    self.config.ranges[i] * b0[5]
                } else {
                    self.config.ranges[i]
                }
            })
            .collect();
        let deltas = perturbations(
            &scale,
            &self.config.levels,
            sc.samples,
            self.config.seed ^ k as u64,
        );
        let m = deltas.len();
        let p = sc.params.len();
        let mut q1 = DMatrix::<f64>::zeros(m, n);
        let mut q2 = DMatrix::<f64>::zeros(m, p);
        let mut x = vec![0.0f32; n];
        let mut rng = SplitMix64::new(self.config.seed.wrapping_add(1000 + k as u64));
        let eyes = if sc.mask_lids {
            lids::EyePixels::new(&self.model, &self.gs, &template)
        } else {
            lids::EyePixels::default()
        };
        for (row, d) in deltas.iter().enumerate() {
            let mut b = *b0;
            if sc.nuisance > 0.0 && row > 0 {
                for i in (0..N_STATE).filter(|i| !sc.params.contains(i)) {
                    let r = if i == 5 {
                        self.config.ranges[i] * b0[5]
                    } else {
                        self.config.ranges[i]
                    };
                    b[i] += sc.nuisance * r * (2.0 * rng.next_f64() - 1.0);
                }
            }
            for (j, &i) in sc.params.iter().enumerate() {
                b[i] += d[j];
                q2[(row, j)] = -d[j];
            }
            self.warp_into(&template, frame0, &b, &mut x)?;
            for c in 0..n {
                q1[(row, c)] = (x[c] - x_ref[c]) as f64;
            }
            if !eyes.is_empty() {
                eyes.for_covered(&b[N_POSE..], |c| q1[(row, c)] = 0.0);
            }
        }
        let opts = CcaOptions {
            rel_tol: self.config.cca_rel_tol,
            ..CcaOptions::default()
        };
        let g = cca::fit(&q1, &q2, &opts).map_err(|source| TrackError::Cca {
            sfi: sc.spec.name.clone(),
            source,
        })?;
        Ok(TrainedSfi {
            template,
            params: sc.params.clone(),
            g,
            x_ref,
        })
    }

    fn untrained(
        model: &FaceModel,
        shape_units: &[f64],
        camera: Camera,
        config: TrackerConfig,
        b0: State,
    ) -> Result<Self, TrackError> {
        Ok(Self {
            model: model.clone(),
            gs: model.shape(shape_units),
            shape_units: shape_units.to_vec(),
            camera,
            config,
            sfis: Vec::new(),
            state: b0,
            b0,
            scratch: Scratch {
                verts: vec![Vector3::zeros(); N_VERTICES],
                pts: vec![[0.0; 2]; N_VERTICES],
                patch: Vec::new(),
                delta: Vec::new(),
                eyes: Vec::new(),
                occluded: Vec::new(),
                ref0: Vec::new(),
            },
        })
    }

    fn install(&mut self, sfis: Vec<TrainedSfi>) {
        self.scratch.patch = sfis.iter().map(|s| vec![0.0; s.template.len()]).collect();
        self.scratch.delta = vec![0.0; sfis.iter().map(|s| s.params.len()).max().unwrap_or(0)];
        self.scratch.eyes = sfis
            .iter()
            .zip(&self.config.sfis)
            .map(|(s, c)| {
                if c.mask_lids {
                    lids::EyePixels::new(&self.model, &self.gs, &s.template)
                } else {
                    lids::EyePixels::default()
                }
            })
            .collect();
        self.scratch.occluded = sfis.iter().map(|s| vec![false; s.template.len()]).collect();
        // Kept only for the anchored update (it is a copy of every reference).
        self.scratch.ref0 = if self.config.ref_anchor > 0.0 {
            sfis.iter().map(|s| s.x_ref.clone()).collect()
        } else {
            Vec::new()
        };
        self.sfis = sfis;
    }

    /// Rebuilds a tracker from stored parts (see [`store`]).
    pub fn from_parts(
        model: &FaceModel,
        shape_units: &[f64],
        camera: Camera,
        config: TrackerConfig,
        b0: State,
        sfis: Vec<TrainedSfi>,
    ) -> Result<Self, TrackError> {
        config.validate()?;
        let mut t = Self::untrained(model, shape_units, camera, config, b0)?;
        t.install(sfis);
        Ok(t)
    }

    /// Whether triangle `face` is masked at the last projected state: back-facing, or
    /// (with `grazing_cos` > 0) seen at a cosine below it.
    fn hidden(
        model: &FaceModel,
        config: &TrackerConfig,
        face: usize,
        verts: &[Vector3<f64>],
        pts: &[[f64; 2]],
        tz: f64,
    ) -> bool {
        if config.grazing_cos > 0.0 {
            !model.faces_camera_within(face, verts, tz, config.grazing_cos)
        } else {
            !model.is_front_facing(face, pts)
        }
    }

    fn project(&mut self, b: &State) {
        self.model.posed(&self.gs, b, &mut self.scratch.verts);
        for (o, q) in self.scratch.pts.iter_mut().zip(&self.scratch.verts) {
            *o = self.camera.project(q, b[5]).unwrap_or([f64::NAN, f64::NAN]);
        }
    }

    fn warp_into(
        &mut self,
        template: &Template,
        frame: &FrameView<'_>,
        b: &State,
        out: &mut [f32],
    ) -> Result<usize, TrackError> {
        self.project(b);
        Ok(template
            .warp(frame, &self.scratch.pts, self.config.normalisation, out)?
            .outside)
    }

    /// Projected image positions of all 113 vertices for state `b`.
    pub fn project_vertices(&mut self, b: &State) -> Vec<[f64; 2]> {
        self.project(b);
        self.scratch.pts.clone()
    }

    /// Tracks one frame (paper §3.3): iterative correction per SFI, then the reference
    /// update. A non-finite state keeps the previous state and reports `Lost`.
    pub fn track(&mut self, frame: &FrameView<'_>) -> Result<TrackResult, TrackError> {
        self.track_with(frame, None)
    }

    /// [`Tracker::track`] with the paper's sensitivity experiment: when `pose_noise` is
    /// given, uniform noise (±`rot` radians on the rotations, ±`trans` model units on the
    /// translations) is added to the pose before the SFIs that do not correct the pose
    /// run; the reported pose stays the un-noised estimate.
    pub fn track_with(
        &mut self,
        frame: &FrameView<'_>,
        pose_noise: Option<(&mut SplitMix64, PoseNoise)>,
    ) -> Result<TrackResult, TrackError> {
        let prev = self.state;
        let mut b = self.state;
        self.refine_all(frame, &mut b, pose_noise)?;
        self.finish_frame(frame, &prev, b)
    }

    /// The correction part of [`Tracker::track_with`]: every SFI in order (`passes`
    /// times), from `b` in place; no reference update and no change to the tracker's
    /// state.
    pub fn refine_all(
        &mut self,
        frame: &FrameView<'_>,
        b: &mut State,
        mut pose_noise: Option<(&mut SplitMix64, PoseNoise)>,
    ) -> Result<(), TrackError> {
        let mut clean_pose: Option<[f64; N_POSE]> = None;
        let n_sfi = self.sfis.len();
        for k in (0..self.config.passes.max(1)).flat_map(|_| 0..n_sfi) {
            let corrects_pose = self.sfis[k].params.iter().any(|&i| i < N_POSE);
            if !corrects_pose && clean_pose.is_none() {
                if let Some((rng, n)) = pose_noise.as_mut() {
                    let mut pose = [0.0; N_POSE];
                    pose.copy_from_slice(&b[..N_POSE]);
                    clean_pose = Some(pose);
                    for (i, v) in b[..N_POSE].iter_mut().enumerate() {
                        let amp = if i < 3 { n.rot } else { n.trans };
                        *v += amp * (2.0 * rng.next_f64() - 1.0);
                    }
                }
            }
            self.refine_sfi(k, frame, b)?;
        }
        if let Some(pose) = clean_pose {
            b[..N_POSE].copy_from_slice(&pose);
        }
        Ok(())
    }

    /// The end of [`Tracker::track_with`] once the SFIs have corrected the frame from
    /// `prev` to `b`: a non-finite `b` (or `tz <= 0`) keeps `prev` and reports `Lost`
    /// without a reference update; otherwise [`Tracker::reference_update`] at `b`, and
    /// `b` becomes the tracker's state.
    pub fn finish_frame(
        &mut self,
        frame: &FrameView<'_>,
        prev: &State,
        b: State,
    ) -> Result<TrackResult, TrackError> {
        if b.iter().any(|v| !v.is_finite()) || b[5] <= 0.0 {
            self.state = *prev;
            return Ok(TrackResult {
                state: *prev,
                residuals: vec![f64::NAN; self.sfis.len()],
                status: Status::Lost,
                outside: 0,
            });
        }
        let (residuals, outside) = self.reference_update(frame, &b)?;
        self.state = b;
        Ok(TrackResult {
            state: b,
            residuals,
            status: Status::Tracked,
            outside,
        })
    }

    /// The reference update at the final state `b` (the end of [`Tracker::track_with`]):
    /// warps every SFI's patch at `b`, measures the RMS residual against the current
    /// reference and updates `x_ref ← α·x_ref + (1 − α)·x̂` on the visible triangles
    /// (then pulled toward the frame-0 reference by [`TrackerConfig::ref_anchor`]).
    /// Returns the residuals and the number of samples that fell outside the frame.
    pub fn reference_update(
        &mut self,
        frame: &FrameView<'_>,
        b: &State,
    ) -> Result<(Vec<f64>, usize), TrackError> {
        let norm = self.config.normalisation;
        let mask = self.config.mask_back_facing;
        self.project(b);
        let alpha = self.config.alpha as f32;
        let mut residuals = Vec::with_capacity(self.sfis.len());
        let mut outside = 0;
        for k in 0..self.sfis.len() {
            let patch = &mut self.scratch.patch[k];
            let sfi = &mut self.sfis[k];
            outside += sfi
                .template
                .warp(frame, &self.scratch.pts, norm, patch)?
                .outside;
            // Only the parts of the face that are seen update the reference (and count in
            // the residual): a hidden triangle's samples are background or occluder.
            let eyes = &self.scratch.eyes[k];
            let occluded = &mut self.scratch.occluded[k];
            if !eyes.is_empty() {
                eyes.for_covered(&b[N_POSE..], |c| occluded[c] = true);
            }
            let gamma = self.config.ref_anchor as f32;
            let ref0 = self.scratch.ref0.get(k).map_or(&[][..], Vec::as_slice);
            let anchored = gamma > 0.0 && ref0.len() == sfi.x_ref.len();
            // The residual and the (anchored) update in one pass.
            let (mut ss, mut n) = (0.0f64, 0usize);
            let x_ref = &mut sfi.x_ref;
            let mut visit = |range: std::ops::Range<usize>| {
                n += range.len();
                let pixels = x_ref[range.clone()].iter_mut().zip(&patch[range.clone()]);
                if anchored {
                    for ((r, x), r0) in pixels.zip(&ref0[range]) {
                        let d = (x - *r) as f64;
                        ss += d * d;
                        *r = alpha * *r + (1.0 - alpha) * x;
                        *r += gamma * (r0 - *r);
                    }
                } else {
                    for (r, x) in pixels {
                        let d = (x - *r) as f64;
                        ss += d * d;
                        *r = alpha * *r + (1.0 - alpha) * x;
                    }
                }
            };
            for (run, (face, range)) in sfi.template.runs().enumerate() {
                let has_lids = eyes.run_has_eyes(run) && occluded[range.clone()].iter().any(|o| *o);
                if mask
                    && Self::hidden(
                        &self.model,
                        &self.config,
                        face,
                        &self.scratch.verts,
                        &self.scratch.pts,
                        b[5],
                    )
                {
                    if has_lids {
                        occluded[range].fill(false);
                    }
                    continue;
                }
                if has_lids {
                    // Some pixels of this run are behind the lids: leave them out.
                    for c in range {
                        if !std::mem::take(&mut occluded[c]) {
                            visit(c..c + 1);
                        }
                    }
                } else {
                    visit(range);
                }
            }
            residuals.push((ss / n.max(1) as f64).sqrt());
        }
        Ok((residuals, outside))
    }

    /// Replaces SFI `k`'s reference patch with `x_ref` (one computed by another
    /// tracker's [`Tracker::reference_update`], e.g. the pipeline's reference-update
    /// stage).
    pub fn set_reference(&mut self, k: usize, x_ref: &[f32]) -> Result<(), TrackError> {
        self.check_patch(k, "reference", x_ref)?;
        self.sfis[k].x_ref.copy_from_slice(x_ref);
        Ok(())
    }

    /// The references the anchored update pulls toward ([`TrackerConfig::ref_anchor`]),
    /// one per SFI: those the tracker was built with. Empty when `ref_anchor` is 0.
    pub fn anchors(&self) -> &[Vec<f32>] {
        &self.scratch.ref0
    }

    /// Replaces SFI `k`'s anchor (see [`Tracker::anchors`]), e.g. with the one a
    /// restarted pipeline stage kept in its checkpoint.
    pub fn set_anchor(&mut self, k: usize, x_ref0: &[f32]) -> Result<(), TrackError> {
        self.check_patch(k, "anchor", x_ref0)?;
        let anchor = self.scratch.ref0.get_mut(k).ok_or_else(|| {
            TrackError::Config("this tracker's reference update is not anchored".into())
        })?;
        anchor.copy_from_slice(x_ref0);
        Ok(())
    }

    /// That SFI `k` exists and `values` has one value per pixel of its template.
    fn check_patch(&self, k: usize, what: &str, values: &[f32]) -> Result<(), TrackError> {
        let sfi = self
            .sfis
            .get(k)
            .ok_or_else(|| TrackError::Config(format!("no SFI {k} in this tracker")))?;
        if values.len() != sfi.x_ref.len() {
            return Err(TrackError::Config(format!(
                "{what} for SFI `{}` has {} values, the template has {}",
                sfi.template.spec().name,
                values.len(),
                sfi.x_ref.len()
            )));
        }
        Ok(())
    }

    /// The current state.
    pub fn state(&self) -> &State {
        &self.state
    }

    /// Overrides the current state (e.g. the sensitivity experiment perturbs the pose).
    pub fn set_state(&mut self, b: State) {
        self.state = b;
    }

    /// The initial state b0.
    pub fn b0(&self) -> &State {
        &self.b0
    }

    /// The configuration.
    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// The trained SFIs.
    pub fn sfis(&self) -> &[TrainedSfi] {
        &self.sfis
    }

    /// The person's shape unit values.
    pub fn shape_units(&self) -> &[f64] {
        &self.shape_units
    }

    /// The camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The face model.
    pub fn model(&self) -> &FaceModel {
        &self.model
    }

    /// Runs only SFI `k`'s iterations on `frame` from state `b` (no reference update):
    /// the building block of the pipeline's per-SFI stages.
    pub fn refine_sfi(
        &mut self,
        k: usize,
        frame: &FrameView<'_>,
        b: &mut State,
    ) -> Result<(), TrackError> {
        let norm = self.config.normalisation;
        self.refine_sfi_with(k, b, |sfi, pts, _b, out| {
            sfi.template
                .warp_residual(frame, pts, norm, &sfi.x_ref, out)
                .map(|_| ())
                .map_err(TrackError::from)
        })
    }

    /// [`Tracker::refine_sfi`] with the residual supplied by `residual(sfi, pts, b, out)`:
    /// it must write `normalise(W(g(b), Y_t)) − x_ref` into `out` (the SFI's length), where
    /// `pts` are the projected vertices at `b`. `refine_sfi` warps the frame itself; the
    /// pipeline's unfused CCA stages ask the patch-warp stage for the patch instead.
    pub fn refine_sfi_with<E, F>(
        &mut self,
        k: usize,
        b: &mut State,
        mut residual: F,
    ) -> Result<(), E>
    where
        E: From<TrackError>,
        F: FnMut(&TrainedSfi, &[[f64; 2]], &State, &mut [f32]) -> Result<(), E>,
    {
        if k >= self.sfis.len() {
            return Err(TrackError::Config(format!(
                "no SFI {k}: the tracker has {}",
                self.sfis.len()
            ))
            .into());
        }
        let clamp = self.config.residual_clamp;
        let mask = self.config.mask_back_facing;
        let gaze = [b[EYEBALL_YAW_LEFT], b[EYEBALL_YAW_RIGHT]];
        for _ in 0..self.config.iterations {
            self.project(b);
            let sfi = &self.sfis[k];
            let patch = &mut self.scratch.patch[k];
            residual(sfi, &self.scratch.pts, b, patch)?;
            if let Some(c) = clamp {
                for x in patch.iter_mut() {
                    *x = x.clamp(-c, c);
                }
            }
            if mask {
                for (face, range) in sfi.template.runs() {
                    if Self::hidden(
                        &self.model,
                        &self.config,
                        face,
                        &self.scratch.verts,
                        &self.scratch.pts,
                        b[5],
                    ) {
                        patch[range].fill(0.0);
                    }
                }
            }
            let eyes = &self.scratch.eyes[k];
            if !eyes.is_empty() {
                eyes.for_covered(&b[N_POSE..], |c| patch[c] = 0.0);
            }
            let delta = &mut self.scratch.delta[..sfi.params.len()];
            sfi.g.apply_unchecked(patch, delta);
            for (&i, d) in sfi.params.iter().zip(delta.iter()) {
                b[i] += d;
                if i >= N_POSE {
                    let (lo, hi) = self.config.anim_limits[i - N_POSE];
                    b[i] = b[i].clamp(lo, hi);
                }
            }
            if self
                .config
                .gaze_hold_above
                .is_some_and(|h| b[EYES_CLOSED] > h)
            {
                b[EYEBALL_YAW_LEFT] = gaze[0];
                b[EYEBALL_YAW_RIGHT] = gaze[1];
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perturbation_grid_is_symmetric_and_dense_near_zero() {
        let scale = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let levels = [0.05, 0.12, 0.25, 0.45, 0.7, 1.0];
        let rows = perturbations(&scale, &levels, 317, 7);
        assert_eq!(rows.len(), 317);
        assert!(rows[0].iter().all(|v| *v == 0.0));
        for j in 0..6 {
            let mean: f64 = rows.iter().map(|r| r[j]).sum::<f64>() / 317.0;
            assert!(mean.abs() < 1e-12, "param {j} mean {mean}");
            let max = rows.iter().map(|r| r[j].abs()).fold(0.0, f64::max);
            assert!((max - scale[j]).abs() < 1e-12);
        }
        // Every row's negation is in the set.
        for r in &rows {
            let neg: Vec<f64> = r.iter().map(|v| -v).collect();
            assert!(rows.iter().any(|s| s == &neg));
        }
        // Dense near zero: the small levels are used more than the large ones.
        let frac = |lo: f64, hi: f64| {
            rows.iter()
                .flat_map(|r| r.iter().zip(&scale).map(|(v, s)| v.abs() / s))
                .filter(|f| *f > lo && *f <= hi)
                .count()
        };
        assert!(
            frac(0.0, 0.25) > frac(0.6, 1.0),
            "{} vs {}",
            frac(0.0, 0.25),
            frac(0.6, 1.0)
        );
        assert_eq!(
            perturbations(&scale, &levels, 317, 7),
            rows,
            "deterministic"
        );
    }

    #[test]
    fn configs_saved_without_the_anchor_load_with_the_papers_update() {
        let mut v = serde_json::to_value(TrackerConfig::default()).unwrap();
        let o = v.as_object_mut().unwrap();
        assert!(o.remove("ref_anchor").is_some());
        let c: TrackerConfig = serde_json::from_value(v).unwrap();
        // As it was trained: the paper's update.
        assert_eq!(c.ref_anchor, 0.0);
        assert_eq!(
            c,
            TrackerConfig {
                ref_anchor: 0.0,
                ..TrackerConfig::default()
            }
        );
        let bad = TrackerConfig {
            ref_anchor: 1.5,
            ..TrackerConfig::default()
        };
        assert!(bad.validate().is_err());
    }
}
