//! Wavefront OBJ reader and writer for [`TriMesh`] (positions, optional per-vertex colours
//! and normals, triangles). Coordinates are kept in the mesh's own frame and units.
//!
//! The reader ([`read_obj`], [`parse_obj`]) takes what an evaluation needs: the `v` lines
//! (`v x y z`, `v x y z w`, `v x y z r g b` with colours in `[0, 1]`) and the `f` lines,
//! fan-triangulated, with the position index of each `v`, `v/vt`, `v//vn` or `v/vt/vn`
//! reference (1-based; negative indices count back from the last vertex defined so far; a
//! positive index may refer to a vertex defined further down). Every other statement
//! (`vt`, `vn`, `o`, `g`, `s`, `usemtl`, `mtllib`, `l`, `p`, unknown keywords) is skipped;
//! `vt` and `vn` are counted so that a face's texture and normal indices can be checked; no
//! material file is opened. `#` starts a comment, a `\` at the end of a line continues the
//! statement on the next one. Every fault is reported with its line: a number that does not
//! parse or is not finite, a vertex with fewer than 3 coordinates, a face with fewer than 3
//! vertices, an index that is 0, malformed or out of range. The vertex colours are kept only
//! when every vertex has one.

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::mesh::TriMesh;

/// Errors of the OBJ reader; each names the file and, for a fault of the text, the line.
#[derive(Debug, thiserror::Error)]
pub enum ObjError {
    /// The file could not be read.
    #[error("{}: cannot read OBJ file: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A statement is malformed.
    #[error("{}: line {line}: {msg}", path.display())]
    Line {
        /// The file.
        path: PathBuf,
        /// 1-based line (the first line of a continued statement).
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// The file as a whole cannot be represented (more than 2³² vertices).
    #[error("{}: {msg}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
}

/// Reads an OBJ file (see the module documentation). Only a regular file is read, and no more
/// than its length ([`crate::io::input::read_regular_file`]).
pub fn read_obj(path: &Path) -> Result<TriMesh, ObjError> {
    let bytes = crate::io::input::read_regular_file(path).map_err(|source| ObjError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse_obj(&bytes, path)
}

/// Which index list a face reference points into.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum RefKind {
    Vertex,
    Texture,
    Normal,
}

impl RefKind {
    fn name(self) -> &'static str {
        match self {
            RefKind::Vertex => "vertex",
            RefKind::Texture => "texture coordinate",
            RefKind::Normal => "normal",
        }
    }
}

/// `n` and the noun in the singular or the plural (`1 vertex`, `2 vertices`).
fn count(n: usize, one: &str, many: &str) -> String {
    format!("{n} {}", if n == 1 { one } else { many })
}

/// Colour component in `[0, 1]` (OBJ's convention) → u8.
fn color_u8(c: f32) -> u8 {
    (c.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// The parser's state across statements.
struct ObjParser<'a> {
    path: &'a Path,
    positions: Vec<[f32; 3]>,
    colors: Vec<[u8; 3]>,
    all_colored: bool,
    textures: u64,
    normals: u64,
    faces: Vec<[u32; 3]>,
    /// Positive indices beyond the count defined at their line `(line, kind, 1-based index)`,
    /// checked once the whole file is read.
    forward: Vec<(usize, RefKind, u64)>,
    /// One face's resolved position indices (reused).
    face: Vec<u32>,
}

impl ObjParser<'_> {
    fn err(&self, line: usize, msg: String) -> ObjError {
        ObjError::Line {
            path: self.path.to_path_buf(),
            line,
            msg,
        }
    }

    fn count(&self, kind: RefKind) -> u64 {
        match kind {
            RefKind::Vertex => self.positions.len() as u64,
            RefKind::Texture => self.textures,
            RefKind::Normal => self.normals,
        }
    }

    fn vertex(&mut self, line: usize, vals: &[&str]) -> Result<(), ObjError> {
        let num = |what: &str, k: usize| -> Result<f32, ObjError> {
            let s = vals[k];
            s.parse::<f32>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| self.err(line, format!("vertex {what} {k}: invalid number `{s}`")))
        };
        if vals.len() < 3 {
            return Err(self.err(
                line,
                format!(
                    "vertex with {}; a vertex needs x y z",
                    count(vals.len(), "coordinate", "coordinates")
                ),
            ));
        }
        let p = [
            num("coordinate", 0)?,
            num("coordinate", 1)?,
            num("coordinate", 2)?,
        ];
        if vals.len() >= 6 {
            let c = [num("colour", 3)?, num("colour", 4)?, num("colour", 5)?];
            self.colors.push(c.map(color_u8));
        } else {
            self.all_colored = false;
        }
        self.positions.push(p);
        Ok(())
    }

    /// The 0-based index of reference `s` (`j`-th vertex of the face, 1-based in messages)
    /// into `kind`'s list; `None` for a positive index beyond what is defined so far
    /// (recorded in `forward`).
    fn index(
        &mut self,
        line: usize,
        j: usize,
        kind: RefKind,
        s: &str,
    ) -> Result<Option<u64>, ObjError> {
        let what = kind.name();
        let Ok(i) = s.parse::<i64>() else {
            return Err(self.err(line, format!("face vertex {j}: invalid {what} index `{s}`")));
        };
        let defined = self.count(kind);
        if i == 0 {
            return Err(self.err(
                line,
                format!("face vertex {j}: {what} index 0 (OBJ indices start at 1)"),
            ));
        }
        if i < 0 {
            let back = i.unsigned_abs();
            if back > defined {
                return Err(self.err(
                    line,
                    format!(
                        "face vertex {j}: {what} index {i} out of range (counting back from the \
                         {defined} defined before this line)"
                    ),
                ));
            }
            return Ok(Some(defined - back));
        }
        let i = i as u64;
        if i > defined {
            self.forward.push((line, kind, i));
            return Ok(None);
        }
        Ok(Some(i - 1))
    }

    fn face(&mut self, line: usize, refs: &[&str]) -> Result<(), ObjError> {
        if refs.len() < 3 {
            return Err(self.err(
                line,
                format!(
                    "face with {}; a face needs at least 3",
                    count(refs.len(), "vertex", "vertices")
                ),
            ));
        }
        self.face.clear();
        for (j, r) in refs.iter().enumerate() {
            let j = j + 1;
            let mut parts = r.split('/');
            let v = parts.next().unwrap_or("");
            let vt = parts.next();
            let vn = parts.next();
            if parts.next().is_some() {
                return Err(self.err(
                    line,
                    format!("face vertex {j}: `{r}` has more than v/vt/vn"),
                ));
            }
            let pos = match self.index(line, j, RefKind::Vertex, v)? {
                Some(i) => i,
                // Resolved against the final count after the file is read.
                None => v.parse::<u64>().map_or(0, |i| i - 1),
            };
            let pos = u32::try_from(pos).map_err(|_| {
                self.err(
                    line,
                    format!("face vertex {j}: vertex index {v} beyond 2³² vertices"),
                )
            })?;
            for (kind, s) in [(RefKind::Texture, vt), (RefKind::Normal, vn)] {
                if let Some(s) = s.filter(|s| !s.is_empty()) {
                    self.index(line, j, kind, s)?;
                }
            }
            self.face.push(pos);
        }
        let f = &self.face;
        for k in 1..f.len() - 1 {
            self.faces.push([f[0], f[k], f[k + 1]]);
        }
        Ok(())
    }

    fn statement(&mut self, line: usize, text: &str) -> Result<(), ObjError> {
        let text = text.split_once('#').map_or(text, |(data, _)| data);
        let mut tok = text.split_ascii_whitespace();
        let Some(keyword) = tok.next() else {
            return Ok(());
        };
        match keyword {
            "v" => {
                let vals: Vec<&str> = tok.collect();
                self.vertex(line, &vals)
            }
            "vt" => {
                self.textures += 1;
                Ok(())
            }
            "vn" => {
                self.normals += 1;
                Ok(())
            }
            "f" => {
                let refs: Vec<&str> = tok.collect();
                self.face(line, &refs)
            }
            _ => Ok(()),
        }
    }
}

/// Parses OBJ text (see the module documentation); `path` names the file in errors.
pub fn parse_obj(bytes: &[u8], path: &Path) -> Result<TriMesh, ObjError> {
    let text = std::str::from_utf8(bytes).map_err(|e| ObjError::Line {
        path: path.to_path_buf(),
        line: 1 + bytes
            .get(..e.valid_up_to())
            .map_or(0, |b| b.iter().filter(|&&c| c == b'\n').count()),
        msg: "not valid UTF-8 text".into(),
    })?;
    let mut p = ObjParser {
        path,
        positions: Vec::new(),
        colors: Vec::new(),
        all_colored: true,
        textures: 0,
        normals: 0,
        faces: Vec::new(),
        forward: Vec::new(),
        face: Vec::new(),
    };
    // A continued statement: its first line and the text so far.
    let mut continued: Option<(usize, String)> = None;
    for (i, raw) in text.split('\n').enumerate() {
        let line = i + 1;
        let raw = raw.strip_suffix('\r').unwrap_or(raw);
        if let Some(head) = raw.strip_suffix('\\') {
            let (_, buf) = continued.get_or_insert_with(|| (line, String::new()));
            buf.push_str(head);
            buf.push(' ');
            continue;
        }
        match continued.take() {
            Some((first, mut buf)) => {
                buf.push_str(raw);
                p.statement(first, &buf)?;
            }
            None => p.statement(line, raw)?,
        }
    }
    if let Some((first, buf)) = continued.take() {
        p.statement(first, &buf)?;
    }
    for &(line, kind, i) in &p.forward {
        let defined = p.count(kind);
        if i > defined {
            let what = kind.name();
            return Err(p.err(
                line,
                format!("face {what} index {i} out of range (the file defines {defined})"),
            ));
        }
    }
    if u32::try_from(p.positions.len()).is_err() {
        return Err(ObjError::File {
            path: path.to_path_buf(),
            msg: format!("{} vertices exceed 2³²", p.positions.len()),
        });
    }
    let colors = (p.all_colored && !p.positions.is_empty()).then_some(p.colors);
    Ok(TriMesh {
        positions: p.positions,
        colors,
        faces: p.faces,
        ..Default::default()
    })
}

fn invalid(msg: String) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidInput, msg)
}

/// Writes `mesh` as OBJ text:
///
/// * a `#` comment header line;
/// * `v x y z` per vertex, or `v x y z r g b` with the colour as floats in `[0, 1]`
///   (`c / 255`, 6 decimals) when the mesh has colours;
/// * `vn nx ny nz` per vertex when the mesh has normals;
/// * `f a//a b//b c//c` (1-based, the normal index equals the vertex index) when normals
///   exist, else `f a b c`.
///
/// Floats use Rust's shortest round-trip representation, so the bytes are deterministic.
/// Fails with `ErrorKind::InvalidInput` when [`TriMesh::validate`] does.
pub fn write_obj<W: Write>(w: W, mesh: &TriMesh) -> std::io::Result<()> {
    mesh.validate().map_err(invalid)?;
    let n = mesh.positions.len();
    let mut w = BufWriter::with_capacity(1 << 16, w);
    writeln!(
        w,
        "# generated by pvfusion: {n} vertices, {} triangles",
        mesh.faces.len()
    )?;
    let colors = mesh.colors.as_deref();
    for (i, p) in mesh.positions.iter().enumerate() {
        write!(w, "v {} {} {}", p[0], p[1], p[2])?;
        if let Some(c) = colors.and_then(|c| c.get(i)) {
            let f = |x: u8| x as f64 / 255.0;
            write!(w, " {:.6} {:.6} {:.6}", f(c[0]), f(c[1]), f(c[2]))?;
        }
        w.write_all(b"\n")?;
    }
    if let Some(normals) = &mesh.normals {
        for nrm in normals {
            writeln!(w, "vn {} {} {}", nrm[0], nrm[1], nrm[2])?;
        }
    }
    let with_normals = mesh.normals.is_some();
    for f in &mesh.faces {
        let [a, b, c] = f.map(|v| v as u64 + 1);
        if with_normals {
            writeln!(w, "f {a}//{a} {b}//{b} {c}//{c}")?;
        } else {
            writeln!(w, "f {a} {b} {c}")?;
        }
    }
    w.flush()
}

/// Writes `mesh` to `path` atomically (temporary file + rename), see [`write_obj`].
pub fn write_obj_file(path: &Path, mesh: &TriMesh) -> crate::Result<()> {
    crate::io::atomic::write_atomic(path, |w| {
        write_obj(&mut *w, mesh).map_err(|e| crate::Error::io(path, e))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> TriMesh {
        TriMesh {
            positions: vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.5],
            ],
            normals: Some(vec![
                [0.0, 0.0, 1.0],
                [0.0, 0.0, 1.0],
                [0.0, 0.6, 0.8],
                [-1.0, 0.0, 0.0],
            ]),
            colors: Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]]),
            uncertainty: Some(vec![0.5; 4]),
            faces: vec![[0, 1, 2], [0, 2, 3]],
        }
    }

    fn obj_text(m: &TriMesh) -> String {
        let mut out = Vec::new();
        write_obj(&mut out, m).unwrap();
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn snapshot_with_colours_and_normals() {
        let expected = "# generated by pvfusion: 4 vertices, 2 triangles\n\
            v 0 0 0 1.000000 0.000000 0.000000\n\
            v 1 0 0 0.000000 1.000000 0.000000\n\
            v 1 1 0 0.000000 0.000000 1.000000\n\
            v 0 1 0.5 0.039216 0.078431 0.117647\n\
            vn 0 0 1\n\
            vn 0 0 1\n\
            vn 0 0.6 0.8\n\
            vn -1 0 0\n\
            f 1//1 2//2 3//3\n\
            f 1//1 3//3 4//4\n";
        assert_eq!(obj_text(&square()), expected);
    }

    #[test]
    fn snapshot_without_attributes() {
        let m = TriMesh {
            positions: vec![[0.25, -1.0, 2.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            faces: vec![[2, 1, 0]],
            ..TriMesh::default()
        };
        assert_eq!(
            obj_text(&m),
            "# generated by pvfusion: 3 vertices, 1 triangles\n\
             v 0.25 -1 2\nv 1 0 0\nv 0 1 0\nf 3 2 1\n"
        );
    }

    fn load(text: &str) -> tobj::Mesh {
        let opts = tobj::LoadOptions {
            single_index: false,
            triangulate: false,
            ..Default::default()
        };
        let (models, _) = tobj::load_obj_buf(&mut text.as_bytes(), &opts, |_| {
            Err(tobj::LoadError::OpenFileFailed)
        })
        .unwrap();
        assert_eq!(models.len(), 1);
        models.into_iter().next().unwrap().mesh
    }

    #[test]
    fn tobj_reads_back_the_same_mesh() {
        let mut m = square();
        m.positions[3] = [0.1, -1e-7, 12345.679];
        let mesh = load(&obj_text(&m));
        let flat: Vec<f32> = m.positions.iter().flatten().copied().collect();
        assert_eq!(mesh.positions, flat);
        let idx: Vec<u32> = m.faces.iter().flatten().copied().collect();
        assert_eq!(mesh.indices, idx);
        assert_eq!(mesh.normal_indices, idx);
        let nflat: Vec<f32> = m
            .normals
            .as_ref()
            .unwrap()
            .iter()
            .flatten()
            .copied()
            .collect();
        assert_eq!(mesh.normals, nflat);
        let cols = m.colors.as_ref().unwrap();
        assert_eq!(mesh.vertex_color.len(), 12);
        for (got, want) in mesh.vertex_color.iter().zip(cols.iter().flatten()) {
            assert!((got * 255.0 - *want as f32).abs() < 1e-3, "{got} vs {want}");
        }
        // Without normals: plain `f a b c`.
        m.normals = None;
        m.colors = None;
        let mesh = load(&obj_text(&m));
        assert_eq!(mesh.positions, flat);
        assert_eq!(mesh.indices, idx);
        assert!(mesh.normals.is_empty() && mesh.vertex_color.is_empty());
    }

    fn parse(text: &str) -> Result<TriMesh, ObjError> {
        parse_obj(text.as_bytes(), Path::new("m.obj"))
    }

    /// The line and message of a refusal.
    fn refusal(text: &str) -> (usize, String) {
        match parse(text) {
            Err(ObjError::Line { line, msg, .. }) => (line, msg),
            other => panic!("not a line error: {other:?}"),
        }
    }

    const QUAD: &str = "v 0 0 1\nv 1 0 1\nv 0 1 1\nv 1 1 1\n";

    #[test]
    fn a_face_of_fewer_than_three_vertices_is_refused_with_its_line() {
        // tobj dropped `f 1 2` silently, leaving a 4-point cloud (the PLY reader refuses the
        // same polygon).
        let (line, msg) = refusal(&format!("{QUAD}f 1 2 3\nf 1 2\n"));
        assert_eq!(line, 6);
        assert!(msg.contains("face with 2 vertices"), "{msg}");
        let (line, msg) = refusal(&format!("{QUAD}f 4\n"));
        assert_eq!(line, 5);
        assert!(msg.contains("face with 1 vertex;"), "{msg}");
        let e = parse(&format!("{QUAD}f\n")).unwrap_err().to_string();
        assert!(e.starts_with("m.obj: line 5: face with 0 vertices"), "{e}");
    }

    #[test]
    fn bad_indices_and_numbers_carry_their_line() {
        for (text, line, needle) in [
            (
                "f 1 2 5\n",
                5,
                "vertex index 5 out of range (the file defines 4)",
            ),
            ("f 0 1 2\n", 5, "vertex index 0 (OBJ indices start at 1)"),
            ("f -5 1 2\n", 5, "vertex index -5 out of range"),
            (
                "f 1 2 99999999999999999999\n",
                5,
                "invalid vertex index `99999999999999999999`",
            ),
            ("f 1 2 x\n", 5, "face vertex 3: invalid vertex index `x`"),
            (
                "f 1/9 2/9 3/9\nvt 0 0\n",
                5,
                "texture coordinate index 9 out of range",
            ),
            (
                "f 1//2 2//1 3//1\nvn 0 0 1\n",
                5,
                "normal index 2 out of range",
            ),
            ("f 1/1/1/1 2 3\n", 5, "more than v/vt/vn"),
            ("v 1 x 3\n", 5, "vertex coordinate 1: invalid number `x`"),
            (
                "v 1e39 0 1\n",
                5,
                "vertex coordinate 0: invalid number `1e39`",
            ),
            ("v nan 0 1\n", 5, "invalid number `nan`"),
            ("v 0 0\n", 5, "vertex with 2 coordinates"),
            (
                "v 0 0 1 0.5 x 0.5\n",
                5,
                "vertex colour 4: invalid number `x`",
            ),
        ] {
            let (l, msg) = refusal(&format!("{QUAD}{text}"));
            assert_eq!(l, line, "{text:?}: {msg}");
            assert!(msg.contains(needle), "{text:?}: {msg}");
        }
        // A negative index counts back from what is defined at its line.
        let (l, msg) = refusal("v 0 0 1\nf -1 -2 -3\nv 1 0 1\nv 0 1 1\n");
        assert_eq!(l, 2, "{msg}");
        // Invalid UTF-8: the line of the first bad byte.
        let e = parse_obj(b"v 0 0 1\n# \xff\n", Path::new("m.obj")).unwrap_err();
        assert!(e.to_string().contains("line 2: not valid UTF-8"), "{e}");
    }

    #[test]
    fn faces_forward_references_continuations_and_colours() {
        // Fan triangulation of a polygon; every index form; comments; CRLF; unknown keywords,
        // lines and points skipped.
        let m = parse(
            "# c\r\nmtllib x.mtl\no a\ng b\nusemtl m\ns 1\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n\
             vt 0 0\nvn 0 0 1\nf 1/1/1 2//1 3/1 4 # quad\r\nl 1 2\np 3\nzz 1 2 3\n",
        )
        .unwrap();
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(m.positions.len(), 4);
        assert!(m.colors.is_none());
        // A face may refer to vertices defined further down; negative indices count back.
        let m = parse("f 1 2 3\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n").unwrap();
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 1, 2]]);
        // `\` continues a statement; its errors carry the statement's first line.
        let m = parse(&format!("{QUAD}f 1 2 \\\n 3\n")).unwrap();
        assert_eq!(m.faces, vec![[0, 1, 2]]);
        let (l, _) = refusal(&format!("{QUAD}f 1 \\\n 2\n"));
        assert_eq!(l, 5);
        // Colours only when every vertex has one; `w` is ignored.
        let m = parse("v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nf 1 2 3\n").unwrap();
        assert_eq!(m.colors, Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]]));
        let m = parse("v 0 0 0 1 0 0\nv 1 0 0 1\nv 0 1 0\nf 1 2 3\n").unwrap();
        assert!(m.colors.is_none());
        assert_eq!(m.positions[1], [1.0, 0.0, 0.0]);
        // A face-less file is a cloud of its vertices.
        let m = parse(QUAD).unwrap();
        assert_eq!((m.positions.len(), m.faces.len()), (4, 0));
    }

    #[test]
    fn the_reader_agrees_with_tobj_on_the_writers_output() {
        let m = square();
        let text = obj_text(&m);
        let back = parse(&text).unwrap();
        assert_eq!(back.positions, m.positions);
        assert_eq!(back.faces, m.faces);
        let reference = load(&text);
        let flat: Vec<f32> = back.positions.iter().flatten().copied().collect();
        assert_eq!(reference.positions, flat);
        let idx: Vec<u32> = back.faces.iter().flatten().copied().collect();
        assert_eq!(reference.indices, idx);
        // Colours round-trip through the [0, 1] floats.
        assert_eq!(back.colors, m.colors);
    }

    #[test]
    fn non_regular_files_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let e = read_obj(dir.path()).unwrap_err().to_string();
        assert!(e.contains("is a folder, expected a file"), "{e}");
    }

    #[test]
    fn file_writer_and_invalid_meshes() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.obj");
        write_obj_file(&p, &square()).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), obj_text(&square()));
        let mut m = square();
        m.faces.push([0, 4, 1]);
        let e = write_obj(Vec::new(), &m).unwrap_err();
        assert_eq!(e.kind(), std::io::ErrorKind::InvalidInput);
        assert!(e.to_string().contains("face 2"), "{e}");
        let mut m = square();
        m.colors = Some(vec![[0; 3]]);
        assert!(write_obj(Vec::new(), &m)
            .unwrap_err()
            .to_string()
            .contains("1 colours"));
        let mut m = square();
        m.positions[0][2] = f32::INFINITY;
        assert!(write_obj(Vec::new(), &m)
            .unwrap_err()
            .to_string()
            .contains("vertex 0"));
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(64))]

        /// What the writer writes the reader reads back: positions bit for bit (shortest
        /// round-trip decimals), faces, and colours (written as c/255 with 6 decimals).
        #[test]
        fn written_meshes_read_back(
            positions in proptest::collection::vec(
                proptest::array::uniform3(-1e6f32..1e6), 1..30),
            with_colors in proptest::prelude::any::<bool>(),
            seed in proptest::prelude::any::<u64>(),
        ) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let n = positions.len() as u32;
            let faces: Vec<[u32; 3]> = (0..rng.random_range(0..20))
                .map(|_| std::array::from_fn(|_| rng.random_range(0..n)))
                .collect();
            let colors: Vec<[u8; 3]> = (0..n).map(|_| rng.random()).collect();
            let m = TriMesh {
                positions,
                colors: with_colors.then_some(colors),
                faces,
                ..Default::default()
            };
            let back = parse(&obj_text(&m)).unwrap();
            proptest::prop_assert_eq!(back, m);
        }
    }
}
