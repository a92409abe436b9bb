//! Minimal, lenient YAML reader for EuRoC `sensor.yaml` files.
//!
//! This is **not** a general YAML library. It reads exactly what the EuRoC dataset files
//! (and their OpenCV-"yamelized" copies) contain:
//!
//! * an optional first directive line `%YAML:1.0` or `%YAML 1.0` (dropped; the OpenCV form
//!   is not valid YAML, which is why a general parser is not used), and an optional `---`;
//! * `#` comments, whole-line or trailing after a value (a `#` starts a comment when it is
//!   the first character of the line or follows whitespace, outside quotes);
//! * `key: scalar` (plain, `'single'` or `"double"` quoted; an OpenCV `!!tag` is ignored);
//! * flow lists `[a, b, ...]`, possibly spanning several lines;
//! * flow maps `{k: v, k: [..]}` on one or several lines;
//! * nested block maps by indentation (`T_BS:` followed by indented `cols/rows/data`);
//! * block sequences of scalars (`- a` lines);
//! * blank lines, LF or CRLF line endings.
//!
//! Keys are addressed by dotted paths such as `"T_BS.data"`. Every error names the file,
//! the line (when known) and the key.

use std::path::{Path, PathBuf};

use crate::io::euroc::EurocError;

/// A parsed value.
#[derive(Clone, Debug, PartialEq)]
pub enum YamlValue {
    /// A scalar, unquoted; an empty value (`key:` with nothing after it) is `Scalar("")`.
    Scalar(String),
    /// A list of scalars.
    List(Vec<String>),
    /// A map, in file order.
    Map(Vec<(String, YamlNode)>),
}

/// A value with the 1-based line number where it starts.
#[derive(Clone, Debug, PartialEq)]
pub struct YamlNode {
    /// The value.
    pub value: YamlValue,
    /// 1-based line of the key that introduced it.
    pub line: usize,
}

/// A parsed `sensor.yaml` document: a top-level map plus the file path used in errors.
#[derive(Clone, Debug)]
pub struct YamlDoc {
    path: PathBuf,
    root: Vec<(String, YamlNode)>,
}

/// One logical source line after comment stripping.
struct Line<'a> {
    no: usize,
    indent: usize,
    text: &'a str,
}

impl YamlDoc {
    /// Parses `text`; `path` is only used to name the file in errors.
    pub fn parse(text: &str, path: impl AsRef<Path>) -> Result<YamlDoc, EurocError> {
        let path = path.as_ref().to_path_buf();
        let lines = logical_lines(text, &path)?;
        let mut i = 0;
        let root = match lines.first() {
            None => Vec::new(),
            Some(first) => {
                let indent = first.indent;
                let map = parse_block_map(&lines, &mut i, indent, &path, 1)?;
                if let Some(l) = lines.get(i) {
                    return Err(syntax(&path, l.no, "unexpected indentation"));
                }
                map
            }
        };
        Ok(YamlDoc { path, root })
    }

    /// Reads and parses a file.
    pub fn read(path: &Path) -> Result<YamlDoc, EurocError> {
        let text =
            crate::io::input::read_regular_text(path).map_err(|e| EurocError::io(path, e))?;
        YamlDoc::parse(&text, path)
    }

    /// The file path used in errors.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The top-level entries in file order.
    pub fn entries(&self) -> &[(String, YamlNode)] {
        &self.root
    }

    /// The node at a dotted key path (`"T_BS.data"`), if present.
    pub fn get(&self, key_path: &str) -> Option<&YamlNode> {
        let mut map = &self.root;
        let mut parts = key_path.split('.').peekable();
        while let Some(part) = parts.next() {
            let node = map.iter().find(|(k, _)| k == part).map(|(_, n)| n)?;
            if parts.peek().is_none() {
                return Some(node);
            }
            match &node.value {
                YamlValue::Map(m) => map = m,
                _ => return None,
            }
        }
        None
    }

    /// Whether the key path exists.
    pub fn contains(&self, key_path: &str) -> bool {
        self.get(key_path).is_some()
    }

    /// The 1-based line of a key, if present.
    pub fn line_of(&self, key_path: &str) -> Option<usize> {
        self.get(key_path).map(|n| n.line)
    }

    /// An error about `key_path` in this file (with its line when the key exists).
    pub fn field_error(&self, key_path: &str, msg: impl Into<String>) -> EurocError {
        EurocError::Field {
            path: self.path.clone(),
            line: self.line_of(key_path),
            key: key_path.to_string(),
            msg: msg.into(),
        }
    }

    fn require(&self, key_path: &str) -> Result<&YamlNode, EurocError> {
        self.get(key_path)
            .ok_or_else(|| self.field_error(key_path, "missing key"))
    }

    /// A scalar as a string.
    pub fn get_str(&self, key_path: &str) -> Result<&str, EurocError> {
        match &self.require(key_path)?.value {
            YamlValue::Scalar(s) => Ok(s),
            _ => Err(self.field_error(key_path, "expected a scalar")),
        }
    }

    /// A scalar string, `None` when the key is absent.
    pub fn get_opt_str(&self, key_path: &str) -> Result<Option<&str>, EurocError> {
        if self.contains(key_path) {
            self.get_str(key_path).map(Some)
        } else {
            Ok(None)
        }
    }

    /// A finite floating-point scalar.
    pub fn get_f64(&self, key_path: &str) -> Result<f64, EurocError> {
        let s = self.get_str(key_path)?;
        parse_f64(s).map_err(|m| self.field_error(key_path, m))
    }

    /// A finite floating-point scalar, `None` when the key is absent.
    pub fn get_opt_f64(&self, key_path: &str) -> Result<Option<f64>, EurocError> {
        if self.contains(key_path) {
            self.get_f64(key_path).map(Some)
        } else {
            Ok(None)
        }
    }

    /// A non-negative integer scalar.
    pub fn get_u64(&self, key_path: &str) -> Result<u64, EurocError> {
        let s = self.get_str(key_path)?;
        parse_u64(s).map_err(|m| self.field_error(key_path, m))
    }

    /// A non-negative integer scalar as `usize`.
    pub fn get_usize(&self, key_path: &str) -> Result<usize, EurocError> {
        let v = self.get_u64(key_path)?;
        usize::try_from(v).map_err(|_| self.field_error(key_path, "integer too large"))
    }

    /// A list of scalars as strings.
    pub fn get_list(&self, key_path: &str) -> Result<&[String], EurocError> {
        match &self.require(key_path)?.value {
            YamlValue::List(l) => Ok(l),
            _ => Err(self.field_error(key_path, "expected a list `[...]`")),
        }
    }

    /// A list of finite floating-point numbers.
    pub fn get_f64_list(&self, key_path: &str) -> Result<Vec<f64>, EurocError> {
        self.get_list(key_path)?
            .iter()
            .enumerate()
            .map(|(i, s)| {
                parse_f64(s).map_err(|m| self.field_error(key_path, format!("item {i}: {m}")))
            })
            .collect()
    }

    /// A list of non-negative integers.
    pub fn get_usize_list(&self, key_path: &str) -> Result<Vec<usize>, EurocError> {
        self.get_list(key_path)?
            .iter()
            .enumerate()
            .map(|(i, s)| {
                parse_u64(s)
                    .and_then(|v| usize::try_from(v).map_err(|_| "integer too large".to_string()))
                    .map_err(|m| self.field_error(key_path, format!("item {i}: {m}")))
            })
            .collect()
    }
}

fn syntax(path: &Path, line: usize, msg: impl Into<String>) -> EurocError {
    EurocError::Syntax {
        path: path.to_path_buf(),
        line,
        msg: msg.into(),
    }
}

fn parse_f64(s: &str) -> Result<f64, String> {
    let t = s.trim();
    // YAML 1.1 spellings of NaN / infinity.
    let lower = t.to_ascii_lowercase();
    if matches!(lower.as_str(), ".nan" | ".inf" | "-.inf" | "+.inf") {
        return Err(format!("`{s}` is not finite"));
    }
    let v: f64 = t.parse().map_err(|_| format!("`{s}` is not a number"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("`{s}` is not finite"))
    }
}

fn parse_u64(s: &str) -> Result<u64, String> {
    s.trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a non-negative integer"))
}

/// Splits into lines (LF or CRLF), drops a leading `%YAML` directive and `---`, strips
/// comments and trailing whitespace, and skips blank lines.
fn logical_lines<'a>(text: &'a str, path: &Path) -> Result<Vec<Line<'a>>, EurocError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut out = Vec::new();
    let mut seen_content = false;
    for (idx, raw) in text.split('\n').enumerate() {
        let no = idx + 1;
        let raw = raw.strip_suffix('\r').unwrap_or(raw);
        let code = strip_comment(raw).trim_end();
        if code.trim().is_empty() {
            continue;
        }
        if !seen_content {
            let t = code.trim();
            if t.starts_with("%YAML") || t == "---" {
                continue;
            }
            if t.starts_with('%') {
                return Err(syntax(path, no, format!("unsupported directive `{t}`")));
            }
        }
        seen_content = true;
        let body = code.trim_start_matches(' ');
        if body.starts_with('\t') {
            return Err(syntax(path, no, "tab in indentation"));
        }
        out.push(Line {
            no,
            indent: code.len() - body.len(),
            text: body,
        });
    }
    Ok(out)
}

/// The part of `line` before a comment (`#` at the start or after whitespace, outside
/// quotes).
fn strip_comment(line: &str) -> &str {
    let mut quote: Option<char> = None;
    let mut prev_ws = true;
    for (i, c) in line.char_indices() {
        match quote {
            Some(q) => {
                if c == q {
                    quote = None;
                }
            }
            None => {
                if c == '#' && prev_ws {
                    return &line[..i];
                }
                if c == '"' || c == '\'' {
                    quote = Some(c);
                }
            }
        }
        prev_ws = c.is_whitespace();
    }
    line
}

/// Removes matching surrounding quotes.
fn unquote(s: &str) -> String {
    let s = s.trim();
    for q in ['"', '\''] {
        if s.len() >= 2 && s.starts_with(q) && s.ends_with(q) {
            return s[1..s.len() - 1].to_string();
        }
    }
    s.to_string()
}

/// Splits `key: rest`. The colon must be followed by a space, the end of the line, or a
/// flow opener (OpenCV writes `data:[...]`).
fn split_key(text: &str) -> Option<(&str, &str)> {
    let bytes = text.as_bytes();
    let mut quote: Option<u8> = None;
    for (i, &b) in bytes.iter().enumerate() {
        match quote {
            Some(q) => {
                if b == q {
                    quote = None;
                }
            }
            None => {
                if b == b'"' || b == b'\'' {
                    quote = Some(b);
                } else if b == b':' {
                    let next = bytes.get(i + 1).copied();
                    if matches!(next, None | Some(b' ') | Some(b'[') | Some(b'{')) {
                        return Some((&text[..i], &text[i + 1..]));
                    }
                }
            }
        }
    }
    None
}

/// Net bracket depth change of `s` for `open`/`close`, outside quotes.
fn bracket_balance(s: &str) -> i64 {
    let mut quote: Option<char> = None;
    let mut depth = 0i64;
    for c in s.chars() {
        match quote {
            Some(q) => {
                if c == q {
                    quote = None;
                }
            }
            None => match c {
                '"' | '\'' => quote = Some(c),
                '[' | '{' => depth += 1,
                ']' | '}' => depth -= 1,
                _ => {}
            },
        }
    }
    depth
}

/// Collects a flow collection starting with `first` (already on line `lines[*i - 1]`, or
/// the current line when `*i` points at it), joining continuation lines until brackets
/// balance.
fn collect_flow(
    lines: &[Line<'_>],
    i: &mut usize,
    first: &str,
    start_line: usize,
    path: &Path,
) -> Result<String, EurocError> {
    let mut acc = first.to_string();
    let mut depth = bracket_balance(first);
    while depth > 0 {
        let Some(l) = lines.get(*i) else {
            return Err(syntax(path, start_line, "unterminated flow collection"));
        };
        acc.push(' ');
        acc.push_str(l.text);
        depth += bracket_balance(l.text);
        *i += 1;
    }
    if depth < 0 {
        return Err(syntax(path, start_line, "unbalanced closing bracket"));
    }
    Ok(acc)
}

/// Splits the inside of a flow collection at top-level commas (outside quotes and nested
/// brackets).
fn split_top_level(inner: &str) -> Vec<&str> {
    let mut parts = Vec::new();
    let mut quote: Option<char> = None;
    let mut depth = 0i64;
    let mut start = 0;
    for (i, c) in inner.char_indices() {
        match quote {
            Some(q) => {
                if c == q {
                    quote = None;
                }
            }
            None => match c {
                '"' | '\'' => quote = Some(c),
                '[' | '{' => depth += 1,
                ']' | '}' => depth -= 1,
                ',' if depth == 0 => {
                    parts.push(&inner[start..i]);
                    start = i + 1;
                }
                _ => {}
            },
        }
    }
    parts.push(&inner[start..]);
    parts
}

/// Parses `[a, b, c]` into scalars. A single trailing comma is tolerated.
fn parse_flow_list(s: &str, line: usize, path: &Path) -> Result<Vec<String>, EurocError> {
    let s = s.trim();
    let inner = s
        .strip_prefix('[')
        .and_then(|r| r.strip_suffix(']'))
        .ok_or_else(|| syntax(path, line, "flow list must be `[ ... ]`"))?;
    if inner.trim().is_empty() {
        return Ok(Vec::new());
    }
    let mut parts = split_top_level(inner);
    if parts.len() > 1 && parts.last().is_some_and(|p| p.trim().is_empty()) {
        parts.pop();
    }
    parts
        .into_iter()
        .enumerate()
        .map(|(k, p)| {
            let p = p.trim();
            if p.is_empty() {
                Err(syntax(path, line, format!("empty item {k} in flow list")))
            } else if p.starts_with('[') || p.starts_with('{') {
                Err(syntax(
                    path,
                    line,
                    "nested collections in a list are not supported",
                ))
            } else {
                Ok(unquote(p))
            }
        })
        .collect()
}

/// Deepest nesting of maps accepted (a calibration file needs two or three levels); deeper
/// input is refused rather than recursed into, so that no file can exhaust the stack.
const MAX_NESTING: usize = 32;

fn check_nesting(depth: usize, line: usize, path: &Path) -> Result<(), EurocError> {
    if depth > MAX_NESTING {
        return Err(syntax(
            path,
            line,
            format!("maps nested more than {MAX_NESTING} levels deep"),
        ));
    }
    Ok(())
}

/// Parses `{k: v, k: [..]}`; `depth` is the nesting level of this map (1 at the top).
fn parse_flow_map(
    s: &str,
    line: usize,
    path: &Path,
    depth: usize,
) -> Result<Vec<(String, YamlNode)>, EurocError> {
    check_nesting(depth, line, path)?;
    let s = s.trim();
    let inner = s
        .strip_prefix('{')
        .and_then(|r| r.strip_suffix('}'))
        .ok_or_else(|| syntax(path, line, "flow map must be `{ ... }`"))?;
    let mut out: Vec<(String, YamlNode)> = Vec::new();
    if inner.trim().is_empty() {
        return Ok(out);
    }
    for part in split_top_level(inner) {
        let part = part.trim();
        if part.is_empty() {
            continue;
        }
        let (k, v) = split_key(part)
            .ok_or_else(|| syntax(path, line, format!("expected `key: value` in `{part}`")))?;
        let key = unquote(k);
        let v = v.trim();
        let value = if v.starts_with('[') {
            YamlValue::List(parse_flow_list(v, line, path)?)
        } else if v.starts_with('{') {
            YamlValue::Map(parse_flow_map(v, line, path, depth + 1)?)
        } else {
            YamlValue::Scalar(unquote(v))
        };
        push_entry(&mut out, key, YamlNode { value, line }, path)?;
    }
    Ok(out)
}

fn push_entry(
    map: &mut Vec<(String, YamlNode)>,
    key: String,
    node: YamlNode,
    path: &Path,
) -> Result<(), EurocError> {
    if key.is_empty() {
        return Err(syntax(path, node.line, "empty key"));
    }
    if let Some((_, prev)) = map.iter().find(|(k, _)| *k == key) {
        return Err(EurocError::Field {
            path: path.to_path_buf(),
            line: Some(node.line),
            key,
            msg: format!("duplicate key (first on line {})", prev.line),
        });
    }
    map.push((key, node));
    Ok(())
}

/// Strips a leading OpenCV-style tag (`!!opencv-matrix`).
fn strip_tag(rest: &str) -> &str {
    if rest.starts_with('!') {
        match rest.find(' ') {
            Some(sp) => rest[sp..].trim_start(),
            None => "",
        }
    } else {
        rest
    }
}

/// Parses a block map at indentation `indent`; `depth` is its nesting level (1 at the top).
fn parse_block_map(
    lines: &[Line<'_>],
    i: &mut usize,
    indent: usize,
    path: &Path,
    depth: usize,
) -> Result<Vec<(String, YamlNode)>, EurocError> {
    if let Some(l) = lines.get(*i) {
        check_nesting(depth, l.no, path)?;
    }
    let mut map = Vec::new();
    while let Some(l) = lines.get(*i) {
        if l.indent < indent {
            break;
        }
        if l.indent > indent {
            return Err(syntax(path, l.no, "unexpected indentation"));
        }
        let (k, rest) = split_key(l.text).ok_or_else(|| {
            syntax(
                path,
                l.no,
                format!("expected `key: value`, got `{}`", l.text),
            )
        })?;
        let key = unquote(k);
        let rest = strip_tag(rest.trim());
        let no = l.no;
        *i += 1;
        let value = if rest.is_empty() {
            match lines.get(*i) {
                Some(next) if next.indent > indent => {
                    if next.text.starts_with('[') || next.text.starts_with('{') {
                        let first = next.text;
                        let start = next.no;
                        *i += 1;
                        let s = collect_flow(lines, i, first, start, path)?;
                        if first.starts_with('[') {
                            YamlValue::List(parse_flow_list(&s, start, path)?)
                        } else {
                            YamlValue::Map(parse_flow_map(&s, start, path, depth + 1)?)
                        }
                    } else if next.text == "-" || next.text.starts_with("- ") {
                        YamlValue::List(parse_block_seq(lines, i, next.indent, path)?)
                    } else {
                        YamlValue::Map(parse_block_map(lines, i, next.indent, path, depth + 1)?)
                    }
                }
                Some(next) if next.indent == indent && next.text.starts_with("- ") => {
                    // `key:` followed by a sequence at the same indentation (valid YAML).
                    YamlValue::List(parse_block_seq(lines, i, indent, path)?)
                }
                _ => YamlValue::Scalar(String::new()),
            }
        } else if rest.starts_with('[') {
            let s = collect_flow(lines, i, rest, no, path)?;
            YamlValue::List(parse_flow_list(&s, no, path)?)
        } else if rest.starts_with('{') {
            let s = collect_flow(lines, i, rest, no, path)?;
            YamlValue::Map(parse_flow_map(&s, no, path, depth + 1)?)
        } else {
            YamlValue::Scalar(unquote(rest))
        };
        push_entry(&mut map, key, YamlNode { value, line: no }, path)?;
    }
    Ok(map)
}

fn parse_block_seq(
    lines: &[Line<'_>],
    i: &mut usize,
    indent: usize,
    path: &Path,
) -> Result<Vec<String>, EurocError> {
    let mut out = Vec::new();
    while let Some(l) = lines.get(*i) {
        if l.indent != indent || !(l.text == "-" || l.text.starts_with("- ")) {
            if l.indent > indent {
                return Err(syntax(path, l.no, "unexpected indentation in sequence"));
            }
            break;
        }
        let item = l.text[1..].trim();
        if item.starts_with('[') || item.starts_with('{') || split_key(item).is_some() {
            return Err(syntax(
                path,
                l.no,
                "only scalar sequence items are supported",
            ));
        }
        out.push(unquote(item));
        *i += 1;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// EuRoC cam0 layout written by hand (same keys, comments and multi-line `T_BS`).
    const CAM0: &str = "# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
";

    fn check_cam0(doc: &YamlDoc) {
        assert_eq!(doc.get_str("sensor_type").unwrap(), "camera");
        assert_eq!(doc.get_str("comment").unwrap(), "VI-Sensor cam0 (MT9M034)");
        assert_eq!(doc.get_usize("T_BS.cols").unwrap(), 4);
        assert_eq!(doc.get_usize("T_BS.rows").unwrap(), 4);
        let data = doc.get_f64_list("T_BS.data").unwrap();
        assert_eq!(data.len(), 16);
        assert_eq!(data[0], 0.0148655429818);
        assert_eq!(data[8], -0.0257744366974);
        assert_eq!(data[15], 1.0);
        assert_eq!(doc.get_f64("rate_hz").unwrap(), 20.0);
        assert_eq!(doc.get_usize_list("resolution").unwrap(), vec![752, 480]);
        assert_eq!(
            doc.get_f64_list("intrinsics").unwrap(),
            vec![458.654, 457.296, 367.215, 248.375]
        );
        assert_eq!(
            doc.get_f64_list("distortion_coefficients").unwrap()[3],
            1.76187114e-05
        );
        assert_eq!(
            doc.get_str("distortion_model").unwrap(),
            "radial-tangential"
        );
    }

    #[test]
    fn parses_cam0_lf_crlf_and_yaml_directives() {
        let p = Path::new("cam0/sensor.yaml");
        let lf = YamlDoc::parse(CAM0, p).unwrap();
        check_cam0(&lf);
        assert_eq!(lf.line_of("T_BS.data"), Some(9));
        let crlf = CAM0.replace('\n', "\r\n");
        check_cam0(&YamlDoc::parse(&crlf, p).unwrap());
        let opencv = format!("%YAML:1.0\n{CAM0}");
        let d = YamlDoc::parse(&opencv, p).unwrap();
        check_cam0(&d);
        // Line numbers stay those of the file (directive counted).
        assert_eq!(d.line_of("T_BS.data"), Some(10));
        check_cam0(&YamlDoc::parse(&format!("%YAML 1.0\r\n---\r\n{crlf}"), p).unwrap());
    }

    #[test]
    fn deep_nesting_is_refused_without_recursing() {
        // 50 000 nested flow maps: refused with a one-line error instead of a stack overflow.
        let n = 50_000;
        let text = format!("x: {}1{}\n", "{a: ".repeat(n), "}".repeat(n));
        let e = YamlDoc::parse(&text, "s.yaml").unwrap_err().to_string();
        assert!(
            e.contains("s.yaml") && e.contains("nested more than"),
            "{e}"
        );
        // Deep block maps (one indentation level each) too.
        let block: String = (0..40)
            .map(|k| format!("{}k{k}:\n", " ".repeat(k)))
            .collect();
        let e = YamlDoc::parse(&format!("{block}{}v: 1\n", " ".repeat(40)), "b.yaml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("nested more than"), "{e}");
        // Nesting within the limit still parses.
        let ok = format!("x: {}1{}\n", "{a: ".repeat(30), "}".repeat(30));
        let d = YamlDoc::parse(&ok, "s.yaml").unwrap();
        assert!(d.contains(&format!("x{}", ".a".repeat(30))));
    }

    #[test]
    fn flow_map_block_seq_quotes_and_opencv_style() {
        let text = "a: {cols: 4, rows: 1, data: [1, 2,\n  3, 4]}\nb: 'x # not a comment'  # comment\nc:\n  - 1.5\n  - 2\nd: !!opencv-matrix\n  data:[5, 6]\ne:\n";
        let d = YamlDoc::parse(text, "t.yaml").unwrap();
        assert_eq!(d.get_f64_list("a.data").unwrap(), vec![1.0, 2.0, 3.0, 4.0]);
        assert_eq!(d.get_usize("a.rows").unwrap(), 1);
        assert_eq!(d.get_str("b").unwrap(), "x # not a comment");
        assert_eq!(d.get_f64_list("c").unwrap(), vec![1.5, 2.0]);
        assert_eq!(d.get_f64_list("d.data").unwrap(), vec![5.0, 6.0]);
        assert_eq!(d.get_str("e").unwrap(), "");
        assert_eq!(d.get_opt_f64("missing").unwrap(), None);
        assert!(!d.contains("a.data.x"));
    }

    #[test]
    fn errors_name_file_line_and_key() {
        let p = "dir/sensor.yaml";
        let d = YamlDoc::parse(CAM0, p).unwrap();
        let e = d.get_f64("sensor_type").unwrap_err().to_string();
        assert!(
            e.contains("dir/sensor.yaml:2") && e.contains("sensor_type"),
            "{e}"
        );
        let e = d.get_f64("T_BS.nope").unwrap_err().to_string();
        assert!(
            e.contains("dir/sensor.yaml") && e.contains("T_BS.nope") && e.contains("missing"),
            "{e}"
        );
        let e = d.get_list("comment").unwrap_err().to_string();
        assert!(e.contains(":3") && e.contains("comment"), "{e}");

        let bad_num = "x: [1, two, 3]\n";
        let d = YamlDoc::parse(bad_num, p).unwrap();
        let e = d.get_f64_list("x").unwrap_err().to_string();
        assert!(
            e.contains(":1") && e.contains("item 1") && e.contains("two"),
            "{e}"
        );
        let d = YamlDoc::parse("x: .nan\n", p).unwrap();
        assert!(d
            .get_f64("x")
            .unwrap_err()
            .to_string()
            .contains("not finite"));

        let unterminated = "a: 1\nb: [1, 2,\n 3\n";
        let e = YamlDoc::parse(unterminated, p).unwrap_err().to_string();
        assert!(
            e.contains("dir/sensor.yaml:2") && e.contains("unterminated"),
            "{e}"
        );
        let dup = "a: 1\nb: 2\na: 3\n";
        let e = YamlDoc::parse(dup, p).unwrap_err().to_string();
        assert!(
            e.contains(":3") && e.contains("duplicate") && e.contains("`a`"),
            "{e}"
        );
        let indent = "a: 1\n   b: 2\n";
        let e = YamlDoc::parse(indent, p).unwrap_err().to_string();
        assert!(e.contains(":2") && e.contains("indentation"), "{e}");
        let nokey = "a: 1\njust text\n";
        let e = YamlDoc::parse(nokey, p).unwrap_err().to_string();
        assert!(e.contains(":2") && e.contains("key"), "{e}");
        let tab = "a:\n\tb: 1\n";
        assert!(YamlDoc::parse(tab, p)
            .unwrap_err()
            .to_string()
            .contains("tab"));
    }
}
