//! Which part of a manifest this process does: `--shard I/N`, a Kubernetes Indexed Job
//! (`JOB_COMPLETION_INDEX` with `--shards N`) or a Slurm job array
//! (`SLURM_ARRAY_TASK_ID`, `SLURM_ARRAY_TASK_COUNT`, `SLURM_ARRAY_TASK_MIN`).
//!
//! Shard I of N takes the entries whose 0-based position in the manifest is I modulo N
//! (round robin). By position rather than by a hash of the entry: the N shards differ
//! in size by one video at most (a hash leaves a small manifest unbalanced), and
//! appending videos to a manifest keeps every earlier video on its shard. Editing the
//! middle of a manifest moves videos between shards, which costs nothing more than
//! the move: the shards share one output folder and every shard skips finished videos.

use thiserror::Error;

/// Errors of [`resolve`] and of parsing `I/N`.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum ShardError {
    /// Not `I/N` with 0 <= I < N.
    #[error("{what} `{value}`: {hint}")]
    Bad {
        /// Where the value came from (`--shard`, an environment variable).
        what: String,
        /// The value.
        value: String,
        /// What is expected.
        hint: String,
    },
    /// A half of a pair is missing.
    #[error("{0}")]
    Missing(String),
}

/// Shard `index` of `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// 0-based.
    pub index: usize,
    /// At least 1.
    pub count: usize,
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = ShardError;

    fn from_str(s: &str) -> Result<Self, ShardError> {
        let bad = |hint: &str| ShardError::Bad {
            what: "--shard".into(),
            value: s.into(),
            hint: hint.into(),
        };
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| bad("expected I/N, e.g. 0/4 (shards are numbered from 0)"))?;
        let i = number("--shard", s, i)?;
        let n = number("--shard", s, n)?;
        checked(i, n).ok_or_else(|| {
            bad("expected I/N with N >= 1 and 0 <= I < N (shards are numbered from 0)")
        })
    }
}

fn number(what: &str, whole: &str, s: &str) -> Result<usize, ShardError> {
    s.trim().parse().map_err(|_| ShardError::Bad {
        what: what.into(),
        value: whole.into(),
        hint: format!("`{s}` is not a non-negative whole number"),
    })
}

fn checked(index: usize, count: usize) -> Option<Shard> {
    (count >= 1 && index < count).then_some(Shard { index, count })
}

/// The shard of this process: `--shard` if given; else `JOB_COMPLETION_INDEX` with
/// `--shards N`; else a Slurm array task (its ID less `SLURM_ARRAY_TASK_MIN`, of
/// `SLURM_ARRAY_TASK_COUNT`); else none (the whole manifest). `env` reads a variable.
pub fn resolve(
    flag: Option<Shard>,
    shards: Option<usize>,
    env: &dyn Fn(&str) -> Option<String>,
) -> Result<Option<Shard>, ShardError> {
    if let Some(s) = flag {
        if shards.is_some() {
            return Err(ShardError::Missing(
                "--shard I/N and --shards N are two ways to say the same: give one".into(),
            ));
        }
        return Ok(Some(s));
    }
    let var = |name: &str| -> Result<Option<usize>, ShardError> {
        match env(name) {
            None => Ok(None),
            Some(v) => number(name, &v, &v).map(Some),
        }
    };
    if let Some(count) = shards {
        let index = var("JOB_COMPLETION_INDEX")?.ok_or_else(|| {
            ShardError::Missing(format!(
                "--shards {count}: JOB_COMPLETION_INDEX is not set (Kubernetes sets it in an \
                 Indexed Job; elsewhere use --shard I/{count})"
            ))
        })?;
        return checked(index, count)
            .map(Some)
            .ok_or_else(|| ShardError::Bad {
                what: "JOB_COMPLETION_INDEX".into(),
                value: index.to_string(),
                hint: format!(
                    "must be below --shards {count} (set the Job's completions to {count})"
                ),
            });
    }
    if let Some(id) = var("SLURM_ARRAY_TASK_ID")? {
        let count = var("SLURM_ARRAY_TASK_COUNT")?.ok_or_else(|| {
            ShardError::Missing(
                "SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not".into(),
            )
        })?;
        let min = var("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
        let index = id.checked_sub(min).unwrap_or(usize::MAX);
        return checked(index, count)
            .map(Some)
            .ok_or_else(|| ShardError::Bad {
                what: "SLURM_ARRAY_TASK_ID".into(),
                value: id.to_string(),
                hint: format!(
                    "task {id} of an array from {min} with {count} tasks is not one of \
                 {min}..{}: use a contiguous --array without a step (e.g. --array=0-{})",
                    min + count,
                    count.saturating_sub(1)
                ),
            });
    }
    Ok(None)
}

/// The items of `shard` (all of them for `None`), in order.
pub fn select<T>(items: Vec<T>, shard: Option<Shard>) -> Vec<T> {
    match shard {
        None => items,
        Some(s) => items
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % s.count == s.index)
            .map(|(_, t)| t)
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env_of(vars: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let v: Vec<(String, String)> = vars
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect();
        move |k| v.iter().find(|(a, _)| a == k).map(|(_, b)| b.clone())
    }

    #[test]
    fn parses_and_rejects_shard_flags() {
        assert_eq!("1/3".parse(), Ok(Shard { index: 1, count: 3 }));
        for bad in ["3/3", "0/0", "1", "a/2", "-1/2", "1/2/3"] {
            let e = bad.parse::<Shard>().unwrap_err().to_string();
            assert!(e.starts_with(&format!("--shard `{bad}`: ")), "{e}");
        }
    }

    #[test]
    fn kubernetes_and_slurm_indices() {
        let none = env_of(&[]);
        assert_eq!(resolve(None, None, &none), Ok(None));
        let k8s = env_of(&[("JOB_COMPLETION_INDEX", "2")]);
        assert_eq!(
            resolve(None, Some(4), &k8s),
            Ok(Some(Shard { index: 2, count: 4 }))
        );
        let e = resolve(None, Some(2), &k8s).unwrap_err().to_string();
        assert!(e.contains("must be below --shards 2"), "{e}");
        let e = resolve(None, Some(2), &none).unwrap_err().to_string();
        assert!(e.contains("JOB_COMPLETION_INDEX is not set"), "{e}");
        let slurm = env_of(&[
            ("SLURM_ARRAY_TASK_ID", "5"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_MIN", "3"),
        ]);
        assert_eq!(
            resolve(None, None, &slurm),
            Ok(Some(Shard { index: 2, count: 4 }))
        );
        let stepped = env_of(&[
            ("SLURM_ARRAY_TASK_ID", "6"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
        ]);
        let e = resolve(None, None, &stepped).unwrap_err().to_string();
        assert!(e.contains("without a step"), "{e}");
        let junk = env_of(&[("SLURM_ARRAY_TASK_ID", "x")]);
        let e = resolve(None, None, &junk).unwrap_err().to_string();
        assert!(e.starts_with("SLURM_ARRAY_TASK_ID `x`"), "{e}");
        // The flag wins over the environment.
        let s = Shard { index: 0, count: 2 };
        assert_eq!(resolve(Some(s), None, &slurm), Ok(Some(s)));
        assert!(resolve(Some(s), Some(2), &none).is_err());
    }

    #[test]
    fn shards_partition_the_manifest() {
        let all: Vec<usize> = (0..11).collect();
        let mut seen = Vec::new();
        for i in 0..3 {
            let part = select(all.clone(), Some(Shard { index: i, count: 3 }));
            assert!(part.len() == 3 || part.len() == 4);
            seen.extend(part);
        }
        seen.sort();
        assert_eq!(seen, all);
        assert_eq!(
            select(vec![7, 8, 9], Some(Shard { index: 1, count: 2 })),
            [8]
        );
    }
}
