//! A binary copy of a parsed shape predictor, so that the next process reads it instead
//! of decoding dlib's `.dat` again.
//!
//! dlib's format stores every one of the model's 16.3 million floats as two variable-length
//! integers ([`super::dat`]): decoding the 99.7 MB file takes ~0.1–0.2 s of CPU, in every
//! process that loads it (`track`, each pipeline stage that initialises, each video of a
//! batch). The first load writes what it parsed, as the little-endian numbers the predictor
//! holds, to `<cache dir>/shape-predictor-<key>.bin`; a later load of the same file reads
//! that copy back. The predictions are the same, bit for bit (the same numbers).
//!
//! - **Which file:** the key is a hash of the model's absolute path; the copy also records
//!   the model file's size, modification time and inode, and is used only when all three
//!   still match (a model replaced in place, even with the same size, is parsed again).
//! - **Integrity:** the copy ends with a checksum of everything before it; a copy that is
//!   truncated, damaged or of another version is not used (the `.dat` is parsed and the
//!   copy written again). Its structure is checked as the `.dat`'s is, so no copy can make
//!   a prediction read out of bounds.
//! - **Where:** `$FACETRACK_CACHE_DIR`, else `$XDG_CACHE_HOME/facetrack`, else
//!   `$HOME/.cache/facetrack`; `FACETRACK_CACHE_DIR=` (empty) turns the copy off. A copy
//!   takes 66 MB. It is written to a temporary file and renamed, so processes that load
//!   the model at once never read a half-written copy. A cache that cannot be written
//!   costs nothing but the time: the model is parsed as before.

use std::io::Write;
use std::path::{Path, PathBuf};

use super::{Cascade, ShapePredictor, Split, Tree};

/// Environment variable naming the cache directory (empty: no cache).
pub const CACHE_DIR_ENV: &str = "FACETRACK_CACHE_DIR";

const MAGIC: &[u8; 8] = b"FTSP\x00\x01\r\n";

/// The cache directory, or `None` when the cache is off or no directory is known.
pub fn cache_dir() -> Option<PathBuf> {
    if let Some(v) = std::env::var_os(CACHE_DIR_ENV) {
        return (!v.is_empty()).then(|| PathBuf::from(v));
    }
    if let Some(v) = std::env::var_os("XDG_CACHE_HOME").filter(|v| !v.is_empty()) {
        return Some(PathBuf::from(v).join("facetrack"));
    }
    let home = std::env::var_os("HOME").filter(|v| !v.is_empty())?;
    Some(PathBuf::from(home).join(".cache").join("facetrack"))
}

/// Where [`super::ShapePredictor::load_cached`] got the predictor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Loaded {
    /// From the binary copy in the cache.
    FromCopy,
    /// Parsed from the `.dat`; whether a copy was written.
    Parsed {
        /// The copy was written (the cache is on and writable).
        copy_written: bool,
    },
}

/// What identifies the model file a copy was made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Source {
    size: u64,
    mtime_ns: i128,
    inode: u64,
}

impl Source {
    /// The identity of the file `meta` describes.
    pub(super) fn of(meta: &std::fs::Metadata) -> Self {
        use std::os::unix::fs::MetadataExt;
        Self {
            size: meta.len(),
            mtime_ns: i128::from(meta.mtime()) * 1_000_000_000 + i128::from(meta.mtime_nsec()),
            inode: meta.ino(),
        }
    }
}

/// The copy's file for the model at `model` (absolute or not) in `dir`.
pub(super) fn copy_path(dir: &Path, model: &Path) -> PathBuf {
    let abs = std::path::absolute(model).unwrap_or_else(|_| model.to_path_buf());
    let key = fnv1a(abs.as_os_str().as_encoded_bytes());
    dir.join(format!("shape-predictor-{key:016x}.bin"))
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The checksum of a copy: over 8-byte words (the tail zero-padded), each mixed in with a
/// multiply and a rotation, ~10 ms for 66 MB.
fn checksum(bytes: &[u8]) -> u64 {
    let mut h = 0x9e37_79b9_7f4a_7c15u64 ^ bytes.len() as u64;
    let mut words = bytes.chunks_exact(8);
    for w in &mut words {
        let v = u64::from_le_bytes(w.try_into().expect("8 bytes"));
        h = (h ^ v).wrapping_mul(0xff51_afd7_ed55_8ccd).rotate_left(29);
    }
    let mut tail = [0u8; 8];
    tail[..words.remainder().len()].copy_from_slice(words.remainder());
    h = (h ^ u64::from_le_bytes(tail)).wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    h ^ (h >> 33)
}

/// The bytes of the copy of `sp`, parsed from a file of identity `src`.
pub(super) fn encode(sp: &ShapePredictor, src: Source) -> Vec<u8> {
    let leaves: usize = sp
        .cascades
        .iter()
        .flat_map(|c| &c.trees)
        .map(|t| t.leaves.len())
        .sum();
    let mut out = Vec::with_capacity(4 * leaves + (1 << 20));
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&src.size.to_le_bytes());
    out.extend_from_slice(&src.mtime_ns.to_le_bytes());
    out.extend_from_slice(&src.inode.to_le_bytes());
    let u32s = |out: &mut Vec<u8>, v: usize| out.extend_from_slice(&(v as u32).to_le_bytes());
    let f32s = |out: &mut Vec<u8>, v: &[f32]| {
        for x in v {
            out.extend_from_slice(&x.to_le_bytes());
        }
    };
    u32s(&mut out, sp.mean.len());
    u32s(&mut out, sp.cascades.len());
    f32s(&mut out, &sp.mean);
    for c in &sp.cascades {
        u32s(&mut out, c.anchors.len());
        u32s(&mut out, c.trees.len());
        for &a in &c.anchors {
            u32s(&mut out, a as usize);
        }
        for d in &c.deltas {
            f32s(&mut out, d);
        }
        for t in &c.trees {
            u32s(&mut out, t.splits.len());
            for s in &t.splits {
                u32s(&mut out, s.a as usize);
                u32s(&mut out, s.b as usize);
                f32s(&mut out, &[s.thresh]);
            }
            f32s(&mut out, &t.leaves);
        }
    }
    let sum = checksum(&out);
    out.extend_from_slice(&sum.to_le_bytes());
    out
}

/// Why a copy was not used (never shown as an error: the `.dat` is parsed instead).
#[derive(Debug, PartialEq, Eq)]
pub(super) enum Unusable {
    /// Not a copy of this version, or damaged (checksum).
    Damaged,
    /// A copy of another file, or of this file before it changed.
    Stale,
    /// Its structure does not hold (checked like the `.dat`'s).
    Malformed(&'static str),
}

struct Cursor<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl Cursor<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], Unusable> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or(Unusable::Malformed("truncated"))?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u32(&mut self) -> Result<usize, Unusable> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")) as usize)
    }
    fn f32s(&mut self, n: usize) -> Result<Vec<f32>, Unusable> {
        let b = self.take(n.checked_mul(4).ok_or(Unusable::Malformed("size"))?)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }
}

/// The predictor in the copy `bytes`, if it is an intact copy of the file `src`.
pub(super) fn decode(bytes: &[u8], src: Source) -> Result<ShapePredictor, Unusable> {
    if bytes.len() < MAGIC.len() + 8 || &bytes[..MAGIC.len()] != MAGIC {
        return Err(Unusable::Damaged);
    }
    let (body, sum) = bytes.split_at(bytes.len() - 8);
    if checksum(body) != u64::from_le_bytes(sum.try_into().expect("8 bytes")) {
        return Err(Unusable::Damaged);
    }
    let mut r = Cursor {
        bytes: body,
        pos: MAGIC.len(),
    };
    let size = u64::from_le_bytes(r.take(8)?.try_into().expect("8 bytes"));
    let mtime_ns = i128::from_le_bytes(r.take(16)?.try_into().expect("16 bytes"));
    let inode = u64::from_le_bytes(r.take(8)?.try_into().expect("8 bytes"));
    if (Source {
        size,
        mtime_ns,
        inode,
    }) != src
    {
        return Err(Unusable::Stale);
    }
    let n_coords = r.u32()?;
    let n_levels = r.u32()?;
    if n_coords == 0 || n_coords % 2 != 0 {
        return Err(Unusable::Malformed("mean shape"));
    }
    let mean = r.f32s(n_coords)?;
    let mut cascades = Vec::with_capacity(n_levels.min(64));
    for _ in 0..n_levels {
        let n_pixels = r.u32()?;
        let n_trees = r.u32()?;
        let anchors = (0..n_pixels)
            .map(|_| {
                let a = r.u32()?;
                (a < n_coords / 2)
                    .then_some(a as u32)
                    .ok_or(Unusable::Malformed("anchor index"))
            })
            .collect::<Result<Vec<u32>, Unusable>>()?;
        let deltas = r
            .f32s(2 * n_pixels)?
            .chunks_exact(2)
            .map(|d| [d[0], d[1]])
            .collect();
        let mut trees = Vec::with_capacity(n_trees.min(1 << 16));
        for _ in 0..n_trees {
            let n_splits = r.u32()?;
            if !(n_splits + 1).is_power_of_two() {
                return Err(Unusable::Malformed("not a full binary tree"));
            }
            let mut splits = Vec::with_capacity(n_splits.min(1 << 16));
            for _ in 0..n_splits {
                let (a, b) = (r.u32()?, r.u32()?);
                if a.max(b) >= n_pixels {
                    return Err(Unusable::Malformed("split pixel index"));
                }
                let thresh = r.f32s(1)?[0];
                splits.push(Split {
                    a: a as u32,
                    b: b as u32,
                    thresh,
                });
            }
            let leaves = r.f32s((n_splits + 1) * n_coords)?;
            trees.push(Tree { splits, leaves });
        }
        cascades.push(Cascade {
            anchors,
            deltas,
            trees,
        });
    }
    if r.pos != body.len() {
        return Err(Unusable::Malformed("bytes after the end"));
    }
    Ok(ShapePredictor { mean, cascades })
}

/// Reads the copy at `copy` if it is an intact copy of the file `src`.
pub(super) fn read(copy: &Path, src: Source) -> Result<ShapePredictor, Unusable> {
    let bytes = std::fs::read(copy).map_err(|_| Unusable::Damaged)?;
    decode(&bytes, src)
}

/// Writes the copy of `sp` (parsed from the file `src`) to `copy`, through a temporary
/// file renamed into place.
pub(super) fn write(copy: &Path, sp: &ShapePredictor, src: Source) -> std::io::Result<()> {
    if let Some(dir) = copy.parent() {
        std::fs::create_dir_all(dir)?;
    }
    // Unique to this process and call: threads and processes may write at once.
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = copy.with_extension(format!("tmp{}-{call}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(&encode(sp, src))?;
        f.sync_all()?;
        std::fs::rename(&tmp, copy)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> ShapePredictor {
        super::super::dat::parse(&super::super::dat::write::tiny(), Path::new("m.dat")).unwrap()
    }

    const SRC: Source = Source {
        size: 123,
        mtime_ns: 456_000_000_789,
        inode: 42,
    };

    #[test]
    fn a_copy_decodes_to_the_same_numbers() {
        let sp = tiny();
        let back = decode(&encode(&sp, SRC), SRC).unwrap();
        assert_eq!(format!("{back:?}"), format!("{sp:?}"));
    }

    #[test]
    fn a_stale_damaged_or_cut_copy_is_not_used() {
        let sp = tiny();
        let bytes = encode(&sp, SRC);
        let other = Source { inode: 43, ..SRC };
        assert_eq!(decode(&bytes, other).unwrap_err(), Unusable::Stale);
        let touched = Source {
            mtime_ns: SRC.mtime_ns + 1,
            ..SRC
        };
        assert_eq!(decode(&bytes, touched).unwrap_err(), Unusable::Stale);
        for at in [0, 10, bytes.len() / 2, bytes.len() - 1] {
            let mut bad = bytes.clone();
            bad[at] ^= 0x04;
            assert_eq!(
                decode(&bad, SRC).unwrap_err(),
                Unusable::Damaged,
                "byte {at}"
            );
        }
        for len in [0, 5, bytes.len() / 2, bytes.len() - 1] {
            assert!(decode(&bytes[..len], SRC).is_err(), "cut at {len}");
        }
    }

    #[test]
    fn a_well_summed_copy_with_a_bad_index_is_refused() {
        // A copy whose checksum holds but whose structure does not (written by another
        // program, say) is refused, never used to index out of bounds.
        let mut sp = tiny();
        sp.cascades[0].trees[0].splits[0].a = 1_000;
        let bytes = encode(&sp, SRC);
        assert_eq!(
            decode(&bytes, SRC).unwrap_err(),
            Unusable::Malformed("split pixel index")
        );
    }

    #[test]
    fn the_cache_directory_follows_the_environment() {
        // Only the function's logic over given values: the process environment is shared
        // by the tests, so it is not changed here.
        let dir = Path::new("/tmp/c");
        let a = copy_path(dir, Path::new("/usr/share/dlib/x.dat"));
        let b = copy_path(dir, Path::new("/usr/share/dlib/y.dat"));
        assert_ne!(a, b);
        assert!(a.starts_with(dir));
        assert_eq!(a, copy_path(dir, Path::new("/usr/share/dlib/x.dat")));
    }
}
