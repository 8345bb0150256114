//! Where a shape predictor's leaf vectors live: 16.3 million floats (65 MB for dlib's
//! 68-point model), either decoded into memory (from the `.dat`) or read in place from
//! the cache's copy, mapped into memory ([`super::cache`]).
//!
//! Reading the copy in place means a load neither copies the 65 MB from the file into a
//! buffer nor converts them into a second one: a prediction touches one leaf per tree,
//! and the operating system brings those pages in from its page cache when they are first
//! read. Measured on this 2-core machine (docs/landmarks.md): a cached load took
//! 0.20–0.28 s with the two copies, most of it first touches of fresh memory.

use std::path::Path;
use std::sync::Arc;

/// A read-only memory map of a whole file.
pub(super) struct Mapping {
    ptr: *mut libc::c_void,
    len: usize,
}

// SAFETY: the mapping is read-only and never changes after `open`; shared references to
// its bytes are as safe across threads as those to an immutable `Vec<u8>`.
unsafe impl Send for Mapping {}
// SAFETY: as above.
unsafe impl Sync for Mapping {}

impl Mapping {
    /// Maps the file at `path` (private, read-only). Our own writers never change a copy
    /// in place (they write a temporary file and rename it over the old one, whose pages
    /// stay mapped), so the bytes cannot change under a predictor that reads them.
    pub(super) fn open(path: &Path) -> std::io::Result<Self> {
        use std::os::fd::AsRawFd;
        let file = std::fs::File::open(path)?;
        let len = usize::try_from(file.metadata()?.len())
            .map_err(|_| std::io::Error::other("the file does not fit in memory"))?;
        if len == 0 {
            return Err(std::io::Error::other("the file is empty"));
        }
        // SAFETY: a fresh private read-only mapping of `len` bytes of an open file; the
        // result is checked before use, and the file may be closed once it is mapped.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ,
                libc::MAP_PRIVATE,
                file.as_raw_fd(),
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        Ok(Self { ptr, len })
    }

    /// The file's bytes.
    pub(super) fn bytes(&self) -> &[u8] {
        // SAFETY: `ptr` maps `len` readable bytes for as long as `self` lives.
        unsafe { std::slice::from_raw_parts(self.ptr.cast::<u8>(), self.len) }
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly what `open` mapped; no reference to it outlives `self`.
        unsafe { libc::munmap(self.ptr, self.len) };
    }
}

/// A copy of floats in anonymous memory on 2 MB pages (transparent huge pages, asked for
/// with `madvise`): a prediction reads one leaf in each of 7500 places of the 65 MB, and
/// on 4 KB pages nearly every one of them misses the TLB as well as the cache.
pub(super) struct HugePages {
    /// The mapping (`len` bytes).
    ptr: *mut libc::c_void,
    len: usize,
    /// The floats' start in it (2 MB-aligned) and their number.
    values: *const f32,
    count: usize,
}

// SAFETY: written once in `copy_of`, read-only afterwards, as `Mapping`.
unsafe impl Send for HugePages {}
// SAFETY: as above.
unsafe impl Sync for HugePages {}

/// The size of a huge page on x86-64 and aarch64 with 4 KB base pages.
const HUGE_PAGE: usize = 2 << 20;

impl HugePages {
    /// A copy of `values` on huge pages; an error when the memory cannot be mapped or the
    /// kernel takes no huge-page advice (then the caller keeps what it has).
    fn copy_of(values: &[f32]) -> std::io::Result<Self> {
        let setting = std::fs::read_to_string("/sys/kernel/mm/transparent_hugepage/enabled");
        if setting.as_deref().map_or(true, |s| s.contains("[never]")) {
            return Err(std::io::Error::new(
                std::io::ErrorKind::Unsupported,
                "transparent huge pages are off (/sys/kernel/mm/transparent_hugepage/enabled)",
            ));
        }
        let bytes = std::mem::size_of_val(values).max(1);
        let room = bytes.next_multiple_of(HUGE_PAGE);
        let len = room + HUGE_PAGE;
        // SAFETY: a fresh private anonymous mapping; the result is checked before use.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        let mut pages = Self {
            ptr,
            len,
            values: std::ptr::null(),
            count: values.len(),
        };
        let start = (ptr as usize).next_multiple_of(HUGE_PAGE) as *mut f32;
        // SAFETY: `start .. start + room` lies inside the mapping (`HUGE_PAGE` of slack
        // covers the alignment); advice changes no byte.
        if unsafe { libc::madvise(start.cast(), room, libc::MADV_HUGEPAGE) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        // SAFETY: the destination is writable, aligned for f32, `values.len()` floats
        // long inside the mapping, and does not overlap the source (a fresh mapping).
        unsafe { std::ptr::copy_nonoverlapping(values.as_ptr(), start, values.len()) };
        // SAFETY: read-only from now on.
        if unsafe { libc::mprotect(ptr, len, libc::PROT_READ) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        pages.values = start;
        Ok(pages)
    }

    fn as_slice(&self) -> &[f32] {
        // SAFETY: `copy_of` wrote `count` floats at `values`, mapped for as long as
        // `self` lives and never written again.
        unsafe { std::slice::from_raw_parts(self.values, self.count) }
    }
}

impl Drop for HugePages {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly what `copy_of` mapped; no reference outlives `self`.
        unsafe { libc::munmap(self.ptr, self.len) };
    }
}

/// The leaf values of every tree of a predictor, back to back in tree order; each tree
/// knows where its own start ([`super::Tree`]).
#[derive(Clone)]
pub(super) enum LeafStore {
    /// Decoded into memory.
    Owned(Vec<f32>),
    /// Copied onto huge pages ([`LeafStore::on_huge_pages`]).
    Huge(Arc<HugePages>),
    /// `len` little-endian floats at byte `start` of a mapped copy.
    Mapped {
        /// The copy.
        map: Arc<Mapping>,
        /// Byte offset of the first value (a multiple of 4).
        start: usize,
        /// Number of values.
        len: usize,
    },
}

impl LeafStore {
    /// The `len` floats at byte `start` of `map`, in place where this machine can read
    /// them so (little-endian, aligned), else decoded into memory. `None` when they lie
    /// outside the map.
    pub(super) fn in_map(map: Arc<Mapping>, start: usize, len: usize) -> Option<Self> {
        let end = len.checked_mul(4)?.checked_add(start)?;
        let bytes = map.bytes().get(start..end)?;
        let aligned = (bytes.as_ptr() as usize).is_multiple_of(std::mem::align_of::<f32>());
        if cfg!(target_endian = "little") && aligned {
            Some(Self::Mapped { map, start, len })
        } else {
            Some(Self::Owned(decode_f32s(bytes)))
        }
    }

    /// The same values copied onto huge pages, for a process that predicts often.
    pub(super) fn on_huge_pages(&self) -> std::io::Result<Self> {
        HugePages::copy_of(self.as_slice()).map(|h| Self::Huge(Arc::new(h)))
    }

    /// The values.
    pub(super) fn as_slice(&self) -> &[f32] {
        match self {
            Self::Owned(v) => v,
            Self::Huge(h) => h.as_slice(),
            Self::Mapped { map, start, len } => {
                let bytes = &map.bytes()[*start..*start + 4 * *len];
                // SAFETY: `in_map` checked that these bytes lie in the map, start at an
                // address aligned for f32 and are little-endian floats on a little-endian
                // machine; every bit pattern is a valid f32, and the map is immutable.
                unsafe { std::slice::from_raw_parts(bytes.as_ptr().cast::<f32>(), *len) }
            }
        }
    }
}

impl std::fmt::Debug for LeafStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.as_slice().fmt(f)
    }
}

/// Little-endian floats, decoded.
pub(super) fn decode_f32s(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_copy_on_huge_pages_holds_the_same_values_aligned_to_a_huge_page() {
        // Three huge pages and a bit: the copy's end is not on a page boundary.
        let values: Vec<f32> = (0..1_600_000).map(|i| i as f32 * 0.5 - 7.0).collect();
        match LeafStore::Owned(values.clone()).on_huge_pages() {
            Ok(store) => {
                let LeafStore::Huge(h) = &store else {
                    panic!("not on huge pages")
                };
                assert_eq!((h.values as usize) % HUGE_PAGE, 0);
                assert_eq!(store.as_slice(), values.as_slice());
                // The clone shares the pages.
                assert_eq!(store.clone().as_slice().as_ptr(), h.values);
            }
            Err(e) => eprintln!("no huge pages here ({e}): nothing to compare"),
        }
    }

    #[test]
    fn a_mapped_store_reads_the_file_s_floats_in_place() {
        let dir = std::env::temp_dir().join(format!("ft-leaves-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("f.bin");
        let values = [1.5f32, -2.25, f32::MAX, 0.0, 3.0e-7];
        let mut bytes = vec![0u8; 8];
        for v in values {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(&path, &bytes).unwrap();
        let map = Arc::new(Mapping::open(&path).unwrap());
        assert_eq!(map.bytes(), &bytes[..]);
        let store = LeafStore::in_map(map.clone(), 8, values.len()).unwrap();
        assert!(matches!(store, LeafStore::Mapped { .. }));
        assert_eq!(store.as_slice(), &values);
        // An unaligned start is decoded into memory instead; a range past the end is refused.
        let odd = LeafStore::in_map(map.clone(), 9, 1).unwrap();
        assert!(matches!(odd, LeafStore::Owned(_)));
        assert!(LeafStore::in_map(map.clone(), 8, values.len() + 1).is_none());
        assert!(LeafStore::in_map(map, usize::MAX - 2, 1).is_none());
        // Empty and missing files are errors, not maps.
        std::fs::write(dir.join("empty"), b"").unwrap();
        assert!(Mapping::open(&dir.join("empty")).is_err());
        assert!(Mapping::open(&dir.join("missing")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
