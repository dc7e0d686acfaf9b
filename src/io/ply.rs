//! PLY point clouds (and triangle meshes for scoring) through ply-rs-bw.
//! Written as binary little endian with `float x y z`, `float nx ny nz`, `uchar red green blue`
//! and optional float extras, which MeshLab, Open3D and CloudCompare open as they are.

use crate::error::{Error, Result};
use ply_rs_bw::parser::{Parser, Reader};
use ply_rs_bw::ply::{
    DefaultElement, Property, PropertyAccess, PropertyAccessResult, PropertyType,
};
use std::path::Path;

/// A point cloud with optional normals, colours, named per-point float attributes, and triangles.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    pub positions: Vec<[f64; 3]>,
    pub normals: Option<Vec<[f32; 3]>>,
    pub colors: Option<Vec<[u8; 3]>>,
    /// Extra per-point scalar properties (e.g. `views`), written as float.
    pub extras: Vec<(String, Vec<f32>)>,
    /// Triangles (polygons are fanned), present when the file was a mesh.
    pub faces: Vec<[u32; 3]>,
}

impl PointCloud {
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    pub fn from_positions(positions: Vec<[f64; 3]>) -> Self {
        PointCloud {
            positions,
            ..Default::default()
        }
    }

    /// Checks that every attribute has one entry per point and every face index is in range.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let n = self.positions.len();
        if self.normals.as_ref().is_some_and(|v| v.len() != n) {
            return Err("normals count differs from point count".into());
        }
        if self.colors.as_ref().is_some_and(|v| v.len() != n) {
            return Err("colours count differs from point count".into());
        }
        for (name, v) in &self.extras {
            if v.len() != n {
                return Err(format!(
                    "extra property {name} count differs from point count"
                ));
            }
        }
        if self.faces.iter().flatten().any(|&i| i as usize >= n) {
            return Err("face index out of range".into());
        }
        Ok(())
    }

    /// The points of `parts` in order, with the first part's properties (faces are dropped).
    pub fn concat(parts: &[PointCloud]) -> PointCloud {
        let total: usize = parts.iter().map(|c| c.len()).sum();
        let first = parts.first();
        let mut cloud = PointCloud {
            positions: Vec::with_capacity(total),
            normals: first
                .and_then(|c| c.normals.as_ref())
                .map(|_| Vec::with_capacity(total)),
            colors: first
                .and_then(|c| c.colors.as_ref())
                .map(|_| Vec::with_capacity(total)),
            extras: first
                .map(|c| {
                    c.extras
                        .iter()
                        .map(|(n, _)| (n.clone(), Vec::with_capacity(total)))
                        .collect()
                })
                .unwrap_or_default(),
            ..Default::default()
        };
        for c in parts {
            cloud.positions.extend_from_slice(&c.positions);
            if let (Some(all), Some(n)) = (cloud.normals.as_mut(), c.normals.as_ref()) {
                all.extend_from_slice(n);
            }
            if let (Some(all), Some(n)) = (cloud.colors.as_mut(), c.colors.as_ref()) {
                all.extend_from_slice(n);
            }
            for ((_, all), (_, e)) in cloud.extras.iter_mut().zip(&c.extras) {
                all.extend_from_slice(e);
            }
        }
        cloud
    }

    /// Keeps the points whose flag is set (faces are dropped).
    pub fn select(&self, keep: &[bool]) -> PointCloud {
        let pick = |i: usize| keep[i];
        let idx: Vec<usize> = (0..self.len()).filter(|&i| pick(i)).collect();
        PointCloud {
            positions: idx.iter().map(|&i| self.positions[i]).collect(),
            normals: self
                .normals
                .as_ref()
                .map(|v| idx.iter().map(|&i| v[i]).collect()),
            colors: self
                .colors
                .as_ref()
                .map(|v| idx.iter().map(|&i| v[i]).collect()),
            extras: self
                .extras
                .iter()
                .map(|(n, v)| (n.clone(), idx.iter().map(|&i| v[i]).collect()))
                .collect(),
            faces: Vec::new(),
        }
    }
}

#[derive(Default)]
struct Vertex {
    p: [f64; 3],
    n: [f32; 3],
    c: [u8; 3],
    extras: Vec<f32>,
}

fn prop_f64(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

/// Colour components stored as float are taken as 0..1 when they are, as some tools write them.
fn colour_u8(p: &Property) -> Option<u8> {
    match *p {
        Property::Float(_) | Property::Double(_) => {
            let v = prop_f64(p)?;
            Some(
                if v <= 1.0 {
                    (v * 255.0).round()
                } else {
                    v.round()
                }
                .clamp(0.0, 255.0) as u8,
            )
        }
        _ => prop_f64(p).map(|v| v.round().clamp(0.0, 255.0) as u8),
    }
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex::default()
    }

    fn set_property(&mut self, name: &str, p: Property) -> PropertyAccessResult {
        let slot = match name {
            "x" => &mut self.p[0],
            "y" => &mut self.p[1],
            "z" => &mut self.p[2],
            "nx" | "ny" | "nz" => {
                let i = (name.as_bytes()[1] - b'x') as usize;
                self.n[i] = prop_f64(&p).unwrap_or(0.0) as f32;
                return PropertyAccessResult::Set;
            }
            "red" | "r" | "diffuse_red" => {
                self.c[0] = colour_u8(&p).unwrap_or(0);
                return PropertyAccessResult::Set;
            }
            "green" | "g" | "diffuse_green" => {
                self.c[1] = colour_u8(&p).unwrap_or(0);
                return PropertyAccessResult::Set;
            }
            "blue" | "b" | "diffuse_blue" => {
                self.c[2] = colour_u8(&p).unwrap_or(0);
                return PropertyAccessResult::Set;
            }
            "alpha" => return PropertyAccessResult::Ignored,
            _ => {
                if let Some(v) = prop_f64(&p) {
                    self.extras.push(v as f32);
                }
                return PropertyAccessResult::Set;
            }
        };
        *slot = prop_f64(&p).unwrap_or(f64::NAN);
        PropertyAccessResult::Set
    }
}

#[derive(Default)]
struct Face {
    idx: Vec<u32>,
}

impl PropertyAccess for Face {
    fn new() -> Self {
        Face::default()
    }

    fn set_property(&mut self, name: &str, p: Property) -> PropertyAccessResult {
        if name != "vertex_indices" && name != "vertex_index" {
            return PropertyAccessResult::Ignored;
        }
        self.idx = match p {
            Property::ListInt(v) => v.into_iter().map(|i| i.max(0) as u32).collect(),
            Property::ListUInt(v) => v,
            Property::ListUChar(v) => v.into_iter().map(u32::from).collect(),
            Property::ListShort(v) => v.into_iter().map(|i| i.max(0) as u32).collect(),
            Property::ListUShort(v) => v.into_iter().map(u32::from).collect(),
            Property::ListChar(v) => v.into_iter().map(|i| i.max(0) as u32).collect(),
            _ => return PropertyAccessResult::Ignored,
        };
        PropertyAccessResult::Set
    }
}

/// Reads a PLY file (ASCII or binary), with or without normals and colours; faces are kept as triangles.
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut reader = Reader::new(std::io::BufReader::new(file));
    let bad = |e: std::io::Error| Error::format(path, format!("not a readable PLY file: {e}"));
    let vertex_parser = Parser::<Vertex>::new();
    let header = vertex_parser
        .read_header(&mut reader)
        .map_err(|e| bad(e.into()))?;
    check_element_counts(path, &header)?;
    let mut cloud = PointCloud::default();
    let mut have = (false, false, false);
    for (name, def) in header.elements.iter() {
        if name == "vertex" {
            let names: Vec<&str> = def.properties.iter().map(|(n, _)| n.as_str()).collect();
            for axis in ["x", "y", "z"] {
                if !names.contains(&axis) {
                    return Err(Error::format(
                        path,
                        format!("vertex element has no {axis} property"),
                    ));
                }
            }
            have.1 = ["nx", "ny", "nz"].iter().all(|n| names.contains(n));
            have.2 = ["red", "green", "blue"].iter().all(|n| names.contains(n))
                || ["r", "g", "b"].iter().all(|n| names.contains(n))
                || ["diffuse_red", "diffuse_green", "diffuse_blue"]
                    .iter()
                    .all(|n| names.contains(n));
            let known = [
                "x",
                "y",
                "z",
                "nx",
                "ny",
                "nz",
                "red",
                "green",
                "blue",
                "r",
                "g",
                "b",
                "diffuse_red",
                "diffuse_green",
                "diffuse_blue",
                "alpha",
            ];
            let extra_names: Vec<String> = def
                .properties
                .iter()
                .filter(|(n, p)| {
                    !known.contains(&n.as_str()) && matches!(p.data_type, PropertyType::Scalar(_))
                })
                .map(|(n, _)| n.clone())
                .collect();
            let verts = vertex_parser
                .read_payload_for_element(&mut reader, def, &header)
                .map_err(|e| bad(e.into()))?;
            if verts.len() != def.count {
                return Err(Error::format(
                    path,
                    format!("truncated: {} of {} vertices", verts.len(), def.count),
                ));
            }
            let mut extras: Vec<(String, Vec<f32>)> = extra_names
                .iter()
                .map(|n| (n.clone(), Vec::with_capacity(verts.len())))
                .collect();
            cloud.positions.reserve(verts.len());
            let mut normals = Vec::new();
            let mut colors = Vec::new();
            for v in verts {
                if v.p.iter().any(|x| !x.is_finite()) {
                    return Err(Error::format(
                        path,
                        format!(
                            "vertex {} has a non-finite coordinate",
                            cloud.positions.len()
                        ),
                    ));
                }
                cloud.positions.push(v.p);
                if have.1 {
                    normals.push(v.n);
                }
                if have.2 {
                    colors.push(v.c);
                }
                for (k, (_, col)) in extras.iter_mut().enumerate() {
                    col.push(*v.extras.get(k).unwrap_or(&0.0));
                }
            }
            cloud.normals = have.1.then_some(normals);
            cloud.colors = have.2.then_some(colors);
            cloud.extras = extras;
            have.0 = true;
        } else if name == "face" {
            let faces = Parser::<Face>::new()
                .read_payload_for_element(&mut reader, def, &header)
                .map_err(|e| bad(e.into()))?;
            for f in faces {
                for k in 1..f.idx.len().saturating_sub(1) {
                    cloud.faces.push([f.idx[0], f.idx[k], f.idx[k + 1]]);
                }
            }
        } else {
            Parser::<DefaultElement>::new()
                .read_payload_for_element(&mut reader, def, &header)
                .map_err(|e| bad(e.into()))?;
        }
    }
    if !have.0 {
        return Err(Error::format(path, "no vertex element"));
    }
    cloud.validate().map_err(|m| Error::format(path, m))?;
    Ok(cloud)
}

/// Refuses element counts the file cannot hold before anything is read for them: each record takes at least its
/// scalars' and list counts' bytes (binary) or two characters per property (ASCII), and at least one byte. ply-rs-bw
/// caps what it reserves, but it would still loop over an element of no properties claiming 89 billion records
/// (found by fuzzing: an allocation blow-up).
fn check_element_counts(path: &Path, header: &ply_rs_bw::ply::Header) -> Result<()> {
    use ply_rs_bw::ply::{Encoding, ScalarType};
    let size = |t: &ScalarType| match t {
        ScalarType::Char | ScalarType::UChar => 1,
        ScalarType::Short | ScalarType::UShort => 2,
        ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
        ScalarType::Double => 8,
    };
    let file_bytes = std::fs::metadata(path)
        .map_err(|e| Error::io(path, e))?
        .len();
    for (name, def) in header.elements.iter() {
        let record: u64 = match header.encoding {
            Encoding::Ascii => 2 * def.properties.len() as u64,
            _ => def
                .properties
                .iter()
                .map(|(_, p)| match &p.data_type {
                    PropertyType::Scalar(t) => size(t),
                    PropertyType::List(count, _) => size(count),
                })
                .sum(),
        }
        .max(1);
        if (def.count as u64).saturating_mul(record) > file_bytes {
            return Err(Error::format(
                path,
                format!(
                    "element '{name}' claims {} records of at least {record} bytes each, more than the file's {file_bytes} bytes",
                    def.count
                ),
            ));
        }
    }
    Ok(())
}

/// Writes a binary little-endian PLY (atomically). The records are streamed straight from the cloud: ply-rs-bw's
/// writer needs one property-map object per vertex, which for a fused DTU scene (tens of millions of points) costs
/// gigabytes, so this one writer is written here; files are read back with ply-rs-bw (see the tests).
pub fn write_ply(path: &Path, cloud: &PointCloud) -> Result<()> {
    write_ply_parts(path, std::slice::from_ref(cloud))
}

/// Writes the points of `parts`, in order, as one cloud (as `write_ply` of their concatenation, without building
/// it). The parts must have the same properties; the first one's name them (no parts: a cloud of positions only).
pub fn write_ply_parts(path: &Path, parts: &[PointCloud]) -> Result<()> {
    use rayon::prelude::*;
    let empty = PointCloud::default();
    let layout = PlyLayout::of(parts.first().unwrap_or(&empty));
    for part in parts {
        layout.check(path, part)?;
    }
    let mut stream = PlyStream::create(path, layout)?;
    // Records are encoded in parallel, a batch of chunks at a time (bounded memory), then written in order. The
    // batch's buffers are reused: fresh ones would fault in (and zero) the whole file's size in new pages.
    const CHUNK: usize = 1 << 15;
    const BATCH: usize = 64;
    let largest = parts.iter().map(|p| p.len()).max().unwrap_or(0);
    let mut bufs: Vec<Vec<u8>> = vec![Vec::new(); BATCH.min(largest.div_ceil(CHUNK))];
    for cloud in parts {
        let n = cloud.len();
        let mut start = 0;
        while start < n {
            let end = (start + CHUNK * BATCH).min(n);
            let used = (end - start).div_ceil(CHUNK);
            let layout = &stream.layout;
            bufs[..used]
                .par_iter_mut()
                .enumerate()
                .for_each(|(j, buf)| {
                    let s = start + j * CHUNK;
                    buf.clear();
                    layout.encode(cloud, s..(s + CHUNK).min(end), buf)
                });
            for (j, c) in bufs[..used].iter().enumerate() {
                let s = start + j * CHUNK;
                stream.write_records(c, (s + CHUNK).min(end) - s)?;
            }
            start = end;
        }
    }
    stream.finish().map(|_| ())
}

/// The vertex properties of a PLY that msder writes: positions, then normals, colours and float extras as present.
#[derive(Clone, Debug, PartialEq)]
pub struct PlyLayout {
    pub normals: bool,
    pub colors: bool,
    pub extras: Vec<String>,
}

impl PlyLayout {
    pub fn of(cloud: &PointCloud) -> Self {
        PlyLayout {
            normals: cloud.normals.is_some(),
            colors: cloud.colors.is_some(),
            extras: cloud.extras.iter().map(|(n, _)| n.clone()).collect(),
        }
    }

    /// Refuses a cloud that is invalid or has other properties than this layout.
    pub fn check(&self, path: &Path, cloud: &PointCloud) -> Result<()> {
        cloud
            .validate()
            .map_err(|m| Error::Other(format!("{}: refusing to write: {m}", path.display())))?;
        if PlyLayout::of(cloud) != *self {
            return Err(Error::Other(format!(
                "{}: refusing to write: the parts of the cloud have different properties",
                path.display()
            )));
        }
        Ok(())
    }

    /// Bytes per vertex record.
    pub fn record_bytes(&self) -> usize {
        12 + 12 * self.normals as usize + 3 * self.colors as usize + 4 * self.extras.len()
    }

    /// The header for `n` vertices. Its length does not depend on `n` (the comment line is padded to the widest
    /// count), so a streamed file can write it first and rewrite it with the final count.
    fn header(&self, path: &Path, n: usize) -> Result<String> {
        let count = n.to_string();
        let pad = " ".repeat(usize::MAX.to_string().len() - count.len());
        let mut header = format!(
            "ply\nformat binary_little_endian 1.0\ncomment written by msder{pad}\nelement vertex {count}\n"
        );
        header += "property float x\nproperty float y\nproperty float z\n";
        if self.normals {
            header += "property float nx\nproperty float ny\nproperty float nz\n";
        }
        if self.colors {
            header += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
        }
        for name in &self.extras {
            if name.is_empty() || name.contains(char::is_whitespace) {
                return Err(Error::Other(format!(
                    "{}: property name {name:?} is not a PLY word",
                    path.display()
                )));
            }
            header += &format!("property float {name}\n");
        }
        header += "end_header\n";
        Ok(header)
    }

    /// Appends the records of `cloud[range]` (which must have this layout) to `buf`.
    pub fn encode(&self, cloud: &PointCloud, range: std::ops::Range<usize>, buf: &mut Vec<u8>) {
        let size = self.record_bytes();
        let start = buf.len();
        buf.resize(start + range.len() * size, 0);
        let out = &mut buf[start..];
        // Each field is copied into its place in the record (one bounds check per record, not per field).
        let put = |rec: &mut [u8], at: &mut usize, bytes: &[u8]| {
            rec[*at..*at + bytes.len()].copy_from_slice(bytes);
            *at += bytes.len();
        };
        for (rec, i) in out.chunks_exact_mut(size).zip(range) {
            let mut at = 0;
            let p = cloud.positions[i];
            let xyz = [p[0] as f32, p[1] as f32, p[2] as f32];
            for v in xyz {
                put(rec, &mut at, &v.to_le_bytes());
            }
            if let Some(n) = &cloud.normals {
                for v in n[i] {
                    put(rec, &mut at, &v.to_le_bytes());
                }
            }
            if let Some(c) = &cloud.colors {
                put(rec, &mut at, &c[i]);
            }
            for (_, e) in &cloud.extras {
                put(rec, &mut at, &e[i].to_le_bytes());
            }
        }
    }
}

/// A binary PLY written record by record (fusion writes each view's points as soon as they are ready): the header
/// goes first with a placeholder count and is rewritten by `finish`, which then renames the temporary file over
/// the target. Dropped unfinished (an error on the way), it removes the temporary file and leaves the target alone.
///
/// Where the filesystem takes it (Linux, not tmpfs), the records go to the disk with direct I/O from an aligned
/// staging buffer: a fused 49-view 1600x1200 scene is 2 GB, and copying it into the page cache cost 3-4 s of kernel
/// time on the fusion's own cores (the disk's writes run beside the computation instead). The last partial block
/// and the header go through the page cache.
pub struct PlyStream {
    path: std::path::PathBuf,
    tmp: std::path::PathBuf,
    file: Option<std::fs::File>,
    /// The same file opened for direct I/O, while that works.
    direct: Option<std::fs::File>,
    /// Staging buffer: `STAGE` bytes from `stage_at` (aligned to `ALIGN`), of which `staged` are filled.
    stage: Vec<u8>,
    stage_at: usize,
    staged: usize,
    /// File offset of the staging buffer's first byte.
    offset: u64,
    pub layout: PlyLayout,
    points: usize,
    /// Bytes written through the page cache that were already handed to the kernel's writeback
    /// (`sync_file_range`), so `finish`'s fsync has little left.
    flushed: u64,
}

/// Direct I/O wants buffer addresses, lengths and file offsets in multiples of the disk's block size.
const ALIGN: usize = 4096;
const STAGE: usize = 16 << 20;

impl PlyStream {
    pub fn create(path: &Path, layout: PlyLayout) -> Result<Self> {
        Self::create_with(path, layout, true)
    }

    /// `try_direct = false` writes through the page cache only (what happens where direct I/O is refused).
    fn create_with(path: &Path, layout: PlyLayout, try_direct: bool) -> Result<Self> {
        let header = layout.header(path, 0)?;
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
            }
        }
        let tmp = crate::error::temp_sibling(path)?;
        crate::error::track_temporary(&tmp, true);
        let file = std::fs::File::create(&tmp).map_err(|e| {
            crate::error::track_temporary(&tmp, false);
            Error::io(path, e)
        })?;
        #[cfg(target_os = "linux")]
        let direct = try_direct
            .then(|| {
                use std::os::unix::fs::OpenOptionsExt;
                std::fs::OpenOptions::new()
                    .write(true)
                    .custom_flags(libc::O_DIRECT)
                    .open(&tmp)
                    .ok()
            })
            .flatten();
        #[cfg(not(target_os = "linux"))]
        let direct = {
            let _ = try_direct;
            None
        };
        let stage = vec![0u8; if direct.is_some() { STAGE + ALIGN } else { 0 }];
        let stage_at = stage.as_ptr().align_offset(ALIGN).min(stage.len());
        let mut stream = PlyStream {
            path: path.to_path_buf(),
            tmp,
            file: Some(file),
            direct,
            stage,
            stage_at,
            staged: 0,
            offset: 0,
            layout,
            points: 0,
            flushed: 0,
        };
        stream.append(header.as_bytes())?;
        Ok(stream)
    }

    /// Appends `n` records encoded by `self.layout.encode`.
    pub fn write_records(&mut self, bytes: &[u8], n: usize) -> Result<()> {
        debug_assert_eq!(bytes.len(), n * self.layout.record_bytes());
        self.append(bytes)?;
        self.points += n;
        Ok(())
    }

    fn append(&mut self, mut bytes: &[u8]) -> Result<()> {
        if self.direct.is_none() {
            return self.write_buffered(bytes);
        }
        while !bytes.is_empty() {
            let k = (STAGE - self.staged).min(bytes.len());
            let at = self.stage_at + self.staged;
            self.stage[at..at + k].copy_from_slice(&bytes[..k]);
            self.staged += k;
            bytes = &bytes[k..];
            if self.staged == STAGE {
                self.flush_direct()?;
            }
            if self.direct.is_none() {
                // Direct I/O was refused on the way: the rest goes through the page cache.
                return self.write_buffered(bytes);
            }
        }
        Ok(())
    }

    /// Writes the staged whole blocks with direct I/O and keeps the partial last block staged. If the filesystem
    /// refuses, writes everything staged through the page cache and stays there.
    fn flush_direct(&mut self) -> Result<()> {
        use std::os::unix::fs::FileExt;
        let whole = self.staged / ALIGN * ALIGN;
        let direct = self.direct.as_ref().expect("direct I/O is on");
        let staged = &self.stage[self.stage_at..self.stage_at + whole];
        match direct.write_all_at(staged, self.offset) {
            Ok(()) => {
                self.offset += whole as u64;
                let end = self.stage_at + self.staged;
                self.stage
                    .copy_within(self.stage_at + whole..end, self.stage_at);
                self.staged -= whole;
                Ok(())
            }
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => {
                self.direct = None;
                let staged = std::mem::take(&mut self.stage);
                let result =
                    self.write_buffered(&staged[self.stage_at..self.stage_at + self.staged]);
                self.staged = 0;
                result
            }
            Err(e) => Err(Error::io(&self.path, e)),
        }
    }

    fn write_buffered(&mut self, bytes: &[u8]) -> Result<()> {
        use std::os::unix::fs::FileExt;
        let file = self
            .file
            .as_ref()
            .expect("an unfinished stream has its file");
        file.write_all_at(bytes, self.offset)
            .map_err(|e| Error::io(&self.path, e))?;
        self.offset += bytes.len() as u64;
        // Start the disk writes of every 64 MB written, so they run beside the computation instead of in the
        // final fsync.
        #[cfg(target_os = "linux")]
        if self.offset - self.flushed >= 64 << 20 {
            use std::os::fd::AsRawFd;
            // SAFETY: a plain system call on our own open file; a failure only means less overlap.
            unsafe {
                libc::sync_file_range(
                    file.as_raw_fd(),
                    self.flushed as i64,
                    (self.offset - self.flushed) as i64,
                    libc::SYNC_FILE_RANGE_WRITE,
                );
            }
            self.flushed = self.offset;
        }
        Ok(())
    }

    /// Writes what is staged and the final header, syncs the file and renames it over the target. Returns the
    /// number of points.
    pub fn finish(mut self) -> Result<usize> {
        use std::os::unix::fs::FileExt;
        let header = self.layout.header(&self.path, self.points)?;
        if self.direct.is_some() {
            self.flush_direct()?;
        }
        // The partial last block (direct I/O only writes whole ones) and the header through the page cache.
        let tail = std::mem::take(&mut self.stage);
        let tail = tail
            .get(self.stage_at..self.stage_at + self.staged)
            .unwrap_or(&[]);
        self.direct = None;
        self.write_buffered(tail)?;
        let file = self.file.take().expect("an unfinished stream has its file");
        let result = (|| {
            file.write_all_at(header.as_bytes(), 0)?;
            file.sync_all()?;
            drop(file);
            std::fs::rename(&self.tmp, &self.path)
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        crate::error::track_temporary(&self.tmp, false);
        result.map_err(|e| Error::io(&self.path, e))?;
        Ok(self.points)
    }
}

impl Drop for PlyStream {
    fn drop(&mut self) {
        if self.file.take().is_some() {
            self.direct = None;
            let _ = std::fs::remove_file(&self.tmp);
            crate::error::track_temporary(&self.tmp, false);
        }
    }
}

/// Merges binary PLY parts that msder's fusion wrote with one layout (`msder fuse --views a..b` each) into one
/// file, their records one after another in the order given: for parts of consecutive view ranges in view order,
/// the same bytes as one unsplit fusion (whose records are written view by view).
pub fn merge_ply_parts(parts: &[std::path::PathBuf], out: &Path) -> Result<usize> {
    const MARK: &str = "comment written by msder";
    let mut headers: Vec<(std::path::PathBuf, String, usize, usize)> = Vec::new();
    let mut total = 0usize;
    for p in parts {
        let mut f = std::fs::File::open(p).map_err(|e| Error::io(p, e))?;
        let mut head = vec![0u8; 4096];
        let n = std::io::Read::read(&mut f, &mut head).map_err(|e| Error::io(p, e))?;
        let text = String::from_utf8_lossy(&head[..n]).to_string();
        let end = text
            .find("end_header\n")
            .map(|i| i + "end_header\n".len())
            .filter(|_| {
                text.starts_with("ply\nformat binary_little_endian 1.0\n") && text.contains(MARK)
            })
            .ok_or_else(|| Error::format(p, "not a binary PLY part written by msder's fusion"))?;
        let header = &text[..end];
        let count: usize = header
            .lines()
            .find_map(|l| l.strip_prefix("element vertex "))
            .and_then(|c| c.trim().parse().ok())
            .ok_or_else(|| Error::format(p, "no vertex count in the header"))?;
        let record: usize = header
            .lines()
            .filter_map(|l| l.strip_prefix("property "))
            .map(|l| if l.starts_with("uchar ") { 1 } else { 4 })
            .sum();
        let len = std::fs::metadata(p).map_err(|e| Error::io(p, e))?.len() as usize;
        if len != end + count * record {
            return Err(Error::format(
                p,
                format!("{count} points of {record} bytes after the header, but the file has {} bytes after it (truncated?)", len.saturating_sub(end)),
            ));
        }
        // The layout: the header without its count line.
        let layout: Vec<&str> = header
            .lines()
            .filter(|l| !l.starts_with("element vertex ") && !l.starts_with(MARK))
            .collect();
        if let Some((first, first_layout, _, _)) = headers.first() {
            if *first_layout != layout.join("\n") {
                return Err(Error::format(
                    p,
                    format!("its properties differ from those of {}", first.display()),
                ));
            }
        }
        headers.push((p.clone(), layout.join("\n"), end, count));
        total += count;
    }
    let Some((first, _, first_end, _)) = headers.first() else {
        return Err(Error::Other("no PLY parts to merge".into()));
    };
    // The first part's header with the total count, padded to the same width as the writer pads it.
    let text = {
        let mut f = std::fs::File::open(first).map_err(|e| Error::io(first, e))?;
        let mut head = vec![0u8; *first_end];
        std::io::Read::read_exact(&mut f, &mut head).map_err(|e| Error::io(first, e))?;
        String::from_utf8_lossy(&head).to_string()
    };
    let count = total.to_string();
    let pad = " ".repeat(usize::MAX.to_string().len().saturating_sub(count.len()));
    let mut header = String::new();
    for line in text.lines() {
        if line.starts_with(MARK) {
            header += &format!("{MARK}{pad}\n");
        } else if line.starts_with("element vertex ") {
            header += &format!("element vertex {count}\n");
        } else {
            header += line;
            header += "\n";
        }
    }
    crate::error::write_atomic(out, |w| {
        std::io::Write::write_all(w, header.as_bytes())?;
        for (p, _, end, _) in &headers {
            let mut f = std::fs::File::open(p)?;
            std::io::Seek::seek(&mut f, std::io::SeekFrom::Start(*end as u64))?;
            std::io::copy(&mut f, w)?;
        }
        Ok(())
    })?;
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            positions: vec![[0.0, 1.0, 2.0], [-3.5, 4.25, 1e3]],
            normals: Some(vec![[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
            colors: Some(vec![[255, 0, 10], [1, 2, 3]]),
            extras: vec![("views".into(), vec![3.0, 5.0])],
            faces: vec![],
        }
    }

    #[test]
    fn parts_write_the_same_bytes_as_their_concatenation() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (sample(), sample());
        let mut joined = sample();
        joined.positions.extend(&b.positions);
        joined
            .normals
            .as_mut()
            .unwrap()
            .extend(b.normals.as_ref().unwrap());
        joined
            .colors
            .as_mut()
            .unwrap()
            .extend(b.colors.as_ref().unwrap());
        joined.extras[0].1.extend(&b.extras[0].1);
        let (p1, p2) = (dir.path().join("parts.ply"), dir.path().join("one.ply"));
        write_ply_parts(&p1, &[a, b]).unwrap();
        write_ply(&p2, &joined).unwrap();
        assert_eq!(std::fs::read(&p1).unwrap(), std::fs::read(&p2).unwrap());
        let mut other = sample();
        other.colors = None;
        let err = write_ply_parts(&dir.path().join("bad.ply"), &[sample(), other]).unwrap_err();
        assert!(err.to_string().contains("different properties"), "{err}");
        assert!(!dir.path().join("bad.ply").exists());
    }

    /// A cloud larger than the staging buffer (several direct writes and a partial last block): the file is the
    /// header and the records, byte for byte, and reads back.
    #[test]
    fn large_streams_write_every_record() {
        let n = 700_001;
        let cloud = PointCloud {
            positions: (0..n).map(|i| [i as f64, -(i as f64), 0.5]).collect(),
            normals: Some((0..n).map(|i| [0.0, (i % 7) as f32, 1.0]).collect()),
            colors: Some(
                (0..n)
                    .map(|i| [(i % 251) as u8, 7, (i % 13) as u8])
                    .collect(),
            ),
            extras: vec![("views".into(), (0..n).map(|i| (i % 11) as f32).collect())],
            faces: vec![],
        };
        let layout = PlyLayout::of(&cloud);
        let mut records = Vec::new();
        layout.encode(&cloud, 0..n, &mut records);
        assert!(
            records.len() > STAGE,
            "the test must cross the staging buffer"
        );
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("large.ply");
        let mut stream = PlyStream::create(&p, layout.clone()).unwrap();
        // In uneven pieces, as fusion hands over its views.
        let mut at = 0;
        for piece in [1usize, 99_999, 300_000, 1, 300_000] {
            let (a, b) = (
                at * layout.record_bytes(),
                (at + piece) * layout.record_bytes(),
            );
            stream.write_records(&records[a..b], piece).unwrap();
            at += piece;
        }
        assert_eq!(at, n);
        assert_eq!(stream.finish().unwrap(), n);
        let bytes = std::fs::read(&p).unwrap();
        let header = layout.header(&p, n).unwrap();
        assert_eq!(&bytes[..header.len()], header.as_bytes());
        assert!(bytes[header.len()..] == records[..], "records differ");
        assert_eq!(read_ply(&p).unwrap(), cloud);
        let left = std::fs::read_dir(dir.path()).unwrap().count();
        assert_eq!(left, 1, "only the PLY is left");
        // Through the page cache (where direct I/O is refused): the same bytes.
        let q = dir.path().join("buffered.ply");
        let mut stream = PlyStream::create_with(&q, layout.clone(), false).unwrap();
        stream.write_records(&records, n).unwrap();
        assert_eq!(stream.finish().unwrap(), n);
        assert!(
            std::fs::read(&q).unwrap() == bytes,
            "buffered output differs"
        );
    }

    #[test]
    fn binary_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.ply");
        write_ply(&p, &sample()).unwrap();
        let head = std::fs::read(&p).unwrap();
        let text = String::from_utf8_lossy(&head[..400.min(head.len())]).to_string();
        assert!(text.contains("format binary_little_endian 1.0"), "{text}");
        assert!(text.contains("property uchar red"), "{text}");
        assert_eq!(read_ply(&p).unwrap(), sample());
    }

    #[test]
    fn ascii_mesh_without_attributes() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.ply");
        std::fs::write(
            &p,
            "ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\nproperty double z\n\
             element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
        )
        .unwrap();
        let c = read_ply(&p).unwrap();
        assert_eq!(c.len(), 4);
        assert!(c.normals.is_none() && c.colors.is_none());
        assert_eq!(c.faces, vec![[0, 1, 2], [0, 2, 3]]);
    }

    #[test]
    fn truncated_binary_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.ply");
        write_ply(&p, &sample()).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 5]).unwrap();
        let err = read_ply(&p).unwrap_err().to_string();
        assert!(err.contains("t.ply"), "{err}");
    }
}
