//! Triangle meshes from the user's files: OBJ (tobj), STL (stl_io) and PLY (ply-rs-bw), ASCII or
//! binary as each format allows. Polygons become triangle fans; several OBJ objects become one mesh.
//! Only positions are read: the generator draws its own materials.

use std::path::Path;

/// A triangle soup with shared vertices, in the file's own frame and units.
#[derive(Clone, Debug, PartialEq)]
pub struct RawMesh {
    /// Vertex positions.
    pub vertices: Vec<[f64; 3]>,
    /// Triangles as vertex indices (counter-clockwise seen from outside when the file is).
    pub triangles: Vec<[u32; 3]>,
}

/// The mesh formats [`read_mesh`] knows, by file extension.
pub const FORMATS: &str = "OBJ, STL or PLY";

/// Reads the mesh at `path` by its extension. The error says what is wrong without the path (the
/// caller names the file).
pub fn read_mesh(path: &Path) -> Result<RawMesh, String> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let mesh = match extension.as_str() {
        "obj" => read_obj(path)?,
        "stl" => read_stl(path)?,
        "ply" => read_ply(path)?,
        other => {
            return Err(format!(
                "unknown mesh format '.{other}' (expected {FORMATS})"
            ));
        }
    };
    check(&mesh)?;
    Ok(mesh)
}

/// At least one triangle, every index in range, every coordinate finite.
fn check(mesh: &RawMesh) -> Result<(), String> {
    if mesh.triangles.is_empty() {
        return Err("the mesh has no triangles".to_string());
    }
    let n = mesh.vertices.len();
    if let Some(t) = mesh
        .triangles
        .iter()
        .find(|t| t.iter().any(|&i| i as usize >= n))
    {
        return Err(format!(
            "a triangle {t:?} refers to a vertex beyond the {n} vertices"
        ));
    }
    if let Some(v) = mesh
        .vertices
        .iter()
        .find(|v| v.iter().any(|c| !c.is_finite()))
    {
        return Err(format!("a vertex is not finite: {v:?}"));
    }
    Ok(())
}

fn read_obj(path: &Path) -> Result<RawMesh, String> {
    let options = tobj::LoadOptions {
        triangulate: true,
        ignore_points: true,
        ignore_lines: true,
        ..Default::default()
    };
    // Materials (.mtl) are not needed: their result is ignored.
    let (models, _materials) = tobj::load_obj(path, &options).map_err(|e| format!("OBJ: {e}"))?;
    let mut mesh = RawMesh {
        vertices: Vec::new(),
        triangles: Vec::new(),
    };
    for model in models {
        let offset = mesh.vertices.len() as u32;
        mesh.vertices.extend(
            model
                .mesh
                .positions
                .chunks_exact(3)
                .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]),
        );
        mesh.triangles.extend(
            model
                .mesh
                .indices
                .chunks_exact(3)
                .map(|t| [t[0] + offset, t[1] + offset, t[2] + offset]),
        );
    }
    Ok(mesh)
}

fn read_stl(path: &Path) -> Result<RawMesh, String> {
    let mut file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let stl = stl_io::read_stl(&mut file).map_err(|e| format!("STL: {e}"))?;
    Ok(RawMesh {
        vertices: stl
            .vertices
            .iter()
            .map(|v| [f64::from(v[0]), f64::from(v[1]), f64::from(v[2])])
            .collect(),
        triangles: stl
            .faces
            .iter()
            .map(|f| f.vertices.map(|i| i as u32))
            .collect(),
    })
}

fn read_ply(path: &Path) -> Result<RawMesh, String> {
    use ply_rs_bw::ply::Property;
    let file = std::fs::File::open(path).map_err(|e| e.to_string())?;
    let mut reader = std::io::BufReader::new(file);
    let parser = ply_rs_bw::parser::Parser::<ply_rs_bw::ply::DefaultElement>::new();
    let ply = parser
        .read_ply(&mut reader)
        .map_err(|e| format!("PLY: {e}"))?;
    let scalar = |p: &Property| -> Option<f64> {
        match *p {
            Property::Float(v) => Some(f64::from(v)),
            Property::Double(v) => Some(v),
            Property::Char(v) => Some(f64::from(v)),
            Property::UChar(v) => Some(f64::from(v)),
            Property::Short(v) => Some(f64::from(v)),
            Property::UShort(v) => Some(f64::from(v)),
            Property::Int(v) => Some(f64::from(v)),
            Property::UInt(v) => Some(f64::from(v)),
            _ => None,
        }
    };
    let vertices = ply
        .payload
        .get("vertex")
        .ok_or("PLY: no `vertex` element")?
        .iter()
        .map(|v| {
            let mut p = [0.0; 3];
            for (c, key) in p.iter_mut().zip(["x", "y", "z"]) {
                *c = v
                    .get(key)
                    .and_then(scalar)
                    .ok_or_else(|| format!("PLY: a vertex has no numeric `{key}`"))?;
            }
            Ok(p)
        })
        .collect::<Result<Vec<_>, String>>()?;
    let mut triangles = Vec::new();
    for face in ply.payload.get("face").ok_or("PLY: no `face` element")? {
        let list = face
            .get("vertex_indices")
            .or_else(|| face.get("vertex_index"))
            .ok_or("PLY: a face has no `vertex_indices` list")?;
        let indices: Vec<u32> = match list {
            Property::ListInt(l) => l.iter().map(|&i| i.max(0) as u32).collect(),
            Property::ListUInt(l) => l.clone(),
            Property::ListShort(l) => l.iter().map(|&i| i.max(0) as u32).collect(),
            Property::ListUShort(l) => l.iter().map(|&i| u32::from(i)).collect(),
            Property::ListChar(l) => l.iter().map(|&i| i.max(0) as u32).collect(),
            Property::ListUChar(l) => l.iter().map(|&i| u32::from(i)).collect(),
            _ => return Err("PLY: `vertex_indices` is not an integer list".to_string()),
        };
        // A polygon as a fan around its first vertex.
        for k in 1..indices.len().saturating_sub(1) {
            triangles.push([indices[0], indices[k], indices[k + 1]]);
        }
    }
    Ok(RawMesh {
        vertices,
        triangles,
    })
}

/// `mesh` as an ASCII PLY file (BOP's model format), coordinates multiplied by `scale`.
pub fn ply_text(vertices: &[[f32; 3]], triangles: &[[u32; 3]], scale: f32) -> String {
    let mut out = String::new();
    out.push_str("ply\nformat ascii 1.0\ncomment detr-pose generate\n");
    out.push_str(&format!("element vertex {}\n", vertices.len()));
    out.push_str("property float x\nproperty float y\nproperty float z\n");
    out.push_str(&format!("element face {}\n", triangles.len()));
    out.push_str("property list uchar int vertex_indices\nend_header\n");
    for v in vertices {
        out.push_str(&format!(
            "{} {} {}\n",
            v[0] * scale,
            v[1] * scale,
            v[2] * scale
        ));
    }
    for t in triangles {
        out.push_str(&format!("3 {} {} {}\n", t[0], t[1], t[2]));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit tetrahedron in each format reads back as the same four vertices and four triangles.
    #[test]
    fn the_three_formats_read_the_same_tetrahedron() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let vertices = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
        ];
        let triangles = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
        let obj = dir.path().join("t.obj");
        let mut text = String::new();
        for v in &vertices {
            text.push_str(&format!("v {} {} {}\n", v[0], v[1], v[2]));
        }
        for t in &triangles {
            text.push_str(&format!("f {} {} {}\n", t[0] + 1, t[1] + 1, t[2] + 1));
        }
        std::fs::write(&obj, text).expect("write");
        let ply = dir.path().join("t.ply");
        std::fs::write(&ply, ply_text(&vertices, &triangles, 1.0)).expect("write");
        let stl = dir.path().join("t.stl");
        let mut file = std::fs::File::create(&stl).expect("create");
        let soup: Vec<stl_io::Triangle> = triangles
            .iter()
            .map(|t| stl_io::Triangle {
                normal: stl_io::Normal::new([0.0, 0.0, 0.0]),
                vertices: t.map(|i| stl_io::Vertex::new(vertices[i as usize])),
            })
            .collect();
        stl_io::write_stl(&mut file, soup.iter()).expect("write");
        drop(file);
        for path in [&obj, &ply, &stl] {
            let mesh = read_mesh(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            assert_eq!(mesh.vertices.len(), 4, "{}", path.display());
            assert_eq!(mesh.triangles.len(), 4, "{}", path.display());
            // The same triangles, as sets of positions.
            let mut got: Vec<Vec<[i64; 3]>> = mesh
                .triangles
                .iter()
                .map(|t| {
                    let mut corners: Vec<[i64; 3]> = t
                        .iter()
                        .map(|&i| mesh.vertices[i as usize].map(|c| c.round() as i64))
                        .collect();
                    corners.sort();
                    corners
                })
                .collect();
            got.sort();
            let mut want: Vec<Vec<[i64; 3]>> = triangles
                .iter()
                .map(|t| {
                    let mut corners: Vec<[i64; 3]> = t
                        .iter()
                        .map(|&i| vertices[i as usize].map(|c: f32| c as i64))
                        .collect();
                    corners.sort();
                    corners
                })
                .collect();
            want.sort();
            assert_eq!(got, want, "{}", path.display());
        }
    }

    #[test]
    fn bad_files_are_refused_with_the_problem() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let gltf = dir.path().join("part.gltf");
        std::fs::write(&gltf, "{}").expect("write");
        let error = read_mesh(&gltf).expect_err("unknown format");
        assert!(
            error.contains("'.gltf'") && error.contains(FORMATS),
            "{error}"
        );
        let empty = dir.path().join("empty.obj");
        std::fs::write(&empty, "v 0 0 0\n").expect("write");
        assert!(
            read_mesh(&empty)
                .expect_err("no faces")
                .contains("no triangles")
        );
        let broken = dir.path().join("broken.ply");
        std::fs::write(&broken, "ply\nformat ascii 1.0\nelement vertex 1\n").expect("write");
        assert!(read_mesh(&broken).expect_err("broken").starts_with("PLY"));
    }
}
