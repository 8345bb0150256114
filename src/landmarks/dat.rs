//! Reader of dlib's serialisation of a `shape_predictor` (the `.dat` files of dlib's
//! landmark models, e.g. Debian's `/usr/share/dlib/shape_predictor_68_face_landmarks.dat`).
//!
//! The format, as dlib 19.x writes it (`dlib/serialize.h`, `dlib/float_details.h`,
//! `dlib/matrix/matrix.h`, `dlib/image_processing/shape_predictor.h`):
//!
//! - an integer is one control byte and then up to 8 little-endian magnitude bytes: the
//!   control byte's low 4 bits are the number of bytes that follow (1..=sizeof), its bit
//!   0x80 the sign (signed types only; unsigned types reject it);
//! - a float is two integers, the mantissa (`i64`) and the exponent (`i16`), the value
//!   `mantissa · 2^exponent`; exponents 32000, 32001, 32002 mean +inf, −inf, NaN;
//! - a `std::vector` is its length (`unsigned long`) and its elements;
//! - a `matrix` is its rows and columns (`long`, written negated) and its elements in row
//!   order; a `dlib::vector<float,2>` is x and y;
//! - a shape predictor is the version (`int`, 1), the mean shape (a column of 2n floats,
//!   x0 y0 x1 y1 …, in the unit box), the forests (per cascade level, its trees: each tree
//!   its splits `(idx1, idx2, thresh)` in breadth-first order and its leaf vectors), and per
//!   level the feature pixels as anchor landmark indices and deltas from the mean shape.
//!
//! Everything is checked while reading (counts against what is left of the file, the tree
//! shapes, the indices), so that a damaged file gives one error with its byte offset and
//! never a panic or a huge allocation.

use std::path::Path;

use super::leaves::LeafStore;
use super::{Cascade, LandmarkError, ShapePredictor, Split, Tree};

/// 2^e, exactly: built from its bits where 2^e is a normal f64 (the same value as
/// `2f64.powi(e)`, which is exact there too, at a fraction of the cost: 2.4 million
/// floats are read from dlib's model), else `powi`.
fn pow2(e: i32) -> f64 {
    // Out of line: inlined, LLVM computes the `powi` for every float and only then picks.
    #[cold]
    #[inline(never)]
    fn far(e: i32) -> f64 {
        2f64.powi(e)
    }
    if (-1022..=1023).contains(&e) {
        f64::from_bits(((e + 1023) as u64) << 52)
    } else {
        far(e)
    }
}

/// Reading position in the file's bytes, with the file name for errors.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn corrupt(&self, offset: usize, expected: impl Into<String>) -> LandmarkError {
        LandmarkError::Corrupt {
            path: self.path.to_path_buf(),
            offset,
            expected: expected.into(),
        }
    }

    /// Control byte and magnitude of an integer of `max_bytes` bytes.
    fn int_parts(&mut self, max_bytes: usize, what: &str) -> Result<(bool, u64), LandmarkError> {
        let at = self.pos;
        let Some(&ctrl) = self.bytes.get(at) else {
            return Err(self.corrupt(at, format!("{what} (an integer), got the end of the file")));
        };
        let negative = ctrl & 0x80 != 0;
        let size = (ctrl & 0x0F) as usize;
        if size == 0 || size > max_bytes || ctrl & 0x70 != 0 {
            return Err(self.corrupt(
                at,
                format!(
                    "{what}: an integer control byte (1..={max_bytes} bytes), got 0x{ctrl:02x}"
                ),
            ));
        }
        let Some(body) = self.bytes.get(at + 1..at + 1 + size) else {
            return Err(self.corrupt(
                at,
                format!("{what}: {size} integer bytes, got the end of the file"),
            ));
        };
        let mag = body.iter().rev().fold(0u64, |v, &b| (v << 8) | b as u64);
        self.pos = at + 1 + size;
        Ok((negative, mag))
    }

    /// An unsigned integer of up to 8 bytes (dlib's `unsigned long` on 64-bit Linux).
    fn unsigned(&mut self, what: &str) -> Result<u64, LandmarkError> {
        let at = self.pos;
        let (negative, mag) = self.int_parts(8, what)?;
        if negative {
            return Err(self.corrupt(at, format!("{what}: an unsigned integer, got a sign bit")));
        }
        Ok(mag)
    }

    /// A signed integer of up to `max_bytes` bytes.
    fn signed(&mut self, max_bytes: usize, what: &str) -> Result<i64, LandmarkError> {
        let at = self.pos;
        let (negative, mag) = self.int_parts(max_bytes, what)?;
        let limit = 1u64 << (8 * max_bytes - 1);
        if mag > limit || (!negative && mag == limit) {
            return Err(self.corrupt(at, format!("{what}: a {max_bytes}-byte signed integer")));
        }
        // mag <= 2^63 here, so the negation cannot overflow.
        Ok(if negative {
            (mag as i64).wrapping_neg()
        } else {
            mag as i64
        })
    }

    /// A finite float (mantissa, exponent).
    fn float(&mut self, what: &str) -> Result<f32, LandmarkError> {
        let at = self.pos;
        if self.bytes.get(at).is_some_and(|b| b & 0x70 != 0) {
            return Err(self.corrupt(
                at,
                format!("{what}: a binary float (dlib's ASCII float format is not read)"),
            ));
        }
        let mantissa = self.signed(8, what)?;
        let exponent = self.signed(2, what)?;
        // Finite floats have exponents far from dlib's codes for inf/nan (32000..).
        let v = (mantissa as f64) * pow2(exponent as i32);
        let v = v as f32;
        if exponent >= 32000 || !v.is_finite() {
            return Err(self.corrupt(at, format!("{what}: a finite float")));
        }
        Ok(v)
    }

    /// A vector length, at least `min_elem_bytes` bytes per element left in the file.
    fn len(&mut self, min_elem_bytes: usize, what: &str) -> Result<usize, LandmarkError> {
        let at = self.pos;
        let n = self.unsigned(what)?;
        let left = (self.bytes.len() - self.pos) as u64;
        if n.saturating_mul(min_elem_bytes as u64) > left {
            return Err(self.corrupt(
                at,
                format!(
                    "{what}: a count the rest of the file can hold ({left} bytes to the end \
                     of the file), got {n}"
                ),
            ));
        }
        Ok(n as usize)
    }

    /// A column vector of floats (`matrix<float,0,1>`) of `want` elements, if given.
    fn column(&mut self, want: Option<usize>, what: &str) -> Result<Vec<f32>, LandmarkError> {
        let at = self.pos;
        let nr = self.signed(8, what)?.unsigned_abs();
        let nc = self.signed(8, what)?.unsigned_abs();
        let left = (self.bytes.len() - self.pos) as u64;
        // Each float takes at least 4 bytes (two integers of at least 2 bytes each).
        if nc != 1 || want.is_some_and(|w| w as u64 != nr) {
            let rows = want.map_or("n".to_string(), |w| w.to_string());
            return Err(self.corrupt(
                at,
                format!("{what}: a {rows}x1 float matrix, got {nr}x{nc}"),
            ));
        }
        if nr.saturating_mul(4) > left {
            return Err(self.corrupt(
                at,
                format!("{what}: {nr} floats, more than the {left} bytes to the end of the file"),
            ));
        }
        let mut out = Vec::with_capacity(nr as usize);
        for _ in 0..nr {
            // The fast decoder; on anything unexpected the checked one reads the same bytes
            // again and says what is wrong.
            let v = match float_fast(self.bytes, &mut self.pos) {
                Some(v) => v,
                None => self.float(what)?,
            };
            out.push(v);
        }
        Ok(out)
    }
}

/// The sign and magnitude of one integer at `*pos` of at most `max_bytes` bytes, moving
/// `*pos` past it; `None` (and `*pos` unchanged) where [`Reader::int_parts`] would err.
#[inline(always)]
fn int_fast(bytes: &[u8], pos: &mut usize, max_bytes: usize) -> Option<(bool, u64)> {
    let at = *pos;
    let ctrl = *bytes.get(at)?;
    let size = (ctrl & 0x0F) as usize;
    if size == 0 || size > max_bytes || ctrl & 0x70 != 0 {
        return None;
    }
    let body = bytes.get(at + 1..at + 1 + size)?;
    let mag = body.iter().rev().fold(0u64, |v, &b| (v << 8) | b as u64);
    *pos = at + 1 + size;
    Some((ctrl & 0x80 != 0, mag))
}

/// A signed integer of at most `max_bytes` bytes ([`Reader::signed`]'s rules), or `None`.
#[inline(always)]
fn signed_fast(bytes: &[u8], pos: &mut usize, max_bytes: usize) -> Option<i64> {
    let (negative, mag) = int_fast(bytes, pos, max_bytes)?;
    let limit = 1u64 << (8 * max_bytes - 1);
    if mag > limit || (!negative && mag == limit) {
        return None;
    }
    Some(if negative {
        (mag as i64).wrapping_neg()
    } else {
        mag as i64
    })
}

/// One float as [`Reader::float`] reads it, without building an error: `None` (with
/// `*pos` unchanged) on anything [`Reader::float`] refuses. 16 million floats make
/// dlib's model; this is most of its load time.
#[inline(always)]
fn float_fast(bytes: &[u8], pos: &mut usize) -> Option<f32> {
    let at = *pos;
    if bytes.get(at).is_some_and(|b| b & 0x70 != 0) {
        return None;
    }
    let parsed = signed_fast(bytes, pos, 8).and_then(|m| Some((m, signed_fast(bytes, pos, 2)?)));
    let v = parsed.and_then(|(mantissa, exponent)| {
        let v = ((mantissa as f64) * pow2(exponent as i32)) as f32;
        (exponent < 32000 && v.is_finite()).then_some(v)
    });
    if v.is_none() {
        *pos = at;
    }
    v
}

/// Parses the bytes of a shape predictor file (`path` names it in errors).
pub(super) fn parse(bytes: &[u8], path: &Path) -> Result<ShapePredictor, LandmarkError> {
    let mut r = Reader {
        bytes,
        pos: 0,
        path,
    };
    let at = r.pos;
    let version = r.signed(4, "the format version")?;
    if version != 1 {
        return Err(r.corrupt(
            at,
            format!("format version 1 of dlib's shape_predictor, got {version}"),
        ));
    }
    let at = r.pos;
    let mean = r.column(None, "the mean shape")?;
    if mean.is_empty() || mean.len() % 2 != 0 {
        return Err(r.corrupt(
            at,
            format!(
                "the mean shape: an even, non-zero number of coordinates, got {}",
                mean.len()
            ),
        ));
    }
    let n_coords = mean.len();

    let n_levels = r.len(1, "the number of cascade levels")?;
    let mut levels = Vec::with_capacity(n_levels);
    // Every tree's leaf vectors, back to back (16.3 million values for dlib's model).
    let mut leaves: Vec<f32> = Vec::new();
    // (offset, index) of the largest feature index of each level, checked against its
    // pixel count once the pixels are read.
    let mut max_feature = Vec::with_capacity(n_levels);
    for _ in 0..n_levels {
        let n_trees = r.len(2, "the number of trees of a cascade level")?;
        let mut trees = Vec::with_capacity(n_trees);
        let mut level_max = (0usize, 0u64);
        for _ in 0..n_trees {
            let at = r.pos;
            let n_splits = r.len(6, "the number of splits of a tree")?;
            let mut splits = Vec::with_capacity(n_splits);
            for _ in 0..n_splits {
                let at = r.pos;
                let a = r.unsigned("a split's first pixel index")?;
                let b = r.unsigned("a split's second pixel index")?;
                let thresh = r.float("a split's threshold")?;
                if a.max(b) >= level_max.1 {
                    level_max = (at, a.max(b));
                }
                splits.push(Split {
                    a: a.min(u32::MAX as u64) as u32,
                    b: b.min(u32::MAX as u64) as u32,
                    thresh,
                });
            }
            let at_leaves = r.pos;
            let n_leaves = r.len(3, "the number of leaves of a tree")?;
            if n_leaves != n_splits + 1 || !n_leaves.is_power_of_two() {
                return Err(r.corrupt(
                    at_leaves,
                    format!(
                        "a full binary tree: {} leaves for its {n_splits} splits, got {n_leaves} (tree at byte {at})",
                        n_splits + 1
                    ),
                ));
            }
            let at_store = leaves.len();
            for _ in 0..n_leaves {
                leaves.extend(r.column(Some(n_coords), "a leaf vector")?);
            }
            trees.push(Tree {
                splits,
                leaves: at_store,
            });
        }
        levels.push(trees);
        max_feature.push(level_max);
    }

    let at = r.pos;
    let n = r.len(1, "the anchor indices' level count")?;
    if n != n_levels {
        return Err(r.corrupt(
            at,
            format!("anchor indices for the {n_levels} cascade levels, got {n}"),
        ));
    }
    let mut anchors = Vec::with_capacity(n_levels);
    for _ in 0..n_levels {
        let m = r.len(2, "the number of feature pixels of a level")?;
        let mut idx = Vec::with_capacity(m);
        for _ in 0..m {
            let at = r.pos;
            let a = r.unsigned("an anchor landmark index")?;
            if a as usize >= n_coords / 2 {
                return Err(r.corrupt(
                    at,
                    format!("an anchor landmark index < {}, got {a}", n_coords / 2),
                ));
            }
            idx.push(a as u32);
        }
        anchors.push(idx);
    }

    let at = r.pos;
    let n = r.len(1, "the pixel deltas' level count")?;
    if n != n_levels {
        return Err(r.corrupt(
            at,
            format!("pixel deltas for the {n_levels} cascade levels, got {n}"),
        ));
    }
    let mut cascades = Vec::with_capacity(n_levels);
    for ((trees, anchor), (max_at, max_idx)) in levels.into_iter().zip(anchors).zip(max_feature) {
        let at = r.pos;
        let m = r.len(4, "the number of pixel deltas of a level")?;
        if m != anchor.len() {
            return Err(r.corrupt(
                at,
                format!("{} pixel deltas (one per anchor), got {m}", anchor.len()),
            ));
        }
        if !trees.is_empty() && max_idx >= m as u64 {
            return Err(r.corrupt(
                max_at,
                format!("a split's pixel index < {m} (the level's feature pixels), got {max_idx}"),
            ));
        }
        let mut deltas = Vec::with_capacity(m);
        for _ in 0..m {
            let dx = r.float("a pixel delta")?;
            let dy = r.float("a pixel delta")?;
            deltas.push([dx, dy]);
        }
        cascades.push(Cascade {
            anchors: anchor,
            deltas,
            trees,
        });
    }
    if r.pos != bytes.len() {
        return Err(r.corrupt(
            r.pos,
            format!(
                "the end of the file, got {} more bytes",
                bytes.len() - r.pos
            ),
        ));
    }
    Ok(ShapePredictor {
        mean,
        cascades,
        leaves: LeafStore::Owned(leaves),
        yielding: false,
    })
}

/// A writer of the same format, for tests: tiny models with known answers.
#[cfg(test)]
pub(super) mod write {
    /// dlib's integer encoding of `v`.
    pub fn int(out: &mut Vec<u8>, v: i64) {
        let mut mag = v.unsigned_abs();
        let mut body = Vec::new();
        loop {
            body.push((mag & 0xFF) as u8);
            mag >>= 8;
            if mag == 0 {
                break;
            }
        }
        out.push(body.len() as u8 | if v < 0 { 0x80 } else { 0 });
        out.extend(body);
    }

    /// dlib's float encoding of `v` (mantissa, exponent).
    pub fn float(out: &mut Vec<u8>, v: f32) {
        if v == 0.0 {
            int(out, 0);
            int(out, 0);
            return;
        }
        // v = m · 2^e with a 24-bit integer mantissa.
        let e = v.abs().log2().floor() as i32 - 23;
        let m = (v as f64 / 2f64.powi(e)).round() as i64;
        int(out, m);
        int(out, e as i64);
    }

    /// A column of floats.
    pub fn column(out: &mut Vec<u8>, v: &[f32]) {
        int(out, -(v.len() as i64));
        int(out, -1);
        for &x in v {
            float(out, x);
        }
    }

    /// A tree: its splits `(a, b, thresh)` and its leaf vectors.
    pub type TreeSpec = (Vec<(u64, u64, f32)>, Vec<Vec<f32>>);

    /// A model of `mean` (unit box) with one cascade level of the given trees
    /// (`(splits (a, b, thresh), leaves)`) and feature pixels (`anchor`, `delta`).
    pub fn model(mean: &[f32], trees: &[TreeSpec], pixels: &[(u64, [f32; 2])]) -> Vec<u8> {
        let mut out = Vec::new();
        int(&mut out, 1);
        column(&mut out, mean);
        int(&mut out, 1); // levels
        int(&mut out, trees.len() as i64);
        for (splits, leaves) in trees {
            int(&mut out, splits.len() as i64);
            for &(a, b, t) in splits {
                int(&mut out, a as i64);
                int(&mut out, b as i64);
                float(&mut out, t);
            }
            int(&mut out, leaves.len() as i64);
            for l in leaves {
                column(&mut out, l);
            }
        }
        int(&mut out, 1);
        int(&mut out, pixels.len() as i64);
        for (a, _) in pixels {
            int(&mut out, *a as i64);
        }
        int(&mut out, 1);
        int(&mut out, pixels.len() as i64);
        for (_, d) in pixels {
            float(&mut out, d[0]);
            float(&mut out, d[1]);
        }
        out
    }

    /// Two landmarks at (0.25, 0.5) and (0.75, 0.5); one tree of depth 1 on pixels 0 and 1
    /// (at the landmarks themselves): left (pixel 0 brighter by more than 10) moves both
    /// points up by 0.1, right moves them down by 0.2.
    pub fn tiny() -> Vec<u8> {
        model(
            &[0.25, 0.5, 0.75, 0.5],
            &[(
                vec![(0, 1, 10.0)],
                vec![vec![0.0, -0.1, 0.0, -0.1], vec![0.0, 0.2, 0.0, 0.2]],
            )],
            &[(0, [0.0, 0.0]), (1, [0.0, 0.0])],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::write;
    use super::*;
    use crate::frame::{Frame, PixelFormat};
    use crate::landmarks::LandmarkBox;

    use write::tiny;

    fn parse_err(bytes: &[u8]) -> String {
        match parse(bytes, Path::new("m.dat")) {
            Err(e @ LandmarkError::Corrupt { .. }) => e.to_string(),
            Err(e) => panic!("not a Corrupt error: {e}"),
            Ok(_) => panic!("parsed"),
        }
    }

    #[test]
    fn pow2_is_powi_bit_for_bit() {
        for e in -1100..=1100 {
            assert_eq!(pow2(e).to_bits(), 2f64.powi(e).to_bits(), "2^{e}");
        }
    }

    #[test]
    fn floats_and_integers_decode_as_dlib_writes_them() {
        for v in [1.0f32, -0.5, 0.1, 3.25e-7, -1234.5678, 0.0] {
            let mut b = Vec::new();
            write::float(&mut b, v);
            let mut r = Reader {
                bytes: &b,
                pos: 0,
                path: Path::new("x"),
            };
            assert_eq!(r.float("x").unwrap(), v);
            assert_eq!(r.pos, b.len());
        }
        // dlib's bytes for -136 and the float at the start of the 68-point model's mean
        // shape (mantissa 0xf1384d, exponent -29 = 0.0295...).
        let b = [0x81, 0x88, 0x03, 0x4d, 0x38, 0xf1, 0x81, 0x1d];
        let mut r = Reader {
            bytes: &b,
            pos: 0,
            path: Path::new("x"),
        };
        assert_eq!(r.signed(8, "x").unwrap(), -136);
        assert_eq!(r.float("x").unwrap(), 0xf1384d as f32 / (1u64 << 29) as f32);
    }

    #[test]
    fn a_tiny_model_predicts_its_known_answer() {
        let sp = parse(&tiny(), Path::new("m.dat")).unwrap();
        assert_eq!(sp.num_parts(), 2);
        // 21x11 grey image; box (0,0)-(20,10): the landmarks sit on pixels (5,5), (15,5).
        let mut f = Frame::filled(21, 11, PixelFormat::Gray8, 100);
        let bx = LandmarkBox {
            left: 0.0,
            top: 0.0,
            right: 20.0,
            bottom: 10.0,
        };
        let near = |p: &[[f64; 2]], want: [[f64; 2]; 2]| {
            p.iter()
                .zip(want)
                .all(|(a, b)| (a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5)
        };
        let down = sp.predict(&f.view().unwrap(), &bx).unwrap();
        assert!(near(&down, [[5.0, 7.0], [15.0, 7.0]]), "{down:?}");
        f.data[5 * 21 + 5] = 111; // pixel 0 − pixel 1 = 11 > 10: left leaf
        let up = sp.predict(&f.view().unwrap(), &bx).unwrap();
        assert!(near(&up, [[5.0, 4.0], [15.0, 4.0]]), "{up:?}");
        // Colour: dlib's grey is (b + g + r) / 3 in integers: (111+111+112)/3 = 111.
        let mut c = Frame::filled(21, 11, PixelFormat::Bgr8, 100);
        c.data[(5 * 21 + 5) * 3..(5 * 21 + 5) * 3 + 3].copy_from_slice(&[111, 111, 112]);
        let up_c = sp.predict(&c.view().unwrap(), &bx).unwrap();
        assert_eq!(up_c, up);
        // Pixels outside the image read 0: the box shifted left off the image puts
        // pixel 0 outside (0 − 100 ≤ 10: right leaf).
        let off = LandmarkBox {
            left: -10.0,
            right: 10.0,
            ..bx
        };
        let p = sp.predict(&f.view().unwrap(), &off).unwrap();
        assert!(near(&p, [[-5.0, 7.0], [5.0, 7.0]]), "{p:?}");
        let bad = LandmarkBox { right: -1.0, ..bx };
        assert!(matches!(
            sp.predict(&f.view().unwrap(), &bad),
            Err(LandmarkError::BadBox(_))
        ));
    }

    #[test]
    fn every_truncation_is_a_corrupt_error_with_its_offset() {
        let full = tiny();
        for n in 0..full.len() {
            let e = parse_err(&full[..n]);
            assert!(
                e.contains("m.dat: byte ") && e.contains("end of the file"),
                "{n}: {e}"
            );
        }
        let mut long = full.clone();
        long.push(7);
        let e = parse_err(&long);
        assert!(
            e.contains(&format!(
                "byte {}: expected the end of the file",
                full.len()
            )),
            "{e}"
        );
    }

    #[test]
    fn damaged_values_name_what_was_expected() {
        let mut v = tiny();
        v[1] = 2; // version 2
        assert!(parse_err(&v).contains("byte 0: expected format version 1"));
        let mut v = tiny();
        v[0] = 0x75; // not an integer control byte
        assert!(
            parse_err(&v).contains("byte 0: expected the format version: an integer control byte")
        );
        // A tree with 3 leaves for 1 split.
        let three = write::model(
            &[0.25, 0.5, 0.75, 0.5],
            &[(vec![(0, 1, 1.0)], vec![vec![0.0; 4]; 3])],
            &[(0, [0.0, 0.0]), (1, [0.0, 0.0])],
        );
        assert!(parse_err(&three).contains("a full binary tree: 2 leaves for its 1 splits, got 3"));
        // A split reading pixel 5 of a level with 2 pixels.
        let idx = write::model(
            &[0.25, 0.5, 0.75, 0.5],
            &[(vec![(0, 5, 1.0)], vec![vec![0.0; 4]; 2])],
            &[(0, [0.0, 0.0]), (1, [0.0, 0.0])],
        );
        assert!(parse_err(&idx).contains("a split's pixel index < 2"));
        // An anchor landmark 2 of a 2-point shape.
        let anchor = write::model(
            &[0.25, 0.5, 0.75, 0.5],
            &[(vec![(0, 1, 1.0)], vec![vec![0.0; 4]; 2])],
            &[(0, [0.0, 0.0]), (2, [0.0, 0.0])],
        );
        assert!(parse_err(&anchor).contains("an anchor landmark index < 2, got 2"));
        // A leaf of the wrong length.
        let leaf = write::model(
            &[0.25, 0.5, 0.75, 0.5],
            &[(vec![(0, 1, 1.0)], vec![vec![0.0; 4], vec![0.0; 6]])],
            &[(0, [0.0, 0.0]), (1, [0.0, 0.0])],
        );
        assert!(parse_err(&leaf).contains("a leaf vector: a 4x1 float matrix, got 6x1"));
        // A count larger than the file.
        let mut v = write::model(&[0.25, 0.5, 0.75, 0.5], &[], &[]);
        v.truncate(v.len() - 6);
        v.extend([0x04, 0xff, 0xff, 0xff, 0x7f]);
        assert!(parse_err(&v).contains("a count the rest of the file can hold"));
    }
}
