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
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    check_data_elements(&bytes)
        .map_err(|why| Error::format(path, format!("not a readable MATLAB v5 file: {why}")))?;
    // matfile 0.5 multiplies a matrix's dimensions unchecked (parse.rs:617); the check above refuses those files
    // first. Any other panic inside the parser is this file's fault too: an error, not a crash.
    let parsed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        MatFile::parse(bytes.as_slice())
    }));
    match parsed {
        Ok(r) => r.map_err(|e| Error::format(path, format!("not a readable MATLAB v5 file: {e}"))),
        Err(_) => Err(Error::format(
            path,
            "not a readable MATLAB v5 file: its parser failed on it",
        )),
    }
}

/// Walks a MATLAB v5 file's data elements before matfile sees them (inflating compressed ones, descending into
/// matrices, cells and structs) and checks every element's size against the bytes around it, and each matrix's
/// dimensions: non-negative, their product within i32 (matfile multiplies them as i32) and no larger than the bytes
/// the matrix element holds (every stored value takes at least one byte). matfile 0.5 trusts both: fuzzing found
/// files where it overflowed (the dimension product, and rounding a size near 4 GB up to 8 bytes). Written by hand:
/// no other crate reads this format.
fn check_data_elements(bytes: &[u8]) -> std::result::Result<(), String> {
    const HEADER: usize = 128;
    if bytes.len() < HEADER {
        return Err(format!(
            "{} bytes, shorter than the 128-byte header",
            bytes.len()
        ));
    }
    let little = match &bytes[126..128] {
        b"IM" => true,
        b"MI" => false,
        _ => return Err("the header has no endian indicator ('IM' or 'MI')".into()),
    };
    MatWalk { little }.elements(&bytes[HEADER..], true, 0)
}

const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;

struct MatWalk {
    little: bool,
}

impl MatWalk {
    fn u32_at(&self, b: &[u8], at: usize) -> Option<u32> {
        let w: [u8; 4] = b.get(at..at.checked_add(4)?)?.try_into().ok()?;
        Some(if self.little {
            u32::from_le_bytes(w)
        } else {
            u32::from_be_bytes(w)
        })
    }

    /// The data elements filling `b` (trailing bytes too short for a tag are left to matfile).
    fn elements(&self, b: &[u8], top: bool, depth: usize) -> std::result::Result<(), String> {
        if depth > 16 {
            return Err("matrices nested more than 16 deep".into());
        }
        let mut at = 0;
        while at + 8 <= b.len() {
            let word = self.u32_at(b, at).unwrap_or(0);
            if word >> 16 != 0 {
                // A small element: type and size in one word, at most 4 bytes of data in the next.
                if word >> 16 > 4 {
                    return Err(format!("a small data element claims {} bytes", word >> 16));
                }
                at += 8;
                continue;
            }
            let size = self.u32_at(b, at + 4).unwrap_or(0) as usize;
            let body = &b[at + 8..];
            if size > body.len() {
                return Err(format!(
                    "a data element claims {size} bytes where {} remain",
                    body.len()
                ));
            }
            let body = &body[..size];
            match word {
                MI_MATRIX => self.matrix(body, depth)?,
                MI_COMPRESSED if top => {
                    use std::io::Read;
                    let mut inner = Vec::new();
                    flate2::read::ZlibDecoder::new(body)
                        .read_to_end(&mut inner)
                        .map_err(|e| format!("a compressed element does not inflate: {e}"))?;
                    self.elements(&inner, false, depth + 1)?;
                }
                MI_COMPRESSED => return Err("a compressed element inside another".into()),
                _ => {}
            }
            // Uncompressed elements are padded to 8 bytes; compressed ones are not.
            at += 8 + if word == MI_COMPRESSED {
                size
            } else {
                size.next_multiple_of(8)
            };
        }
        Ok(())
    }

    /// One miMATRIX body: array flags, dimensions, name, then its data (or, for cells and structs, matrices).
    fn matrix(&self, body: &[u8], depth: usize) -> std::result::Result<(), String> {
        // Array flags: an 8-byte tag and 8 bytes; the class is the low byte of the first word.
        let class = self.u32_at(body, 8).unwrap_or(0) & 0xff;
        const SPARSE_CLASS: u32 = 5;
        if let Some(tag) = self.u32_at(body, 16) {
            // A small element packs its size in the tag's upper half; dimensions are i32s.
            let (dims_at, dims_bytes) = if tag >> 16 != 0 {
                (20, (tag >> 16) as usize)
            } else {
                (24, self.u32_at(body, 20).unwrap_or(0) as usize)
            };
            let mut product: i32 = 1;
            for k in 0..dims_bytes / 4 {
                let Some(d) = self.u32_at(body, dims_at + 4 * k) else {
                    break; // a truncated dimensions array: the size check below or matfile refuses it
                };
                let d = d as i32;
                if d < 0 {
                    return Err(format!("a matrix dimension is negative ({d})"));
                }
                product = product.checked_mul(d).ok_or_else(|| {
                    format!("a matrix's dimensions multiply past 2^31 (dimension {d})")
                })?;
            }
            if class != SPARSE_CLASS && product as u64 > body.len() as u64 {
                return Err(format!(
                    "a matrix claims {product} values in {} bytes",
                    body.len()
                ));
            }
        }
        // Its sub-elements, each within the matrix.
        self.elements(body, false, depth + 1)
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A little-endian file holding one uncompressed double matrix with `dims` and `values`.
    fn mat_file(dims: &[i32], values: &[f64]) -> Vec<u8> {
        let mut b = vec![b' '; 128];
        b[124..126].copy_from_slice(&0x0100u16.to_le_bytes());
        b[126..128].copy_from_slice(b"IM");
        let mut body = Vec::new();
        let push_u32 = |v: &mut Vec<u8>, x: u32| v.extend_from_slice(&x.to_le_bytes());
        push_u32(&mut body, 6); // miUINT32 array flags
        push_u32(&mut body, 8);
        push_u32(&mut body, 6); // mxDOUBLE_CLASS
        push_u32(&mut body, 0);
        push_u32(&mut body, 5); // miINT32 dimensions
        push_u32(&mut body, 4 * dims.len() as u32);
        for &d in dims {
            body.extend_from_slice(&d.to_le_bytes());
        }
        while body.len() % 8 != 0 {
            body.push(0);
        }
        push_u32(&mut body, 1); // miINT8 name "P"
        push_u32(&mut body, 1);
        body.extend_from_slice(b"P\0\0\0\0\0\0\0");
        push_u32(&mut body, 9); // miDOUBLE values
        push_u32(&mut body, 8 * values.len() as u32);
        for v in values {
            body.extend_from_slice(&v.to_le_bytes());
        }
        push_u32(&mut b, 14);
        push_u32(&mut b, body.len() as u32);
        b.extend_from_slice(&body);
        b
    }

    #[test]
    fn a_plane_file_reads_and_bad_dimensions_are_refused_before_parsing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("Plane1.mat");
        std::fs::write(&p, mat_file(&[4, 1], &[0.0, 0.0, 1.0, -1.0])).unwrap();
        assert_eq!(read_plane(&p).unwrap(), [0.0, 0.0, 1.0, -1.0]);
        assert!(check_data_elements(&mat_file(&[4, 1], &[0.0; 4])).is_ok());
        // Dimensions whose product overflows i32 (what matfile would multiply unchecked).
        let overflow = mat_file(&[65536, 65536, 4], &[0.0; 4]);
        let e = check_data_elements(&overflow).unwrap_err();
        assert!(e.contains("2^31"), "{e}");
        std::fs::write(&p, &overflow).unwrap();
        let e = read_plane(&p).unwrap_err().to_string();
        assert!(e.contains("Plane1.mat") && e.contains("2^31"), "{e}");
        // More values claimed than the element has bytes for, and a negative dimension.
        let e = check_data_elements(&mat_file(&[1000, 1000], &[0.0; 4])).unwrap_err();
        assert!(e.contains("claims 1000000 values"), "{e}");
        let e = check_data_elements(&mat_file(&[-1, 4], &[0.0; 4])).unwrap_err();
        assert!(e.contains("negative"), "{e}");
        // An element whose size runs past the end of the file.
        let mut cut = mat_file(&[4, 1], &[0.0; 4]);
        cut.truncate(cut.len() - 8);
        let e = check_data_elements(&cut).unwrap_err();
        assert!(e.contains("claims 88 bytes where 80 remain"), "{e}");
        // A sub-element (the name) claiming nearly 4 GB, which matfile would round up to 8 bytes and overflow.
        let mut huge = mat_file(&[4, 1], &[0.0; 4]);
        let name_size = 128 + 8 + 16 + 16 + 4;
        huge[name_size..name_size + 4].copy_from_slice(&0xffff_fffau32.to_le_bytes());
        let e = check_data_elements(&huge).unwrap_err();
        assert!(e.contains("claims 4294967290 bytes"), "{e}");
    }
}
