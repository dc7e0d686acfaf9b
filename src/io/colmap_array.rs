//! COLMAP's dense array format (`stereo/depth_maps/*.bin`, `stereo/normal_maps/*.bin`): a text header
//! `width&height&channels&`, then little-endian float32, one channel plane after another, each plane row by row
//! (what numpy reads as an array (C, H, W) in C order). COLMAP's reader skips white space around the numbers, so
//! ours does too.

use super::FloatImage;
use crate::error::{write_atomic, Error, Result};
use std::io::Write;
use std::path::Path;

/// The longest header we accept: three numbers of up to 20 digits, their separators and some white space.
const MAX_HEADER: usize = 96;

/// Reads a COLMAP array as an interleaved `FloatImage` (row 0 at the top, as COLMAP's row 0).
pub fn read_colmap_array(path: &Path) -> Result<FloatImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_colmap_array(&bytes).map_err(|m| Error::format(path, m))
}

/// Decodes the bytes of a COLMAP array; the message says what is wrong.
pub fn decode_colmap_array(bytes: &[u8]) -> std::result::Result<FloatImage, String> {
    let mut pos = 0;
    let mut dims = [0usize; 3];
    for (k, dim) in dims.iter_mut().enumerate() {
        while pos < bytes.len() && pos < MAX_HEADER && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && pos < MAX_HEADER && bytes[pos].is_ascii_digit() {
            pos += 1;
        }
        let what = ["width", "height", "channels"][k];
        let text = std::str::from_utf8(&bytes[start..pos]).unwrap_or("");
        *dim = text.parse().map_err(|_| {
            format!("not a COLMAP array: the header's {what} is not a number (expected `width&height&channels&`)")
        })?;
        while pos < bytes.len() && pos < MAX_HEADER && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if bytes.get(pos) != Some(&b'&') {
            return Err(format!(
                "not a COLMAP array: no '&' after the header's {what} (expected `width&height&channels&`)"
            ));
        }
        pos += 1;
    }
    let [w, h, c] = dims;
    if w == 0 || h == 0 || c == 0 {
        return Err(format!(
            "array of {w}x{h}x{c}: every dimension must be positive"
        ));
    }
    // Checked against the file's length before anything is allocated for it.
    let data = &bytes[pos..];
    let values = w.checked_mul(h).and_then(|n| n.checked_mul(c));
    if values.and_then(|n| n.checked_mul(4)) != Some(data.len()) {
        let short = values.is_none_or(|n| n.saturating_mul(4) > data.len());
        return Err(format!(
            "the header says {w}x{h}x{c} floats but the file has {} bytes of data{}",
            data.len(),
            if short { " (truncated?)" } else { "" }
        ));
    }
    let values = w * h * c;
    let plane = w * h;
    let mut img = FloatImage {
        width: w,
        height: h,
        channels: c,
        data: vec![0.0; values],
    };
    for (i, v) in data.chunks_exact(4).enumerate() {
        let (ch, px) = (i / plane, i % plane);
        img.data[px * c + ch] = f32::from_le_bytes([v[0], v[1], v[2], v[3]]);
    }
    Ok(img)
}

/// The bytes of a COLMAP array of `img` (its interleaved channels become planes).
pub fn encode_colmap_array(img: &FloatImage) -> Vec<u8> {
    let header = format!("{}&{}&{}&", img.width, img.height, img.channels);
    let plane = img.width * img.height;
    let mut out = Vec::with_capacity(header.len() + img.data.len() * 4);
    out.extend_from_slice(header.as_bytes());
    for ch in 0..img.channels {
        for px in 0..plane {
            out.extend_from_slice(&img.data[px * img.channels + ch].to_le_bytes());
        }
    }
    out
}

/// Writes `img` as a COLMAP array (atomically).
pub fn write_colmap_array(path: &Path, img: &FloatImage) -> Result<()> {
    let bytes = encode_colmap_array(img);
    write_atomic(path, |w| w.write_all(&bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An asymmetric 3x2 map with 2 channels: value = 100 * channel + 10 * row + column.
    fn asymmetric() -> FloatImage {
        let (w, h, c) = (3, 2, 2);
        let mut img = FloatImage {
            width: w,
            height: h,
            channels: c,
            data: vec![0.0; w * h * c],
        };
        for y in 0..h {
            for x in 0..w {
                for ch in 0..c {
                    img.data[(y * w + x) * c + ch] = (100 * ch + 10 * y + x) as f32;
                }
            }
        }
        img
    }

    #[test]
    fn bytes_are_planes_of_rows_as_numpy_reads_them() {
        let bytes = encode_colmap_array(&asymmetric());
        assert!(bytes.starts_with(b"3&2&2&"));
        let floats: Vec<f32> = bytes[6..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        // numpy: np.frombuffer(data, '<f4').reshape(2, 2, 3) == [channel][row][column].
        let expected: Vec<f32> = (0..2)
            .flat_map(|ch| {
                (0..2).flat_map(move |y| (0..3).map(move |x| (100 * ch + 10 * y + x) as f32))
            })
            .collect();
        assert_eq!(floats, expected);
        assert_eq!(decode_colmap_array(&bytes).unwrap(), asymmetric());
    }

    #[test]
    fn header_white_space_is_accepted_as_colmap_does() {
        let mut bytes = b" 3 &\n2& 1&".to_vec();
        for v in 0..6 {
            bytes.extend((v as f32).to_le_bytes());
        }
        let img = decode_colmap_array(&bytes).unwrap();
        assert_eq!((img.width, img.height, img.channels), (3, 2, 1));
        assert_eq!(img.get(2, 1), 5.0);
    }

    #[test]
    fn bad_arrays_say_what_is_wrong() {
        let good = encode_colmap_array(&asymmetric());
        let err = |b: &[u8]| decode_colmap_array(b).unwrap_err();
        assert!(
            err(&good[..good.len() - 4]).contains("truncated"),
            "{}",
            err(&good[..good.len() - 4])
        );
        let mut long = good.clone();
        long.push(0);
        assert!(err(&long).contains("bytes of data") && !err(&long).contains("truncated"));
        assert!(err(b"PF\n3 2\n-1\n").contains("width"));
        assert!(err(b"3&2").contains("'&'"));
        assert!(err(b"0&2&1&").contains("positive"));
        // A huge header is refused before any allocation.
        assert!(err(b"99999999999&99999999999&9&").contains("bytes of data"));
        assert!(err(b"").contains("width"));
    }
}
