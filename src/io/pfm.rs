//! PFM (portable float map), byte-compatible with the numpy readers of the MVSNet family:
//! `Pf` (1 channel) or `PF` (3 channels), `W H`, scale (< 0 = little endian), rows bottom to top.

use crate::error::{write_atomic, Error, Result};
use std::io::Write;
use std::path::Path;

/// A float image, row-major with row 0 at the top (image convention), `channels` interleaved.
#[derive(Clone, Debug, PartialEq)]
pub struct FloatImage {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl FloatImage {
    pub fn new(width: usize, height: usize, channels: usize) -> Self {
        FloatImage {
            width,
            height,
            channels,
            data: vec![0.0; width * height * channels],
        }
    }

    pub fn from_vec(width: usize, height: usize, data: Vec<f32>) -> Self {
        assert_eq!(
            data.len(),
            width * height,
            "FloatImage::from_vec: size mismatch"
        );
        FloatImage {
            width,
            height,
            channels: 1,
            data,
        }
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[(y * self.width + x) * self.channels]
    }

    #[inline]
    pub fn set(&mut self, x: usize, y: usize, v: f32) {
        self.data[(y * self.width + x) * self.channels] = v;
    }

    /// Bilinear sample of channel 0 at (u, v) in pixel-centre coordinates; `None` outside the image
    /// or where any of the four neighbours is 0 (no depth) when `require_valid` is set.
    pub fn bilinear(&self, u: f64, v: f64, require_valid: bool) -> Option<f64> {
        if !(u >= 0.0 && v >= 0.0 && u <= (self.width - 1) as f64 && v <= (self.height - 1) as f64)
        {
            return None;
        }
        let x0 = (u.floor() as usize).min(self.width.saturating_sub(2));
        let y0 = (v.floor() as usize).min(self.height.saturating_sub(2));
        let x1 = (x0 + 1).min(self.width - 1);
        let y1 = (y0 + 1).min(self.height - 1);
        let fx = u - x0 as f64;
        let fy = v - y0 as f64;
        let a = self.get(x0, y0) as f64;
        let b = self.get(x1, y0) as f64;
        let c = self.get(x0, y1) as f64;
        let d = self.get(x1, y1) as f64;
        if require_valid && (a <= 0.0 || b <= 0.0 || c <= 0.0 || d <= 0.0) {
            return None;
        }
        Some((a * (1.0 - fx) + b * fx) * (1.0 - fy) + (c * (1.0 - fx) + d * fx) * fy)
    }
}

/// Reads a PFM file (either endianness, 1 or 3 channels).
pub fn read_pfm(path: &Path) -> Result<FloatImage> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    read_pfm_from(std::io::BufReader::with_capacity(1 << 16, file), len).map_err(|e| match e {
        PfmError::Io(e) => Error::io(path, e),
        PfmError::Format(msg) => Error::format(path, msg),
    })
}

enum PfmError {
    Io(std::io::Error),
    Format(String),
}

impl From<String> for PfmError {
    fn from(msg: String) -> Self {
        PfmError::Format(msg)
    }
}

impl From<&str> for PfmError {
    fn from(msg: &str) -> Self {
        PfmError::Format(msg.into())
    }
}

#[cfg(test)]
fn parse_pfm(bytes: &[u8]) -> std::result::Result<FloatImage, String> {
    read_pfm_from(bytes, bytes.len() as u64).map_err(|e| match e {
        PfmError::Io(e) => e.to_string(),
        PfmError::Format(msg) => msg,
    })
}

/// Reads a PFM: the header byte by byte, then the samples straight into the image's buffer (no copy of the file
/// in between: fusion reads two 7.7 MB maps per 1600x1200 view), flipped and byte-swapped in place.
/// `len` is the whole file's: a header that asks for more samples than the file holds is refused before the
/// buffer is allocated.
fn read_pfm_from(
    mut reader: impl std::io::Read,
    len: u64,
) -> std::result::Result<FloatImage, PfmError> {
    let mut header_bytes = 0u64;
    let mut next_byte = || -> std::result::Result<Option<u8>, PfmError> {
        let mut b = [0u8; 1];
        loop {
            match reader.read(&mut b) {
                Ok(0) => return Ok(None),
                Ok(_) => {
                    header_bytes += 1;
                    return Ok(Some(b[0]));
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(PfmError::Io(e)),
            }
        }
    };
    // The header is three whitespace-separated tokens after the magic, each ended by one whitespace byte.
    let mut token = || -> std::result::Result<String, PfmError> {
        let mut t = Vec::new();
        loop {
            match next_byte()? {
                None => break,
                Some(b) if b.is_ascii_whitespace() => {
                    if t.is_empty() {
                        continue;
                    }
                    break;
                }
                Some(b) => {
                    t.push(b);
                    if t.len() > 64 {
                        return Err("not a PFM header (a token longer than 64 bytes)".into());
                    }
                }
            }
        }
        if t.is_empty() {
            return Err("truncated PFM header".into());
        }
        Ok(String::from_utf8_lossy(&t).into_owned())
    };
    let magic = token()?;
    let channels = match magic.as_str() {
        "Pf" => 1,
        "PF" => 3,
        other => return Err(format!("not a PFM file (magic {other:?}, expected Pf or PF)").into()),
    };
    let width: usize = token()?
        .parse()
        .map_err(|_| "bad width in PFM header".to_string())?;
    let height: usize = token()?
        .parse()
        .map_err(|_| "bad height in PFM header".to_string())?;
    let scale: f64 = token()?
        .parse()
        .map_err(|_| "bad scale in PFM header".to_string())?;
    if width == 0 || height == 0 || scale == 0.0 || !scale.is_finite() {
        return Err(format!("invalid PFM header: {width}x{height}, scale {scale}").into());
    }
    let little = scale < 0.0;
    let n = width
        .checked_mul(height)
        .and_then(|x| x.checked_mul(channels))
        .ok_or("PFM size overflows")?;
    let available = len.saturating_sub(header_bytes);
    // Checked: a header of 2^31 x 2^31 wrapped `n * 4` to a small number and then asked for all of it.
    if (n as u64)
        .checked_mul(4)
        .is_none_or(|need| available < need)
    {
        return Err(format!(
            "truncated PFM: {width}x{height}x{channels} needs {} bytes of data, found {available}",
            n as u128 * 4
        )
        .into());
    }
    let mut data = vec![0f32; n];
    // SAFETY: any byte pattern is a valid f32, and the slice covers exactly the vector's n initialised samples.
    let bytes = unsafe { std::slice::from_raw_parts_mut(data.as_mut_ptr() as *mut u8, n * 4) };
    let mut filled = 0;
    while filled < bytes.len() {
        match reader.read(&mut bytes[filled..]) {
            Ok(0) => break,
            Ok(k) => filled += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(PfmError::Io(e)),
        }
    }
    if filled < n * 4 {
        return Err(format!(
            "truncated PFM: {width}x{height}x{channels} needs {} bytes of data, found {filled}",
            n * 4
        )
        .into());
    }
    if little != cfg!(target_endian = "little") {
        for v in &mut data {
            *v = f32::from_bits(v.to_bits().swap_bytes());
        }
    }
    // File rows run bottom to top.
    let row = width * channels;
    for y in 0..height / 2 {
        let (top, bottom) = data.split_at_mut((height - 1 - y) * row);
        top[y * row..(y + 1) * row].swap_with_slice(&mut bottom[..row]);
    }
    Ok(FloatImage {
        width,
        height,
        channels,
        data,
    })
}

/// Whether `path` is a whole PFM: its header reads and the file holds exactly the samples it announces. A map cut
/// short by a crash (or a full disk) is not, so resuming redoes it instead of trusting it.
pub fn is_whole_pfm(path: &Path) -> bool {
    let Ok(mut file) = std::fs::File::open(path) else {
        return false;
    };
    let Ok(len) = file.metadata().map(|m| m.len()) else {
        return false;
    };
    let mut head = [0u8; 128];
    let mut got = 0;
    while got < head.len() {
        match std::io::Read::read(&mut file, &mut head[got..]) {
            Ok(0) => break,
            Ok(k) => got += k,
            Err(_) => return false,
        }
    }
    // Four tokens (magic, width, height, scale), each ended by one white-space byte.
    let (mut tokens, mut pos) = (Vec::new(), 0);
    while tokens.len() < 4 && pos < got {
        while pos < got && head[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < got && !head[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if pos >= got {
            return false;
        }
        tokens.push(String::from_utf8_lossy(&head[start..pos]).to_string());
        pos += 1;
    }
    let channels = match tokens.first().map(String::as_str) {
        Some("Pf") => 1u64,
        Some("PF") => 3,
        _ => return false,
    };
    let (Some(Ok(w)), Some(Ok(h))) = (
        tokens.get(1).map(|t| t.parse::<u64>()),
        tokens.get(2).map(|t| t.parse::<u64>()),
    ) else {
        return false;
    };
    tokens.len() == 4
        && w.checked_mul(h).and_then(|n| n.checked_mul(4 * channels)) == Some(len - pos as u64)
}

/// Writes a little-endian PFM the way the MVSNet tools' `write_pfm` does.
pub fn write_pfm(path: &Path, img: &FloatImage) -> Result<()> {
    let bytes = encode_pfm(img);
    write_atomic(path, |w| w.write_all(&bytes))
}

pub fn encode_pfm(img: &FloatImage) -> Vec<u8> {
    let magic = if img.channels == 3 { "PF" } else { "Pf" };
    let mut out = Vec::with_capacity(img.data.len() * 4 + 32);
    write!(out, "{magic}\n{} {}\n-1.000000\n", img.width, img.height).expect("write to Vec");
    let row = img.width * img.channels;
    for y in (0..img.height).rev() {
        for v in &img.data[y * row..(y + 1) * row] {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_row_order() {
        let mut img = FloatImage::new(3, 2, 1);
        for (i, v) in img.data.iter_mut().enumerate() {
            *v = i as f32 * 1.5 - 2.0;
        }
        let bytes = encode_pfm(&img);
        assert!(bytes.starts_with(b"Pf\n3 2\n-1.000000\n"));
        // The first row in the file is the bottom image row.
        let first = f32::from_le_bytes(bytes[17..21].try_into().unwrap());
        assert_eq!(first, img.get(0, 1));
        assert_eq!(parse_pfm(&bytes).unwrap(), img);
    }

    #[test]
    fn big_endian_and_colour() {
        let mut bytes = b"PF\n1 1\n1.0\n".to_vec();
        for v in [1.0f32, 2.0, 3.0] {
            bytes.extend_from_slice(&v.to_be_bytes());
        }
        let img = parse_pfm(&bytes).unwrap();
        assert_eq!(img.channels, 3);
        assert_eq!(img.data, vec![1.0, 2.0, 3.0]);
    }

    #[test]
    fn a_header_whose_size_overflows_is_refused_before_allocating() {
        // Found by fuzzing: 2^31 x 2^31 samples made `n * 4` wrap (and abort where overflow checks are on).
        let err = parse_pfm(b"Pf\n2147483648 2147483648\n-1\n\0\0\0\0").unwrap_err();
        assert!(err.contains("truncated PFM"), "{err}");
        assert!(!is_whole_pfm(std::path::Path::new("/nonexistent.pfm")));
    }

    #[test]
    fn truncated_is_an_error() {
        let img = FloatImage::new(4, 4, 1);
        let bytes = encode_pfm(&img);
        let err = parse_pfm(&bytes[..bytes.len() - 3]).unwrap_err();
        assert!(err.contains("truncated"), "{err}");
    }

    #[test]
    fn a_header_larger_than_the_file_is_refused_before_allocating() {
        let err = parse_pfm(b"Pf\n100000 100000\n-1.0\n0123").unwrap_err();
        assert!(
            err.contains("truncated") && err.contains("found 4"),
            "{err}"
        );
    }

    #[test]
    fn bilinear_interpolates() {
        let img = FloatImage::from_vec(2, 2, vec![1.0, 2.0, 3.0, 4.0]);
        assert!((img.bilinear(0.5, 0.5, true).unwrap() - 2.5).abs() < 1e-12);
        assert!(img.bilinear(1.5, 0.0, false).is_none());
    }
}
