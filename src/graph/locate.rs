//! Finding stages, parameters and links in the graph text, to give semantic errors a
//! `file:line:col`. Best effort: the search runs on a copy of the text with comments
//! blanked out, and falls back to the enclosing item, then to line 1.

use crate::graph::error::Location;

/// Positions of the items of one graph text.
pub(crate) struct Locator<'a> {
    text: &'a str,
    file: &'a str,
    /// The text with comments replaced by spaces (same byte offsets).
    masked: String,
    /// Byte offset of each stage's `name` field, in file order.
    stage_starts: Vec<Option<usize>>,
    /// Byte offsets of each link's two endpoint literals.
    link_ends: Vec<(Option<usize>, Option<usize>)>,
    links_field: Option<usize>,
}

impl<'a> Locator<'a> {
    /// Indexes `text`, whose stages are named `stage_names` and whose links are
    /// `links`, both in file order.
    pub(crate) fn new(
        text: &'a str,
        file: &'a str,
        stage_names: &[&str],
        links: &[(&str, &str)],
    ) -> Self {
        let masked = mask_comments(text);
        let mut stage_starts = Vec::with_capacity(stage_names.len());
        let mut cursor = 0;
        for name in stage_names {
            let found = find_field(&masked, cursor, masked.len(), "name", Some(name));
            if let Some(at) = found {
                cursor = at + 1;
            }
            stage_starts.push(found);
        }
        let links_field = find_field(&masked, 0, masked.len(), "links", None);
        let mut link_ends = Vec::with_capacity(links.len());
        let mut cursor = links_field.unwrap_or(0);
        for (from, to) in links {
            let f = find_literal(&masked, cursor, from);
            if let Some(at) = f {
                cursor = at + 1;
            }
            let t = find_literal(&masked, cursor, to);
            if let Some(at) = t {
                cursor = at + 1;
            }
            link_ends.push((f, t));
        }
        Locator {
            text,
            file,
            masked,
            stage_starts,
            link_ends,
            links_field,
        }
    }

    /// The location of byte offset `at` (line 1 when unknown).
    pub(crate) fn at(&self, at: Option<usize>) -> Location {
        let at = at.unwrap_or(0).min(self.text.len());
        let mut line = 1;
        let mut line_start = 0;
        for (i, b) in self.text.bytes().enumerate().take(at) {
            if b == b'\n' {
                line += 1;
                line_start = i + 1;
            }
        }
        let col = self
            .text
            .get(line_start..at)
            .map_or(0, |s| s.chars().count())
            + 1;
        Location {
            file: self.file.to_string(),
            line,
            col,
        }
    }

    /// Where stage `index` is named.
    pub(crate) fn stage(&self, index: usize) -> Option<usize> {
        self.stage_starts.get(index).copied().flatten()
    }

    /// The region of the text that holds stage `index`: after the previous stage's name,
    /// up to the next stage's name.
    fn stage_region(&self, index: usize) -> (usize, usize) {
        let start = (0..index)
            .rev()
            .find_map(|i| self.stage(i))
            .map_or(0, |s| s + 1);
        let end = (index + 1..self.stage_starts.len())
            .find_map(|i| self.stage(i))
            .or(self.links_field)
            .unwrap_or(self.masked.len());
        (start, end.max(start))
    }

    /// Where field `key` of stage `index` is (e.g. `kind`, `exec`), else the stage.
    pub(crate) fn stage_field(&self, index: usize, key: &str) -> Option<usize> {
        let (start, end) = self.stage_region(index);
        let own = self.stage(index).unwrap_or(start);
        find_field(&self.masked, own, end, key, None)
            .or_else(|| find_field(&self.masked, start, end, key, None))
            .or(self.stage(index))
    }

    /// Where parameter `param` of stage `index` is, else its `params` field, else the
    /// stage.
    pub(crate) fn param(&self, index: usize, param: &str) -> Option<usize> {
        let (start, end) = self.stage_region(index);
        let params = find_field(&self.masked, start, end, "params", None);
        let from = params.unwrap_or(start);
        find_field(&self.masked, from, end, &format!("\"{param}\""), None)
            .or(params)
            .or(self.stage(index))
    }

    /// Where the source (`to == false`) or target endpoint of link `index` is.
    pub(crate) fn link(&self, index: usize, to: bool) -> Option<usize> {
        let (f, t) = self.link_ends.get(index).copied().unwrap_or((None, None));
        let primary = if to { t.or(f) } else { f.or(t) };
        primary.or(self.links_field)
    }

    /// Where field `key` of top-level struct field `section` (e.g. `limits`) is.
    pub(crate) fn section_field(&self, section: &str, key: &str) -> Option<usize> {
        let s = find_field(&self.masked, 0, self.masked.len(), section, None);
        s.and_then(|s| find_field(&self.masked, s, self.masked.len(), key, None))
            .or(s)
    }
}

fn is_ident(b: u8) -> bool {
    b.is_ascii_alphanumeric() || b == b'_'
}

fn skip_ws(bytes: &[u8], mut i: usize) -> usize {
    while i < bytes.len() && bytes[i].is_ascii_whitespace() {
        i += 1;
    }
    i
}

/// The offset of `key` followed by `:` (and then, if given, the string literal
/// `"value"`) within `text[from..to]`.
fn find_field(text: &str, from: usize, to: usize, key: &str, value: Option<&str>) -> Option<usize> {
    let bytes = text.as_bytes();
    let to = to.min(text.len());
    let mut from = from.min(to);
    while let Some(rel) = text.get(from..to)?.find(key) {
        let at = from + rel;
        from = at + 1;
        let quoted = key.starts_with('"');
        if !quoted && at > 0 && is_ident(bytes[at - 1]) {
            continue;
        }
        let after = at + key.len();
        if !quoted && after < bytes.len() && is_ident(bytes[after]) {
            continue;
        }
        let colon = skip_ws(bytes, after);
        if colon >= bytes.len() || bytes[colon] != b':' {
            continue;
        }
        match value {
            None => return Some(at),
            Some(v) => {
                let lit = skip_ws(bytes, colon + 1);
                let want = format!("\"{v}\"");
                if text.get(lit..lit + want.len()) == Some(want.as_str()) {
                    return Some(at);
                }
            }
        }
    }
    None
}

/// The offset of the string literal `"value"` at or after `from`.
fn find_literal(text: &str, from: usize, value: &str) -> Option<usize> {
    let want = format!("\"{value}\"");
    text.get(from.min(text.len())..)?
        .find(&want)
        .map(|rel| from + rel)
}

/// `text` with `//` and (nested) `/* */` comments replaced by spaces, byte for byte
/// (newlines kept), so offsets stay valid and the result stays UTF-8.
fn mask_comments(text: &str) -> String {
    let bytes = text.as_bytes();
    let mut out = bytes.to_vec();
    let mut i = 0;
    let blank = |out: &mut Vec<u8>, i: usize| {
        if out[i] != b'\n' {
            out[i] = b' ';
        }
    };
    while i < bytes.len() {
        match bytes[i] {
            b'"' => {
                i += 1;
                while i < bytes.len() && bytes[i] != b'"' {
                    if bytes[i] == b'\\' {
                        i += 1;
                    }
                    i += 1;
                }
                i += 1;
            }
            b'/' if bytes.get(i + 1) == Some(&b'/') => {
                while i < bytes.len() && bytes[i] != b'\n' {
                    blank(&mut out, i);
                    i += 1;
                }
            }
            b'/' if bytes.get(i + 1) == Some(&b'*') => {
                let mut depth = 0usize;
                while i < bytes.len() {
                    if bytes[i] == b'/' && bytes.get(i + 1) == Some(&b'*') {
                        depth += 1;
                        blank(&mut out, i);
                        blank(&mut out, i + 1);
                        i += 2;
                    } else if bytes[i] == b'*' && bytes.get(i + 1) == Some(&b'/') {
                        depth -= 1;
                        blank(&mut out, i);
                        blank(&mut out, i + 1);
                        i += 2;
                        if depth == 0 {
                            break;
                        }
                    } else {
                        blank(&mut out, i);
                        i += 1;
                    }
                }
            }
            _ => i += 1,
        }
    }
    // Every multi-byte character is either kept whole or blanked whole.
    String::from_utf8(out).unwrap_or_else(|_| text.to_string())
}
