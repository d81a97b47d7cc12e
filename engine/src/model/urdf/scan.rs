//! A tolerant scan of a URDF's original text, for lines and for what urdf-rs hides: the top element,
//! the `<link>` and `<joint>` children with their lines, and the deepest nesting.

use super::MAX_DEPTH;

/// A `<joint>` seen by the scan.
#[derive(Debug, Clone)]
pub(super) struct ScannedJoint {
    pub(super) name: String,
    pub(super) line: usize,
    pub(super) kind: Option<String>,
    pub(super) has_limit: bool,
}

/// What a pass over the text finds: the top element, the `<link>` and `<joint>` children of the top
/// element with their lines, and the deepest nesting. It never fails: it stops where the XML parser
/// would stop with an error.
///
/// Its tokenizer follows that of RustyXML (which urdf-rs uses) state for state, so that its depth is
/// never less than the depth of the tree RustyXML builds: that tree is later walked recursively
/// (formatting, deserialising, dropping), and the depth check must hold for it. Where the two could
/// differ (namespaces, entities, end-tag names), the scan keeps counting after RustyXML has stopped,
/// which can only over-count.
#[derive(Debug, Clone, Default)]
pub(super) struct Scan {
    pub(super) root: Option<(String, usize)>,
    pub(super) links: Vec<(String, usize)>,
    pub(super) joints: Vec<ScannedJoint>,
    pub(super) max_depth: usize,
    pub(super) deep_line: Option<usize>,
}

/// RustyXML's parser states (see `RustyXML-0.3.0/src/parser.rs`), with what the scan keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum St {
    Outside,
    TagOpened,
    /// Inside `<? ... ?>`; it ends at the first `>` after any `?`.
    Pi {
        question: bool,
    },
    TagName,
    CloseTagName,
    InTag,
    AttrName {
        space: bool,
    },
    ExpectDelimiter,
    AttrValue(u8),
    ExpectClose,
    ExpectSpaceOrClose,
    Exclamation,
    CdataOpening(usize),
    Cdata(usize),
    CommentOpening,
    Comment1(usize),
    Comment2,
    Doctype(usize),
}

pub(super) fn is_ws(c: u8) -> bool {
    matches!(c, b' ' | b'\t' | b'\r' | b'\n')
}

impl Scan {
    /// Line of the `nth` (0-based) `<link>` named `name`, or of the first one.
    pub(super) fn link_line(&self, name: &str, nth: usize) -> Option<usize> {
        let mut it = self
            .links
            .iter()
            .filter(|(n, _)| n == name)
            .map(|&(_, l)| l);
        it.clone().nth(nth).or_else(|| it.next())
    }

    /// Line of the `nth` (0-based) `<joint>` named `name`, or of the first one.
    pub(super) fn joint_line(&self, name: &str, nth: usize) -> Option<usize> {
        let mut it = self
            .joints
            .iter()
            .filter(|j| j.name == name)
            .map(|j| j.line);
        it.clone().nth(nth).or_else(|| it.next())
    }

    /// Whether the first `<joint>` named `name` has a `<limit>` child; `None` if the scan did not
    /// see that joint.
    pub(super) fn joint_has_limit(&self, name: &str) -> Option<bool> {
        self.joints
            .iter()
            .find(|j| j.name == name)
            .map(|j| j.has_limit)
    }

    pub(super) fn new(text: &str) -> Scan {
        let mut scan = Scan::default();
        let mut st = St::Outside;
        let mut line = 1usize;
        let mut tag_line = 1usize;
        let mut depth = 0usize;
        let mut open_joint: Option<usize> = None;
        let mut name: Vec<u8> = Vec::new();
        let mut attr_name: Vec<u8> = Vec::new();
        let mut value: Vec<u8> = Vec::new();
        let mut attrs: Vec<(Vec<u8>, Vec<u8>)> = Vec::new();
        // Bytes, not chars: every delimiter is ASCII, and UTF-8 continuation bytes are never ASCII.
        for &c in text.as_bytes() {
            if c == b'\n' {
                line += 1;
            }
            st = match st {
                St::Outside if c == b'<' => {
                    tag_line = line;
                    St::TagOpened
                }
                St::Outside => St::Outside,
                St::TagOpened => match c {
                    b'?' => St::Pi { question: false },
                    b'!' => St::Exclamation,
                    b'/' => {
                        name.clear();
                        St::CloseTagName
                    }
                    _ => {
                        name.clear();
                        name.push(c);
                        attrs.clear();
                        St::TagName
                    }
                },
                St::Pi { question } => match c {
                    b'?' => St::Pi { question: true },
                    b'>' if question => St::Outside,
                    _ => St::Pi { question },
                },
                St::TagName | St::InTag if c == b'/' || c == b'>' => {
                    let self_closing = c == b'/';
                    scan.start(
                        &name,
                        &attrs,
                        tag_line,
                        depth,
                        self_closing,
                        &mut open_joint,
                    );
                    depth += 1;
                    if depth > scan.max_depth {
                        scan.max_depth = depth;
                        if depth > MAX_DEPTH && scan.deep_line.is_none() {
                            scan.deep_line = Some(tag_line);
                        }
                    }
                    if self_closing {
                        St::ExpectClose
                    } else {
                        St::Outside
                    }
                }
                St::TagName if is_ws(c) => St::InTag,
                St::TagName => {
                    name.push(c);
                    St::TagName
                }
                St::CloseTagName if is_ws(c) || c == b'>' => {
                    if depth == 0 {
                        break; // RustyXML's builder: an end tag with nothing open.
                    }
                    depth -= 1;
                    if depth == 1 && name == b"joint" {
                        open_joint = None;
                    }
                    if depth == 0 {
                        break; // RustyXML returns the first complete element and reads no further.
                    }
                    if c == b'>' {
                        St::Outside
                    } else {
                        St::ExpectSpaceOrClose
                    }
                }
                St::CloseTagName => {
                    name.push(c);
                    St::CloseTagName
                }
                St::InTag if is_ws(c) => St::InTag,
                St::InTag => {
                    attr_name.clear();
                    attr_name.push(c);
                    St::AttrName { space: false }
                }
                St::AttrName { .. } if c == b'=' => St::ExpectDelimiter,
                St::AttrName { .. } if is_ws(c) => St::AttrName { space: true },
                St::AttrName { space: false } => {
                    attr_name.push(c);
                    St::AttrName { space: false }
                }
                St::AttrName { space: true } => break,
                St::ExpectDelimiter if c == b'"' || c == b'\'' => {
                    value.clear();
                    St::AttrValue(c)
                }
                St::ExpectDelimiter if is_ws(c) => St::ExpectDelimiter,
                St::ExpectDelimiter => break,
                St::AttrValue(d) if c == d => {
                    attrs.push((std::mem::take(&mut attr_name), std::mem::take(&mut value)));
                    St::InTag
                }
                St::AttrValue(d) => {
                    value.push(c);
                    St::AttrValue(d)
                }
                St::ExpectClose if c == b'>' => {
                    depth = depth.saturating_sub(1);
                    if depth == 0 {
                        break;
                    }
                    St::Outside
                }
                St::ExpectClose => break,
                St::ExpectSpaceOrClose if is_ws(c) => St::ExpectSpaceOrClose,
                St::ExpectSpaceOrClose if c == b'>' => St::Outside,
                St::ExpectSpaceOrClose => break,
                St::Exclamation => match c {
                    b'-' => St::CommentOpening,
                    b'[' => St::CdataOpening(0),
                    b'D' => St::Doctype(0),
                    _ => break,
                },
                St::CdataOpening(k) => match b"CDATA[".get(k) {
                    Some(&want) if want == c => {
                        if k + 1 == 6 {
                            St::Cdata(0)
                        } else {
                            St::CdataOpening(k + 1)
                        }
                    }
                    _ => break,
                },
                St::Cdata(brackets) => match c {
                    b']' => St::Cdata(brackets + 1),
                    b'>' if brackets >= 2 => St::Outside,
                    _ => St::Cdata(0),
                },
                St::CommentOpening if c == b'-' => St::Comment1(0),
                St::CommentOpening => break,
                St::Comment1(dashes) => {
                    let dashes = if c == b'-' { dashes + 1 } else { 0 };
                    if dashes == 2 {
                        St::Comment2
                    } else {
                        St::Comment1(dashes)
                    }
                }
                St::Comment2 if c == b'>' => St::Outside,
                St::Comment2 => break,
                St::Doctype(k) if k < 6 => match b"OCTYPE".get(k) {
                    Some(&want) if want == c => St::Doctype(k + 1),
                    _ => break,
                },
                St::Doctype(6) if is_ws(c) => St::Doctype(7),
                St::Doctype(6) => break,
                St::Doctype(_) if c == b'>' => St::Outside,
                St::Doctype(k) => St::Doctype(k),
            };
        }
        scan
    }

    /// Records a start tag at `depth` (0 for the top element).
    pub(super) fn start(
        &mut self,
        name: &[u8],
        attrs: &[(Vec<u8>, Vec<u8>)],
        line: usize,
        depth: usize,
        self_closing: bool,
        open_joint: &mut Option<usize>,
    ) {
        let attr = |want: &[u8]| {
            attrs
                .iter()
                .find(|(n, _)| n == want)
                .map(|(_, v)| unescape(v))
        };
        match depth {
            0 if self.root.is_none() => self.root = Some((lossy(name), line)),
            1 if name == b"link" => self.links.push((attr(b"name").unwrap_or_default(), line)),
            1 if name == b"joint" => {
                self.joints.push(ScannedJoint {
                    name: attr(b"name").unwrap_or_default(),
                    line,
                    kind: attr(b"type"),
                    has_limit: false,
                });
                *open_joint = if self_closing {
                    None
                } else {
                    Some(self.joints.len() - 1)
                };
            }
            2 if name == b"limit" => {
                if let Some(j) = open_joint.and_then(|k| self.joints.get_mut(k)) {
                    j.has_limit = true;
                }
            }
            _ => {}
        }
    }
}

pub(super) fn lossy(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// An attribute value with the five predefined XML entities decoded (enough for names).
pub(super) fn unescape(v: &[u8]) -> String {
    lossy(v)
        .replace("&quot;", "\"")
        .replace("&apos;", "'")
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&amp;", "&")
}
