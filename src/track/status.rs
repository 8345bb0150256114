//! The tracking status of a frame (`init`, `tracked`, `corrected`, `lost`, `reacquired`,
//! and `gt` for ground truth): what the tracker says of each frame, written in the
//! `status` column of states.csv ([`crate::io::states_csv`] re-exports it).

use std::str::FromStr;

/// Tracking status of one frame.
///
/// In the file and in serde formats it is the lowercase word: `init`, `tracked`, `lost`,
/// `reacquired`, `gt`, `corrected`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// First frame, where the model was initialised (frame 0).
    Init,
    /// Tracked from the previous frame.
    Tracked,
    /// Tracking failed on this frame.
    Lost,
    /// Tracking was found again after being lost.
    Reacquired,
    /// Ground-truth row (`gt.csv`).
    Gt,
    /// The drift correction's landmarks disagreed with the tracked mesh: the check of an
    /// earlier frame `n` (this frame is `n + delay`) measured a disagreement above
    /// `reset_above` (0.08 of the eye distance by default), and this frame's state was
    /// set from the landmarks (a reset), or, above `lost_above` (0.25), the face was
    /// searched and acquired again on this frame. The frames since the last check that
    /// agreed may be off by that much. Where the search finds no face the frame is
    /// `lost` instead. The events log names the check and its disagreement.
    Corrected,
}

impl Status {
    /// Every status, in declaration order.
    pub const ALL: [Status; 6] = [
        Status::Init,
        Status::Tracked,
        Status::Lost,
        Status::Reacquired,
        Status::Gt,
        Status::Corrected,
    ];

    /// The word written in the `status` column.
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Init => "init",
            Status::Tracked => "tracked",
            Status::Lost => "lost",
            Status::Reacquired => "reacquired",
            Status::Gt => "gt",
            Status::Corrected => "corrected",
        }
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Error of [`Status::from_str`]: the word is not a known status.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown status `{0}`: expected {STATUS_EXPECTED}")]
pub struct ParseStatusError(pub String);

/// The statuses, as an error message lists them.
pub const STATUS_EXPECTED: &str =
    "one of `init`, `tracked`, `lost`, `reacquired`, `gt`, `corrected`";

impl FromStr for Status {
    type Err = ParseStatusError;

    /// Parses the exact lowercase word (`tracked`, not `Tracked`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Status::ALL
            .into_iter()
            .find(|st| st.as_str() == s)
            .ok_or_else(|| ParseStatusError(s.to_owned()))
    }
}
