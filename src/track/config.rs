//! The tracker's configuration: its SFIs (raster, corrected state entries, training
//! size), the iterations, the reference update, the training perturbations, the limits
//! of the animation parameters, with the paper's values as defaults.

use serde::{Deserialize, Serialize};

use super::{TrackError, EYES_CLOSED};
use crate::model::{N_ANIM, N_POSE, N_STATE};
use crate::warp::{Normalisation, SfiSpec};

/// One SFI of the tracker: its raster, the state entries it corrects, its training size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SfiConfig {
    /// Raster and region.
    pub spec: SfiSpec,
    /// State indices (0..15) this SFI corrects.
    pub params: Vec<usize>,
    /// Number of training perturbations.
    pub samples: usize,
    /// Nuisance perturbation during training: each sample also moves the parameters that
    /// this SFI does *not* correct, uniformly within ±`nuisance`·range, so that G learns
    /// to ignore their errors (0 = the paper's training).
    pub nuisance: f64,
    /// Leave out the pixels of the eye openings that the lids cover at the state being
    /// evaluated (see [`super::lids`]), in training, tracking and the reference update.
    #[serde(default)]
    pub mask_lids: bool,
}

/// Tracker configuration. Defaults are the paper's (see [`TrackerConfig::default`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackerConfig {
    /// SFIs in tracking order.
    pub sfis: Vec<SfiConfig>,
    /// Iterations per SFI per frame.
    pub iterations: usize,
    /// Reference update factor α.
    pub alpha: f64,
    /// Photometric normalisation of patches.
    pub normalisation: Normalisation,
    /// Largest training perturbation per state entry: radians for rotations, model units
    /// for tx/ty, a fraction of tz0 for tz, parameter units for animation.
    pub ranges: [f64; N_STATE],
    /// Perturbation levels as fractions of the range (dense near 0, coarse far).
    pub levels: Vec<f64>,
    /// Seed of the combination sampler.
    pub seed: u64,
    /// CCA truncation.
    pub cca_rel_tol: f64,
    /// Clamp every residual pixel to ±this (patch units) before applying G: limits the
    /// pull of outliers (occluders, background). `None` keeps the paper's plain residual.
    pub residual_clamp: Option<f32>,
    /// Zero the residual of pixels whose triangle faces away from the camera.
    pub mask_back_facing: bool,
    /// Also zero the residual of triangles seen nearly edge-on: those whose normal makes
    /// a cosine below this with the direction to the camera (0 = back-facing only).
    pub grazing_cos: f64,
    /// Valid interval of each animation parameter; estimates are clamped into it.
    pub anim_limits: [(f64, f64); N_ANIM],
    /// Gaze is unobservable behind closed lids: while the estimated `eyes_closed` is above
    /// this value, the eyeball yaws keep their value of the previous frame.
    pub gaze_hold_above: Option<f64>,
    /// Passes over the whole SFI sequence per frame (each with `iterations` per SFI).
    pub passes: usize,
    /// Anchored reference update: after `x_ref ← α·x_ref + (1 − α)·x̂`, each updated pixel
    /// is also pulled toward the reference trained on frame 0, `x_ref ← x_ref +
    /// γ·(x_ref0 − x_ref)` (0 = the paper's update). `x_ref0` (the tracker's
    /// [`super::Tracker::anchors`]) is the reference the tracker was built with: trained
    /// on frame 0, or loaded from a trained-model file (written right after training, so
    /// the same); a pipeline reference-update stage keeps it in its checkpoint. A
    /// configuration saved without this field (older trained-model files) loads with 0,
    /// as it was trained.
    #[serde(default)]
    pub ref_anchor: f64,
}

impl Default for TrackerConfig {
    /// Paper defaults: SFIs pose (96x72, params 0–5, 317 samples), upper face (86x28,
    /// eyebrow lowerer, outer brow raiser, eyes closed, both eyeball yaws; 240 samples),
    /// mouth (88x42, upper lip raiser, jaw drop, mouth stretch, lip corner depressor; 200
    /// samples); 5 iterations; α = 0.99; zero-mean/unit-variance patches.
    ///
    /// Chosen on the synthetic scenarios (`examples/tune.rs`, numbers in docs/tracking.md
    /// and docs/accuracy.md):
    /// training ranges ±6° rotations, ±0.12 tx/ty, ±4 % of tz, ±0.8 for the AUV parameters
    /// except ±0.4 for eyes closed, and ±0.4 for eyeball yaw; triangles seen at a cosine
    /// below 0.2 (back-facing or nearly edge-on) masked out of the residual and of the
    /// reference update; in the pose and upper-face SFIs, the eye-opening pixels that the
    /// lids cover at the state being evaluated left out of training, residual and
    /// reference update ([`super::lids`]); nuisance training (0.3 of the animation ranges
    /// for the pose SFI, 0.1 of the other ranges for the animation SFIs), which decouples the
    /// sequential SFIs; gaze held while `eyes_closed` > 0.3; animation parameters clamped
    /// to [−1, 1.5], except `eyes_closed`, clamped to its physical range [0, 1] (open to
    /// shut lids); the paper's reference update (α = 0.99) pulled toward the frame-0
    /// reference with γ = 0.02 ([`TrackerConfig::ref_anchor`]: without it the references
    /// drift, and `eyes_closed` with them).
    fn default() -> Self {
        let d = 6f64.to_radians();
        Self {
            sfis: vec![
                SfiConfig {
                    spec: SfiSpec::pose(),
                    params: (0..N_POSE).collect(),
                    samples: 317,
                    nuisance: 0.3,
                    mask_lids: true,
                },
                SfiConfig {
                    spec: SfiSpec::upper(),
                    params: vec![10, 11, 12, 13, 14],
                    samples: 240,
                    nuisance: 0.1,
                    mask_lids: true,
                },
                SfiConfig {
                    spec: SfiSpec::mouth(),
                    params: vec![6, 7, 8, 9],
                    samples: 200,
                    nuisance: 0.1,
                    mask_lids: false,
                },
            ],
            iterations: 5,
            alpha: 0.99,
            normalisation: Normalisation::ZeroMeanUnitVar,
            ranges: [
                d, d, d, 0.12, 0.12, 0.04, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.4, 0.4, 0.4,
            ],
            levels: vec![0.05, 0.12, 0.25, 0.45, 0.7, 1.0],
            seed: 0x5eed_f00d,
            cca_rel_tol: 1e-4,
            residual_clamp: None,
            mask_back_facing: true,
            grazing_cos: 0.2,
            anim_limits: {
                // eyes_closed (AUV6): 0 is the neutral open lid, 1 the shut lid (measured:
                // without the lower bound the estimate drifts below 0 with open eyes).
                let mut l = [(-1.0, 1.5); N_ANIM];
                l[EYES_CLOSED - N_POSE] = (0.0, 1.0);
                l
            },
            gaze_hold_above: Some(0.3),
            passes: 1,
            ref_anchor: 0.02,
        }
    }
}

impl TrackerConfig {
    /// Checks indices, counts and ranges.
    pub fn validate(&self) -> Result<(), TrackError> {
        let bad = |s: String| Err(TrackError::Config(s));
        if self.sfis.is_empty() {
            return bad("at least one SFI is needed".into());
        }
        for s in &self.sfis {
            if s.params.is_empty() || s.params.iter().any(|&p| p >= N_STATE) {
                return bad(format!(
                    "SFI `{}`: params must be state indices 0..{N_STATE}, got {:?}",
                    s.spec.name, s.params
                ));
            }
            if s.samples < 2 * s.params.len() + 2 {
                return bad(format!(
                    "SFI `{}`: {} training samples are too few for {} parameters (need at least {})",
                    s.spec.name,
                    s.samples,
                    s.params.len(),
                    2 * s.params.len() + 2
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.alpha) {
            return bad(format!("alpha must be in [0, 1], got {}", self.alpha));
        }
        if !(0.0..=1.0).contains(&self.ref_anchor) {
            return bad(format!(
                "ref_anchor must be in [0, 1], got {}",
                self.ref_anchor
            ));
        }
        if self.levels.is_empty() || self.levels.iter().any(|l| !(*l > 0.0 && *l <= 1.0)) {
            return bad("levels must be fractions in (0, 1]".into());
        }
        if self.ranges.iter().any(|r| !(r.is_finite() && *r > 0.0)) {
            return bad("ranges must be finite and > 0".into());
        }
        Ok(())
    }
}
