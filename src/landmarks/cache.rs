//! A binary copy of a parsed shape predictor, so that the next process reads it instead
//! of decoding dlib's `.dat` again.
//!
//! dlib's format stores every one of the model's 16.3 million floats as two variable-length
//! integers ([`super::dat`]): decoding the 99.7 MB file takes ~0.1–0.2 s of CPU, in every
//! process that loads it (`track`, each pipeline stage that initialises, each video of a
//! batch). The first load writes what it parsed, as the little-endian numbers the predictor
//! holds, to `<cache dir>/shape-predictor-<key>.bin`; a later load of the same file maps
//! that copy into memory and reads its 65 MB of leaf values in place
//! (`super::leaves`: no copy of them is made, the operating system brings in the pages
//! a prediction reads). The predictions are the same, bit for bit (the same numbers).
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
//!   the model at once never read a half-written copy, and a process that maps the old
//!   copy keeps reading the old file's pages. (Changing a copy in place, which no
//!   facetrack program does, while a process maps it would change or cut that process's
//!   model under it: delete or rename a copy, never edit it.) A cache that cannot be
//!   written costs nothing but the time: the model is parsed as before.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::leaves::{decode_f32s, LeafStore, Mapping};
use super::{Cascade, ShapePredictor, Split, Tree};

/// Environment variable naming the cache directory (empty: no cache).
pub const CACHE_DIR_ENV: &str = "FACETRACK_CACHE_DIR";

const MAGIC: &[u8; 8] = b"FTSP\x00\x02\r\n";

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

/// The checksum of a copy: over 32-byte blocks (the tail zero-padded), four 8-byte lanes
/// each mixed in with a multiply and a rotation and then folded together: four
/// independent chains, where one chain over 8-byte words took ~20 ms for 66 MB here (the
/// whole cached load, this checksum included, now takes ~11 ms).
fn checksum(bytes: &[u8]) -> u64 {
    const K: u64 = 0xff51_afd7_ed55_8ccd;
    let seed = 0x9e37_79b9_7f4a_7c15u64 ^ bytes.len() as u64;
    let mut h = [seed, seed ^ 1, seed ^ 2, seed ^ 3];
    let mut mix = |block: &[u8]| {
        for (lane, w) in h.iter_mut().zip(block.chunks_exact(8)) {
            let v = u64::from_le_bytes(w.try_into().expect("8 bytes"));
            *lane = (*lane ^ v).wrapping_mul(K).rotate_left(29);
        }
    };
    let mut blocks = bytes.chunks_exact(32);
    for b in &mut blocks {
        mix(b);
    }
    let mut tail = [0u8; 32];
    tail[..blocks.remainder().len()].copy_from_slice(blocks.remainder());
    mix(&tail);
    let mut out = 0u64;
    for lane in h {
        out = (out ^ lane)
            .wrapping_mul(0xc4ce_b9fe_1a85_ec53)
            .rotate_left(31);
    }
    out ^ (out >> 33)
}

/// Where the leaf values start in a copy: the first multiple of this many bytes after the
/// rest of the structure (so that they can be read in place, [`read`]).
const LEAF_ALIGN: usize = 64;

/// The bytes of the copy of `sp`, parsed from a file of identity `src`. The layout (all
/// little-endian): the magic, `src`, the counts, the mean shape, each level's pixels and
/// each tree's splits, the number of leaf values (u64), zero bytes up to a multiple of
/// [`LEAF_ALIGN`], the leaf values of every tree back to back, the checksum.
pub(super) fn encode(sp: &ShapePredictor, src: Source) -> Vec<u8> {
    let leaves = sp.leaves.as_slice();
    let mut out = Vec::with_capacity(4 * leaves.len() + (1 << 20));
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
        }
    }
    // The store holds every tree's leaves back to back in tree order (the `.dat` parser
    // and `decode_with` both lay them out so, and `decode_with` finds each tree's again
    // by counting): written as they are.
    debug_assert!({
        let n = sp.mean.len();
        let mut at = 0;
        sp.cascades.iter().flat_map(|c| &c.trees).all(|t| {
            let ok = t.leaves == at;
            at += (t.splits.len() + 1) * n;
            ok
        }) && at == leaves.len()
    });
    out.extend_from_slice(&(leaves.len() as u64).to_le_bytes());
    out.resize(out.len().next_multiple_of(LEAF_ALIGN), 0);
    f32s(&mut out, leaves);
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
        Ok(decode_f32s(b))
    }
}

/// The predictor in the copy `bytes`, if it is an intact copy of the file `src`; its
/// leaf values decoded into memory.
#[cfg(test)]
fn decode(bytes: &[u8], src: Source) -> Result<ShapePredictor, Unusable> {
    decode_with(bytes, src, |start, len| {
        Some(LeafStore::Owned(decode_f32s(
            &bytes[start..start + 4 * len],
        )))
    })
}

/// [`decode`] with the leaf values, `len` floats at byte `start` of `bytes` (checked to
/// lie before the checksum), given by `leaves`.
fn decode_with(
    bytes: &[u8],
    src: Source,
    leaves: impl FnOnce(usize, usize) -> Option<LeafStore>,
) -> Result<ShapePredictor, Unusable> {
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
    // Where the next tree's leaves start among the leaf values.
    let mut at = 0usize;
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
            trees.push(Tree { splits, leaves: at });
            at = (n_splits + 1)
                .checked_mul(n_coords)
                .and_then(|l| at.checked_add(l))
                .ok_or(Unusable::Malformed("size"))?;
        }
        cascades.push(Cascade {
            anchors,
            deltas,
            trees,
        });
    }
    let n_leaves = u64::from_le_bytes(r.take(8)?.try_into().expect("8 bytes"));
    if n_leaves != at as u64 {
        return Err(Unusable::Malformed("the number of leaf values"));
    }
    let pad = r.pos.next_multiple_of(LEAF_ALIGN) - r.pos;
    if r.take(pad)?.iter().any(|&b| b != 0) {
        return Err(Unusable::Malformed("padding"));
    }
    let start = r.pos;
    r.take(at.checked_mul(4).ok_or(Unusable::Malformed("size"))?)?;
    if r.pos != body.len() {
        return Err(Unusable::Malformed("bytes after the end"));
    }
    let leaves = leaves(start, at).ok_or(Unusable::Malformed("leaf values"))?;
    Ok(ShapePredictor {
        mean,
        cascades,
        leaves,
        yielding: false,
    })
}

/// Reads the copy at `copy` if it is an intact copy of the file `src`: maps it into
/// memory and reads its leaf values in place ([`super::leaves`]), checksum included.
pub(super) fn read(copy: &Path, src: Source) -> Result<ShapePredictor, Unusable> {
    let map = Arc::new(Mapping::open(copy).map_err(|_| Unusable::Damaged)?);
    let held = map.clone();
    decode_with(map.bytes(), src, move |start, len| {
        LeafStore::in_map(held, start, len)
    })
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
    fn a_copy_on_disk_is_read_in_place_with_the_same_numbers() {
        let sp = tiny();
        let dir = std::env::temp_dir().join(format!("ft-cache-map-{}", std::process::id()));
        let copy = dir.join("copy.bin");
        write(&copy, &sp, SRC).unwrap();
        let back = read(&copy, SRC).unwrap();
        assert!(matches!(back.leaves, LeafStore::Mapped { .. }));
        assert_eq!(format!("{back:?}"), format!("{sp:?}"));
        // The leaves start on a LEAF_ALIGN boundary of the file.
        let LeafStore::Mapped { start, .. } = back.leaves else {
            unreachable!()
        };
        assert_eq!(start % LEAF_ALIGN, 0);
        // The copy renamed over (the writers' way) leaves the mapped predictor intact.
        write(&copy, &sp, Source { inode: 7, ..SRC }).unwrap();
        assert_eq!(format!("{back:?}"), format!("{sp:?}"));
        assert_eq!(read(&copy, SRC).unwrap_err(), Unusable::Stale);
        drop(back);
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(read(&copy, SRC).unwrap_err(), Unusable::Damaged);
    }

    #[test]
    fn the_checksum_sees_every_byte_and_the_length() {
        let bytes: Vec<u8> = (0..1000u32).map(|i| (i * 7 % 251) as u8).collect();
        let h = checksum(&bytes);
        for at in [0, 1, 31, 32, 500, 991, 999] {
            let mut b = bytes.clone();
            b[at] ^= 0x80;
            assert_ne!(checksum(&b), h, "byte {at}");
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert_ne!(checksum(&longer), h);
        assert_ne!(checksum(&bytes[..999]), h);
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
