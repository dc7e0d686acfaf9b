//! DTU's MATLAB v5 files (compressed or not, through the matfile crate): `ObsMask%d_10.mat` (ObsMask, BB, Res)
//! and `Plane%d.mat` (P).

use crate::error::{Error, Result};
use matfile::{MatFile, NumericData};
use std::path::Path;

/// The observability mask: a boolean grid of `Res`-sized cells whose corner is BB_min.
#[derive(Clone, Debug)]
pub struct ObsMask {
    /// Column-major (MATLAB) 3D grid.
    pub mask: Vec<bool>,
    pub dims: [usize; 3],
    /// BB rows: min then max corner.
    pub bb: [[f64; 3]; 2],
    pub res: f64,
}

impl ObsMask {
    /// The cell at integer grid coordinates, if inside.
    pub fn get(&self, i: i64, j: i64, k: i64) -> Option<bool> {
        let d = self.dims;
        if i < 0 || j < 0 || k < 0 || i as usize >= d[0] || j as usize >= d[1] || k as usize >= d[2]
        {
            return None;
        }
        Some(self.mask[i as usize + d[0] * (j as usize + d[1] * k as usize)])
    }
}

fn as_f64(data: &NumericData) -> Vec<f64> {
    match data {
        NumericData::Double { real, .. } => real.clone(),
        NumericData::Single { real, .. } => real.iter().map(|&v| v as f64).collect(),
        NumericData::UInt8 { real, .. } => real.iter().map(|&v| v as f64).collect(),
        NumericData::Int8 { real, .. } => real.iter().map(|&v| v as f64).collect(),
        NumericData::UInt16 { real, .. } => real.iter().map(|&v| v as f64).collect(),
        NumericData::Int16 { real, .. } => real.iter().map(|&v| v as f64).collect(),
        NumericData::UInt32 { real, .. } => real.iter().map(|&v| v as f64).collect(),
        NumericData::Int32 { real, .. } => real.iter().map(|&v| v as f64).collect(),
        NumericData::UInt64 { real, .. } => real.iter().map(|&v| v as f64).collect(),
        NumericData::Int64 { real, .. } => real.iter().map(|&v| v as f64).collect(),
    }
}

fn open(path: &Path) -> Result<MatFile> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    // matfile 0.5 multiplies a matrix's dimensions unchecked (parse.rs:617): fuzzing found files whose product
    // overflows, a panic where overflow checks are on. Any panic inside the parser is this file's fault: an error.
    let parsed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        MatFile::parse(std::io::BufReader::new(file))
    }));
    match parsed {
        Ok(r) => r.map_err(|e| Error::format(path, format!("not a readable MATLAB v5 file: {e}"))),
        Err(_) => Err(Error::format(
            path,
            "not a readable MATLAB v5 file: its matrix dimensions are out of range",
        )),
    }
}

fn variable(mat: &MatFile, path: &Path, name: &str) -> Result<(Vec<usize>, Vec<f64>)> {
    let a = mat
        .find_by_name(name)
        .ok_or_else(|| Error::format(path, format!("no variable '{name}'")))?;
    Ok((a.size().clone(), as_f64(a.data())))
}

pub fn read_obs_mask(path: &Path) -> Result<ObsMask> {
    let mat = open(path)?;
    let (size, data) = variable(&mat, path, "ObsMask")?;
    if size.len() != 3 {
        return Err(Error::format(
            path,
            format!("ObsMask must be 3-dimensional, it is {size:?}"),
        ));
    }
    let (bs, bb) = variable(&mat, path, "BB")?;
    if bs != [2, 3] {
        return Err(Error::format(path, format!("BB must be 2x3, it is {bs:?}")));
    }
    let (_, res) = variable(&mat, path, "Res")?;
    let res = *res
        .first()
        .ok_or_else(|| Error::format(path, "Res is empty"))?;
    if !(res > 0.0) {
        return Err(Error::format(path, "Res must be positive"));
    }
    // Column-major 2x3: bb[r + 2 c].
    let bb = [[bb[0], bb[2], bb[4]], [bb[1], bb[3], bb[5]]];
    Ok(ObsMask {
        mask: data.iter().map(|&v| v != 0.0).collect(),
        dims: [size[0], size[1], size[2]],
        bb,
        res,
    })
}

/// The ground plane P (4 numbers): points with P . (x, y, z, 1) > 0 are above it.
pub fn read_plane(path: &Path) -> Result<[f64; 4]> {
    let mat = open(path)?;
    let (_, p) = variable(&mat, path, "P")?;
    if p.len() != 4 {
        return Err(Error::format(
            path,
            format!("P must have 4 numbers, it has {}", p.len()),
        ));
    }
    Ok([p[0], p[1], p[2], p[3]])
}
