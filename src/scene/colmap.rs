//! COLMAP sparse models (text and binary `cameras`, `images`, `points3D`) and undistorted workspaces
//! (`images/` + `sparse/`, as `colmap image_undistorter` writes them).
//!
//! COLMAP puts the centre of the top-left pixel at (0.5, 0.5); our cameras put it at (0, 0), so 0.5 is
//! subtracted from the principal point on import and added on export.

use super::{
    check_size_against_intrinsics, range_from_points, Scene, SceneFormat, SparsePoint, View,
};
use crate::camera::{quat_to_rotation, rotation_to_quat, Camera};
use crate::error::{write_atomic, Error, Result};
use nalgebra::{Matrix3, Vector3};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapCamera {
    pub id: u32,
    pub model: String,
    pub width: u64,
    pub height: u64,
    pub params: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub id: u32,
    /// World-to-camera rotation as (w, x, y, z).
    pub qvec: [f64; 4],
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
    /// (x, y, point3D id or -1).
    pub points2d: Vec<(f64, f64, i64)>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapPoint {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    /// (image id, point2D index).
    pub track: Vec<(u32, u32)>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColmapModel {
    pub cameras: BTreeMap<u32, ColmapCamera>,
    pub images: BTreeMap<u32, ColmapImage>,
    pub points: BTreeMap<u64, ColmapPoint>,
}

/// COLMAP's camera models: (id, name, parameter count).
const MODELS: &[(i32, &str, usize)] = &[
    (0, "SIMPLE_PINHOLE", 3),
    (1, "PINHOLE", 4),
    (2, "SIMPLE_RADIAL", 4),
    (3, "RADIAL", 5),
    (4, "OPENCV", 8),
    (5, "OPENCV_FISHEYE", 8),
    (6, "FULL_OPENCV", 12),
    (7, "FOV", 5),
    (8, "SIMPLE_RADIAL_FISHEYE", 4),
    (9, "RADIAL_FISHEYE", 5),
    (10, "THIN_PRISM_FISHEYE", 12),
    (11, "RAD_TAN_THIN_PRISM_FISHEYE", 16),
];

fn model_by_name(name: &str) -> Option<(i32, &'static str, usize)> {
    MODELS.iter().copied().find(|m| m.1 == name)
}

fn model_by_id(id: i32) -> Option<(i32, &'static str, usize)> {
    MODELS.iter().copied().find(|m| m.0 == id)
}

/// The folder holding the sparse model inside a workspace: `sparse/`, `sparse/0/`, or the root itself.
pub fn find_model_dir(root: &Path) -> Option<PathBuf> {
    let has_model = |d: &Path| d.join("cameras.bin").is_file() || d.join("cameras.txt").is_file();
    [
        root.join("sparse"),
        root.join("sparse").join("0"),
        root.to_path_buf(),
    ]
    .into_iter()
    .find(|d| has_model(d))
}

/// Reads a sparse model folder, binary if `cameras.bin` is there, text otherwise.
pub fn read_model(dir: &Path) -> Result<ColmapModel> {
    if dir.join("cameras.bin").is_file() {
        Ok(ColmapModel {
            cameras: read_cameras_bin(&dir.join("cameras.bin"))?,
            images: read_images_bin(&dir.join("images.bin"))?,
            points: read_points_bin(&dir.join("points3D.bin"))?,
        })
    } else {
        Ok(ColmapModel {
            cameras: read_cameras_txt(&dir.join("cameras.txt"))?,
            images: read_images_txt(&dir.join("images.txt"))?,
            points: read_points_txt(&dir.join("points3D.txt"))?,
        })
    }
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// Non-comment, non-empty lines with their 1-based numbers.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn field<T: std::str::FromStr>(
    path: &Path,
    line: usize,
    tok: Option<&str>,
    what: &str,
) -> Result<T> {
    let t = tok.ok_or_else(|| Error::at_line(path, line, format!("missing {what}")))?;
    t.parse()
        .map_err(|_| Error::at_line(path, line, format!("{what}: '{t}' is not a valid value")))
}

fn finite(path: &Path, line: usize, v: f64, what: &str) -> Result<f64> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(Error::at_line(path, line, format!("{what} is not finite")))
    }
}

pub fn read_cameras_txt(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (l, line) in data_lines(&text) {
        let mut it = line.split_whitespace();
        let id: u32 = field(path, l, it.next(), "camera id")?;
        let model: String = field(path, l, it.next(), "camera model")?;
        let width: u64 = field(path, l, it.next(), "width")?;
        let height: u64 = field(path, l, it.next(), "height")?;
        let params = it
            .map(|t| {
                field::<f64>(path, l, Some(t), "camera parameter")
                    .and_then(|v| finite(path, l, v, "camera parameter"))
            })
            .collect::<Result<Vec<_>>>()?;
        let (_, _, n) = model_by_name(&model).ok_or_else(|| {
            Error::at_line(path, l, format!("unknown COLMAP camera model '{model}'"))
        })?;
        if params.len() != n {
            return Err(Error::at_line(
                path,
                l,
                format!("{model} needs {n} parameters, found {}", params.len()),
            ));
        }
        out.insert(
            id,
            ColmapCamera {
                id,
                model,
                width,
                height,
                params,
            },
        );
    }
    Ok(out)
}

pub fn read_images_txt(path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.starts_with('#'));
    // Images take two lines each; the second (points) may be empty, so only skip blank lines before a header.
    while let Some((l, line)) = lines.next() {
        if line.is_empty() {
            continue;
        }
        let mut it = line.split_whitespace();
        let id: u32 = field(path, l, it.next(), "image id")?;
        let mut q = [0.0; 4];
        for (k, v) in q.iter_mut().enumerate() {
            *v = finite(
                path,
                l,
                field(path, l, it.next(), ["QW", "QX", "QY", "QZ"][k])?,
                "quaternion",
            )?;
        }
        let mut t = [0.0; 3];
        for (k, v) in t.iter_mut().enumerate() {
            *v = finite(
                path,
                l,
                field(path, l, it.next(), ["TX", "TY", "TZ"][k])?,
                "translation",
            )?;
        }
        let camera_id: u32 = field(path, l, it.next(), "camera id")?;
        let name: String = it.collect::<Vec<_>>().join(" ");
        if name.is_empty() {
            return Err(Error::at_line(path, l, "missing image name"));
        }
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if norm.is_nan() || norm <= 1e-6 {
            return Err(Error::at_line(
                path,
                l,
                "quaternion has zero length: not a rotation",
            ));
        }
        let mut points2d = Vec::new();
        if let Some((l2, pts)) = lines.next() {
            let toks: Vec<&str> = pts.split_whitespace().collect();
            if !toks.len().is_multiple_of(3) {
                return Err(Error::at_line(
                    path,
                    l2,
                    "POINTS2D line must hold triples X Y POINT3D_ID",
                ));
            }
            for c in toks.chunks(3) {
                points2d.push((
                    field(path, l2, Some(c[0]), "point x")?,
                    field(path, l2, Some(c[1]), "point y")?,
                    field(path, l2, Some(c[2]), "point3D id")?,
                ));
            }
        }
        out.insert(
            id,
            ColmapImage {
                id,
                qvec: q,
                tvec: t,
                camera_id,
                name,
                points2d,
            },
        );
    }
    Ok(out)
}

pub fn read_points_txt(path: &Path) -> Result<BTreeMap<u64, ColmapPoint>> {
    if !path.exists() {
        return Ok(BTreeMap::new());
    }
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (l, line) in data_lines(&text) {
        let mut it = line.split_whitespace();
        let id: u64 = field(path, l, it.next(), "point id")?;
        let mut xyz = [0.0; 3];
        for v in xyz.iter_mut() {
            *v = finite(
                path,
                l,
                field(path, l, it.next(), "coordinate")?,
                "coordinate",
            )?;
        }
        let mut rgb = [0u8; 3];
        for v in rgb.iter_mut() {
            *v = field(path, l, it.next(), "colour")?;
        }
        let error: f64 = field(path, l, it.next(), "error")?;
        let rest: Vec<&str> = it.collect();
        if !rest.len().is_multiple_of(2) {
            return Err(Error::at_line(
                path,
                l,
                "track must hold pairs IMAGE_ID POINT2D_IDX",
            ));
        }
        let track = rest
            .chunks(2)
            .map(|c| {
                Ok((
                    field(path, l, Some(c[0]), "track image id")?,
                    field(path, l, Some(c[1]), "track point index")?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        out.insert(
            id,
            ColmapPoint {
                id,
                xyz,
                rgb,
                error,
                track,
            },
        );
    }
    Ok(out)
}

/// Little-endian binary reader over a whole file, naming the file when it ends early.
struct Bin<'a> {
    path: &'a Path,
    bytes: Vec<u8>,
    pos: usize,
}

impl<'a> Bin<'a> {
    fn open(path: &'a Path) -> Result<Self> {
        Ok(Bin {
            path,
            bytes: std::fs::read(path).map_err(|e| Error::io(path, e))?,
            pos: 0,
        })
    }
    fn take<const N: usize>(&mut self) -> Result<[u8; N]> {
        let end = self.pos + N;
        let s = self.bytes.get(self.pos..end).ok_or_else(|| {
            Error::format(
                self.path,
                format!(
                    "truncated: file ends at byte {} while reading a record",
                    self.bytes.len()
                ),
            )
        })?;
        self.pos = end;
        Ok(s.try_into().expect("slice of N bytes"))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    fn i64(&mut self) -> Result<i64> {
        Ok(i64::from_le_bytes(self.take()?))
    }
    fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.take()?))
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take::<1>()?[0])
    }
    fn f64(&mut self) -> Result<f64> {
        let v = f64::from_le_bytes(self.take()?);
        if v.is_finite() {
            Ok(v)
        } else {
            Err(Error::format(
                self.path,
                format!("non-finite number at byte {}", self.pos - 8),
            ))
        }
    }
    /// A count that must fit in what is left of the file (at least `min_record` bytes per item).
    fn count(&mut self, min_record: usize) -> Result<usize> {
        let n = self.u64()?;
        let left = (self.bytes.len() - self.pos) as u64;
        if n.saturating_mul(min_record as u64) > left {
            return Err(Error::format(
                self.path,
                format!("truncated or corrupt: {n} records cannot fit in {left} bytes"),
            ));
        }
        Ok(n as usize)
    }
    fn cstring(&mut self) -> Result<String> {
        let start = self.pos;
        let end = self.bytes[start..]
            .iter()
            .position(|&b| b == 0)
            .ok_or_else(|| Error::format(self.path, "truncated: unterminated image name"))?;
        self.pos = start + end + 1;
        Ok(String::from_utf8_lossy(&self.bytes[start..start + end]).into_owned())
    }
}

pub fn read_cameras_bin(path: &Path) -> Result<BTreeMap<u32, ColmapCamera>> {
    let mut b = Bin::open(path)?;
    let n = b.count(24)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = b.i32()? as u32;
        let model_id = b.i32()?;
        let (_, name, np) = model_by_id(model_id).ok_or_else(|| {
            Error::format(
                path,
                format!("camera {id}: unknown COLMAP camera model id {model_id}"),
            )
        })?;
        let width = b.u64()?;
        let height = b.u64()?;
        let params = (0..np).map(|_| b.f64()).collect::<Result<Vec<_>>>()?;
        out.insert(
            id,
            ColmapCamera {
                id,
                model: name.to_string(),
                width,
                height,
                params,
            },
        );
    }
    Ok(out)
}

pub fn read_images_bin(path: &Path) -> Result<BTreeMap<u32, ColmapImage>> {
    let mut b = Bin::open(path)?;
    let n = b.count(64)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = b.i32()? as u32;
        let qvec = [b.f64()?, b.f64()?, b.f64()?, b.f64()?];
        let tvec = [b.f64()?, b.f64()?, b.f64()?];
        let camera_id = b.i32()? as u32;
        let name = b.cstring()?;
        let np = b.count(24)?;
        let mut points2d = Vec::with_capacity(np);
        for _ in 0..np {
            points2d.push((b.f64()?, b.f64()?, b.i64()?));
        }
        if qvec.iter().map(|v| v * v).sum::<f64>() < 1e-12 {
            return Err(Error::format(
                path,
                format!("image {id}: quaternion has zero length: not a rotation"),
            ));
        }
        out.insert(
            id,
            ColmapImage {
                id,
                qvec,
                tvec,
                camera_id,
                name,
                points2d,
            },
        );
    }
    Ok(out)
}

pub fn read_points_bin(path: &Path) -> Result<BTreeMap<u64, ColmapPoint>> {
    if !path.exists() {
        return Ok(BTreeMap::new());
    }
    let mut b = Bin::open(path)?;
    let n = b.count(43)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let id = b.u64()?;
        let xyz = [b.f64()?, b.f64()?, b.f64()?];
        let rgb = [b.u8()?, b.u8()?, b.u8()?];
        let error = b.f64()?;
        let nt = b.count(8)?;
        let mut track = Vec::with_capacity(nt);
        for _ in 0..nt {
            track.push((b.i32()? as u32, b.i32()? as u32));
        }
        out.insert(
            id,
            ColmapPoint {
                id,
                xyz,
                rgb,
                error,
                track,
            },
        );
    }
    Ok(out)
}

/// Writes the model as `cameras.txt`, `images.txt`, `points3D.txt` in `dir`.
pub fn write_model_txt(model: &ColmapModel, dir: &Path) -> Result<()> {
    let mut s = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
    for c in model.cameras.values() {
        s += &format!("{} {} {} {}", c.id, c.model, c.width, c.height);
        for p in &c.params {
            s += &format!(" {p}");
        }
        s += "\n";
    }
    write_atomic(&dir.join("cameras.txt"), |w| w.write_all(s.as_bytes()))?;
    let mut s = String::from(
        "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    for im in model.images.values() {
        let q = im.qvec;
        let t = im.tvec;
        s += &format!(
            "{} {} {} {} {} {} {} {} {} {}\n",
            im.id, q[0], q[1], q[2], q[3], t[0], t[1], t[2], im.camera_id, im.name
        );
        let pts: Vec<String> = im
            .points2d
            .iter()
            .map(|(x, y, p)| format!("{x} {y} {p}"))
            .collect();
        s += &pts.join(" ");
        s += "\n";
    }
    write_atomic(&dir.join("images.txt"), |w| w.write_all(s.as_bytes()))?;
    let mut s = String::from("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
    for p in model.points.values() {
        s += &format!(
            "{} {} {} {} {} {} {} {}",
            p.id, p.xyz[0], p.xyz[1], p.xyz[2], p.rgb[0], p.rgb[1], p.rgb[2], p.error
        );
        for (i, k) in &p.track {
            s += &format!(" {i} {k}");
        }
        s += "\n";
    }
    write_atomic(&dir.join("points3D.txt"), |w| w.write_all(s.as_bytes()))
}

/// Writes the model as `cameras.bin`, `images.bin`, `points3D.bin` in `dir`.
pub fn write_model_bin(model: &ColmapModel, dir: &Path) -> Result<()> {
    let mut b = Vec::new();
    b.extend((model.cameras.len() as u64).to_le_bytes());
    for c in model.cameras.values() {
        let (id, _, n) = model_by_name(&c.model).ok_or_else(|| {
            Error::Other(format!("cannot write unknown camera model {}", c.model))
        })?;
        if n != c.params.len() {
            return Err(Error::Other(format!(
                "camera {}: {} needs {n} parameters",
                c.id, c.model
            )));
        }
        b.extend((c.id as i32).to_le_bytes());
        b.extend(id.to_le_bytes());
        b.extend(c.width.to_le_bytes());
        b.extend(c.height.to_le_bytes());
        c.params.iter().for_each(|p| b.extend(p.to_le_bytes()));
    }
    write_atomic(&dir.join("cameras.bin"), |w| w.write_all(&b))?;
    let mut b = Vec::new();
    b.extend((model.images.len() as u64).to_le_bytes());
    for im in model.images.values() {
        b.extend((im.id as i32).to_le_bytes());
        im.qvec
            .iter()
            .chain(im.tvec.iter())
            .for_each(|v| b.extend(v.to_le_bytes()));
        b.extend((im.camera_id as i32).to_le_bytes());
        b.extend(im.name.as_bytes());
        b.push(0);
        b.extend((im.points2d.len() as u64).to_le_bytes());
        for (x, y, p) in &im.points2d {
            b.extend(x.to_le_bytes());
            b.extend(y.to_le_bytes());
            b.extend(p.to_le_bytes());
        }
    }
    write_atomic(&dir.join("images.bin"), |w| w.write_all(&b))?;
    let mut b = Vec::new();
    b.extend((model.points.len() as u64).to_le_bytes());
    for p in model.points.values() {
        b.extend(p.id.to_le_bytes());
        p.xyz.iter().for_each(|v| b.extend(v.to_le_bytes()));
        b.extend(p.rgb);
        b.extend(p.error.to_le_bytes());
        b.extend((p.track.len() as u64).to_le_bytes());
        for (i, k) in &p.track {
            b.extend((*i as i32).to_le_bytes());
            b.extend((*k as i32).to_le_bytes());
        }
    }
    write_atomic(&dir.join("points3D.bin"), |w| w.write_all(&b))
}

/// Intrinsics in our pixel-centre convention from an undistorted COLMAP camera; a model with distortion is refused.
pub fn camera_matrix(cam: &ColmapCamera, model_path: &Path) -> Result<Matrix3<f64>> {
    let p = &cam.params;
    let (fx, fy, cx, cy) = match cam.model.as_str() {
        "SIMPLE_PINHOLE" => (p[0], p[0], p[1], p[2]),
        "PINHOLE" => (p[0], p[1], p[2], p[3]),
        other => {
            return Err(Error::format(
                model_path,
                format!(
                    "camera {} uses the {other} model, which has lens distortion: undistort the images first \
                     (colmap image_undistorter --image_path IMAGES --input_path SPARSE --output_path WORKSPACE) \
                     and give msder the undistorted workspace",
                    cam.id
                ),
            ))
        }
    };
    if fx <= 0.0 || fy <= 0.0 {
        return Err(Error::format(
            model_path,
            format!("camera {}: focal length must be positive", cam.id),
        ));
    }
    Ok(Matrix3::new(
        fx,
        0.0,
        cx - 0.5,
        0.0,
        fy,
        cy - 0.5,
        0.0,
        0.0,
        1.0,
    ))
}

/// Converts a model to views (ordered by image id), sparse points with view-index tracks, and the
/// image-id to view-index map. `images_dir` is where the image files are.
pub fn model_to_views(
    model: &ColmapModel,
    model_dir: &Path,
    images_dir: &Path,
) -> Result<(Vec<View>, Vec<SparsePoint>)> {
    let cams_path = model_dir.join(if model_dir.join("cameras.bin").is_file() {
        "cameras.bin"
    } else {
        "cameras.txt"
    });
    let images_path = model_dir.join(if model_dir.join("images.bin").is_file() {
        "images.bin"
    } else {
        "images.txt"
    });
    let mut index_of = BTreeMap::new();
    let mut views = Vec::with_capacity(model.images.len());
    for (k, im) in model.images.values().enumerate() {
        let cam = model.cameras.get(&im.camera_id).ok_or_else(|| {
            Error::format(
                &images_path,
                format!(
                    "image {} refers to camera {}, which cameras lacks",
                    im.id, im.camera_id
                ),
            )
        })?;
        let kmat = camera_matrix(cam, &cams_path)?;
        let q = im.qvec;
        let r = quat_to_rotation(q[0], q[1], q[2], q[3]);
        let t = Vector3::new(im.tvec[0], im.tvec[1], im.tvec[2]);
        let image_path = images_dir.join(&im.name);
        if !image_path.is_file() {
            return Err(Error::format(
                &image_path,
                format!(
                    "image {} ('{}') of {} is missing",
                    im.id,
                    im.name,
                    images_path.display()
                ),
            ));
        }
        let (w, h) = image::image_dimensions(&image_path)
            .map_err(|e| Error::format(&image_path, format!("cannot read image size: {e}")))?;
        if (w as u64, h as u64) != (cam.width, cam.height) {
            return Err(Error::format(
                &image_path,
                format!(
                    "image size {w}x{h} disagrees with camera {} ({}x{}) in {}",
                    cam.id,
                    cam.width,
                    cam.height,
                    cams_path.display()
                ),
            ));
        }
        let camera = Camera::new(kmat, r, t, w, h);
        check_size_against_intrinsics(&image_path, &camera)?;
        index_of.insert(im.id, k);
        views.push(View {
            name: im.name.clone(),
            image_path,
            camera,
            depth_range: None,
        });
    }
    let points = model
        .points
        .values()
        .map(|p| {
            let mut track: Vec<usize> = p
                .track
                .iter()
                .filter_map(|(id, _)| index_of.get(id).copied())
                .collect();
            track.sort_unstable();
            track.dedup();
            SparsePoint {
                xyz: Vector3::new(p.xyz[0], p.xyz[1], p.xyz[2]),
                rgb: p.rgb,
                error: p.error,
                track,
            }
        })
        .collect();
    Ok((views, points))
}

/// Loads an undistorted COLMAP workspace: the model in `sparse/` (or `sparse/0/`), images in `images/`.
/// Each view's depth range is estimated from the sparse points it sees.
pub fn load_workspace(root: &Path) -> Result<Scene> {
    let model_dir = find_model_dir(root)
        .ok_or_else(|| Error::format(root, "no COLMAP model (sparse/cameras.txt or .bin)"))?;
    let model = read_model(&model_dir)?;
    let images_dir = if root.join("images").is_dir() {
        root.join("images")
    } else {
        root.to_path_buf()
    };
    let (mut views, sparse) = model_to_views(&model, &model_dir, &images_dir)?;
    let mut seen: Vec<Vec<&SparsePoint>> = vec![Vec::new(); views.len()];
    for p in &sparse {
        for &v in &p.track {
            seen[v].push(p);
        }
    }
    for (v, pts) in views.iter_mut().zip(&seen) {
        v.depth_range = range_from_points(&v.camera, pts, 0.1);
        if let Some(r) = &v.depth_range {
            log::info!(
                "{}: depth range {:.4} .. {:.4} from {} sparse points",
                v.name,
                r.min,
                r.max,
                pts.len()
            );
        }
    }
    Ok(Scene {
        root: root.to_path_buf(),
        format: SceneFormat::Colmap,
        views,
        pairs: None,
        sparse: Some(sparse),
    })
}

/// Builds a PINHOLE COLMAP model from cameras (one COLMAP camera per view), with ids starting at `first_id`
/// and spaced by `id_step`, so tests and exports can use non-contiguous ids.
pub fn model_from_cameras(
    cams: &[(String, Camera)],
    points: &[SparsePoint],
    first_id: u32,
    id_step: u32,
) -> ColmapModel {
    let mut model = ColmapModel::default();
    let ids: Vec<u32> = (0..cams.len() as u32)
        .map(|i| first_id + i * id_step)
        .collect();
    for ((name, c), &id) in cams.iter().zip(&ids) {
        model.cameras.insert(
            id,
            ColmapCamera {
                id,
                model: "PINHOLE".into(),
                width: c.width as u64,
                height: c.height as u64,
                params: vec![
                    c.k[(0, 0)],
                    c.k[(1, 1)],
                    c.k[(0, 2)] + 0.5,
                    c.k[(1, 2)] + 0.5,
                ],
            },
        );
        model.images.insert(
            id,
            ColmapImage {
                id,
                qvec: rotation_to_quat(&c.r),
                tvec: [c.t.x, c.t.y, c.t.z],
                camera_id: id,
                name: name.clone(),
                points2d: Vec::new(),
            },
        );
    }
    for (pid, p) in points.iter().enumerate() {
        let mut track = Vec::new();
        for &v in &p.track {
            let id = ids[v];
            let im = model.images.get_mut(&id).expect("image just inserted");
            let (u, vv, _) = cams[v].1.project(&p.xyz).unwrap_or((0.0, 0.0, 0.0));
            track.push((id, im.points2d.len() as u32));
            im.points2d.push((u + 0.5, vv + 0.5, pid as i64 + 1));
        }
        model.points.insert(
            pid as u64 + 1,
            ColmapPoint {
                id: pid as u64 + 1,
                xyz: [p.xyz.x, p.xyz.y, p.xyz.z],
                rgb: p.rgb,
                error: p.error,
                track,
            },
        );
    }
    model
}
