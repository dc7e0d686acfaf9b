//! The MVSNet scene layout: `images/`, `cams/%08d_cam.txt`, optional `pair.txt`.

use super::{
    check_size_against_intrinsics, DepthRange, RangeSource, Scene, SceneFormat, View, ViewPairs,
};
use crate::camera::{is_rotation, Camera};
use crate::error::{write_atomic, Error, Result};
use nalgebra::{Matrix3, Vector3};
use std::io::Write;
use std::path::{Path, PathBuf};

/// A parsed cam.txt: extrinsic, intrinsic and the optional depth line.
#[derive(Clone, Debug, PartialEq)]
pub struct CamFile {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
    pub k: Matrix3<f64>,
    pub depth_range: Option<DepthRange>,
}

/// Number of planes assumed when a depth line gives only `min interval`.
pub const DEFAULT_DEPTH_NUM: usize = 192;

/// Parses a cam file's text (`path` is used for error messages only).
pub fn parse_cam(path: &Path, text: &str) -> Result<CamFile> {
    // Tokenise with line numbers so an error can point at the line.
    let mut tokens: Vec<(usize, &str)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        for tok in line.split_whitespace() {
            tokens.push((i + 1, tok));
        }
    }
    let mut pos = 0usize;
    let expect_word = |word: &str, pos: &mut usize| -> Result<()> {
        match tokens.get(*pos) {
            Some((_, t)) if t.eq_ignore_ascii_case(word) => {
                *pos += 1;
                Ok(())
            }
            Some((l, t)) => Err(Error::at_line(
                path,
                *l,
                format!("expected '{word}', found '{t}'"),
            )),
            None => Err(Error::format(path, format!("missing '{word}' section"))),
        }
    };
    let numbers = |pos: &mut usize, n: usize, what: &str| -> Result<Vec<f64>> {
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let (l, t) = tokens.get(*pos).ok_or_else(|| {
                Error::format(
                    path,
                    format!(
                        "{what}: expected {n} numbers, file ends after {}",
                        out.len()
                    ),
                )
            })?;
            let v: f64 = t
                .parse()
                .map_err(|_| Error::at_line(path, *l, format!("{what}: '{t}' is not a number")))?;
            if !v.is_finite() {
                return Err(Error::at_line(
                    path,
                    *l,
                    format!("{what}: value {t} is not finite"),
                ));
            }
            out.push(v);
            *pos += 1;
        }
        Ok(out)
    };
    expect_word("extrinsic", &mut pos)?;
    let ext_line = tokens.get(pos).map(|t| t.0).unwrap_or(1);
    let e = numbers(&mut pos, 16, "extrinsic")?;
    expect_word("intrinsic", &mut pos)?;
    let int_line = tokens.get(pos).map(|t| t.0).unwrap_or(1);
    let k = numbers(&mut pos, 9, "intrinsic")?;
    let r = Matrix3::new(e[0], e[1], e[2], e[4], e[5], e[6], e[8], e[9], e[10]);
    let t = Vector3::new(e[3], e[7], e[11]);
    if !is_rotation(&r, 2e-3) {
        return Err(Error::at_line(
            path,
            ext_line,
            format!(
                "extrinsic rotation is not a rotation matrix (det {:.4}, not orthonormal)",
                r.determinant()
            ),
        ));
    }
    let k = Matrix3::new(k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8]);
    if k[(0, 0)] <= 0.0
        || k[(1, 1)] <= 0.0
        || k[(2, 2)] != 1.0
        || k[(1, 0)] != 0.0
        || k[(2, 0)] != 0.0
        || k[(2, 1)] != 0.0
    {
        return Err(Error::at_line(
            path,
            int_line,
            "intrinsic is not of the form [fx s cx; 0 fy cy; 0 0 1] with fx, fy > 0",
        ));
    }
    let depth_line = tokens.get(pos).map(|t| t.0);
    let rest = numbers(&mut pos.clone(), tokens.len() - pos, "depth line")?;
    let depth_range = match rest.len() {
        0 => None,
        2..=4 => Some(parse_depth_line(path, depth_line.unwrap_or(1), &rest)?),
        n => {
            return Err(Error::at_line(
                path,
                depth_line.unwrap_or(1),
                format!("depth line must have 2, 3 or 4 numbers (DEPTH_MIN DEPTH_INTERVAL [DEPTH_NUM [DEPTH_MAX]]), found {n}"),
            ))
        }
    };
    Ok(CamFile {
        r,
        t,
        k,
        depth_range,
    })
}

fn parse_depth_line(path: &Path, line: usize, v: &[f64]) -> Result<DepthRange> {
    let (min, second) = (v[0], v[1]);
    if min <= 0.0 {
        return Err(Error::at_line(
            path,
            line,
            format!("DEPTH_MIN must be positive, found {min}"),
        ));
    }
    let range = match v.len() {
        2 => {
            // `min interval` or `min max`: an interval larger than the minimum depth would put 192 planes
            // absurdly far away, while a maximum is always larger than the minimum.
            if second > min {
                log::info!(
                    "{}: depth line read as DEPTH_MIN DEPTH_MAX ({min} .. {second})",
                    path.display()
                );
                DepthRange {
                    min,
                    max: second,
                    num: None,
                    source: RangeSource::CamMinMax,
                }
            } else {
                log::info!(
                    "{}: depth line read as DEPTH_MIN DEPTH_INTERVAL ({min}, interval {second}, {DEFAULT_DEPTH_NUM} planes)",
                    path.display()
                );
                let max = min + second * (DEFAULT_DEPTH_NUM - 1) as f64;
                DepthRange {
                    min,
                    max,
                    num: Some(DEFAULT_DEPTH_NUM),
                    source: RangeSource::CamMinInterval,
                }
            }
        }
        3 | 4 => {
            if v[2] < 2.0 || v[2].fract() != 0.0 {
                return Err(Error::at_line(
                    path,
                    line,
                    format!("DEPTH_NUM must be an integer >= 2, found {}", v[2]),
                ));
            }
            let num = v[2] as usize;
            let max = if v.len() == 4 {
                v[3]
            } else {
                min + second * (num - 1) as f64
            };
            DepthRange {
                min,
                max,
                num: Some(num),
                source: RangeSource::CamMinInterval,
            }
        }
        _ => unreachable!("caller passes 2..=4 numbers"),
    };
    if range.max <= range.min {
        return Err(Error::at_line(
            path,
            line,
            format!("depth range is empty ({} .. {})", range.min, range.max),
        ));
    }
    Ok(range)
}

pub fn read_cam(path: &Path) -> Result<CamFile> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_cam(path, &text)
}

/// Cam file text with the 4-number depth line (`min interval num max`) when a range is given.
pub fn format_cam(cam: &Camera, range: Option<&DepthRange>) -> String {
    let e = cam.extrinsic();
    let mut s = String::from("extrinsic\n");
    for r in 0..4 {
        s += &format!("{} {} {} {}\n", e[(r, 0)], e[(r, 1)], e[(r, 2)], e[(r, 3)]);
    }
    s += "\nintrinsic\n";
    for r in 0..3 {
        s += &format!("{} {} {}\n", cam.k[(r, 0)], cam.k[(r, 1)], cam.k[(r, 2)]);
    }
    if let Some(d) = range {
        let num = d.num.unwrap_or(DEFAULT_DEPTH_NUM);
        s += &format!("\n{} {} {} {}\n", d.min, d.interval(), num, d.max);
    }
    s
}

pub fn write_cam(path: &Path, cam: &Camera, range: Option<&DepthRange>) -> Result<()> {
    let text = format_cam(cam, range);
    write_atomic(path, |w| w.write_all(text.as_bytes()))
}

/// Parses pair.txt: N, then per view `id` and `M id score id score ...`.
pub fn parse_pairs(path: &Path, text: &str, num_views: Option<usize>) -> Result<Vec<ViewPairs>> {
    let mut tokens = text
        .lines()
        .enumerate()
        .flat_map(|(i, l)| l.split_whitespace().map(move |t| (i + 1, t)));
    let mut last_line = 1;
    let mut next = |what: &str| -> Result<(usize, String)> {
        match tokens.next() {
            Some((l, t)) => {
                last_line = l;
                Ok((l, t.to_string()))
            }
            None => Err(Error::at_line(
                path,
                last_line,
                format!("file ends where {what} was expected"),
            )),
        }
    };
    let int = |(l, t): (usize, String), what: &str| -> Result<usize> {
        t.parse::<usize>().map_err(|_| {
            Error::at_line(
                path,
                l,
                format!("{what}: '{t}' is not a non-negative integer"),
            )
        })
    };
    let n = int(next("the view count")?, "view count")?;
    // Counts come from the file: what is reserved for them is bounded by what its text can hold (each entry takes
    // at least two tokens, "a b"); a count larger than that fails below where the file ends.
    let most = text.len() / 4 + 1;
    let mut out = Vec::with_capacity(n.min(most));
    for _ in 0..n {
        let tok = next("a reference view id")?;
        let line = tok.0;
        let reference = int(tok, "reference view id")?;
        let m = int(next("a source count")?, "source count")?;
        let mut sources = Vec::with_capacity(m.min(most));
        for _ in 0..m {
            let id = int(next("a source view id")?, "source view id")?;
            let (l, t) = next("a score")?;
            let score: f64 = t
                .parse()
                .map_err(|_| Error::at_line(path, l, format!("score '{t}' is not a number")))?;
            if let Some(nv) = num_views {
                if id >= nv {
                    return Err(Error::at_line(
                        path,
                        l,
                        format!("source view {id} does not exist ({nv} views)"),
                    ));
                }
            }
            sources.push((id, score));
        }
        if let Some(nv) = num_views {
            if reference >= nv {
                return Err(Error::at_line(
                    path,
                    line,
                    format!("reference view {reference} does not exist ({nv} views)"),
                ));
            }
        }
        out.push(ViewPairs { reference, sources });
    }
    Ok(out)
}

pub fn read_pairs(path: &Path, num_views: Option<usize>) -> Result<Vec<ViewPairs>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_pairs(path, &text, num_views)
}

pub fn format_pairs(pairs: &[ViewPairs]) -> String {
    let mut s = format!("{}\n", pairs.len());
    for p in pairs {
        s += &format!("{}\n{}", p.reference, p.sources.len());
        for (id, score) in &p.sources {
            s += &format!(" {id} {score:.6}");
        }
        s += "\n";
    }
    s
}

pub fn write_pairs(path: &Path, pairs: &[ViewPairs]) -> Result<()> {
    let text = format_pairs(pairs);
    write_atomic(path, |w| w.write_all(text.as_bytes()))
}

/// Parses a cam file name `%08d_cam.txt` (any digit count) into its index.
fn cam_index(name: &str) -> Option<usize> {
    name.strip_suffix("_cam.txt")?.parse().ok()
}

fn is_image(path: &Path) -> bool {
    matches!(
        path.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

/// Loads an MVSNet-layout scene. Cams are matched to images by the number in the image name; when names carry
/// no index but the counts agree, images are taken in name order.
pub fn load(root: &Path) -> Result<Scene> {
    let cams_dir = root.join("cams");
    let images_dir = root.join("images");
    let mut cams: Vec<(usize, PathBuf)> = std::fs::read_dir(&cams_dir)
        .map_err(|e| Error::io(&cams_dir, e))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            cam_index(&name).map(|i| (i, e.path()))
        })
        .collect();
    cams.sort();
    if cams.is_empty() {
        return Err(Error::format(&cams_dir, "no %08d_cam.txt files"));
    }
    if let Some(w) = cams.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(Error::format(
            &w[1].1,
            format!("duplicate cam index {}", w[1].0),
        ));
    }
    if cams.last().map(|c| c.0 + 1) != Some(cams.len()) {
        let missing = (0..)
            .find(|i| cams.binary_search_by_key(i, |c| c.0).is_err())
            .unwrap_or(0);
        return Err(Error::format(
            &cams_dir,
            format!("cam indices are not contiguous from 0: {missing:08}_cam.txt is missing"),
        ));
    }
    let mut images: Vec<PathBuf> = std::fs::read_dir(&images_dir)
        .map_err(|e| Error::io(&images_dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| is_image(p))
        .collect();
    images.sort();
    let indexed = |i: usize| {
        images.iter().find(|p| {
            p.file_stem()
                .and_then(|s| s.to_str())
                .and_then(|s| s.parse::<usize>().ok())
                == Some(i)
        })
    };
    // Images named by number are matched by number; only when no image name is a number are they taken in order.
    let by_order = images.iter().all(|p| indexed_stem(p).is_none());
    let mut views = Vec::with_capacity(cams.len());
    for (k, (i, cam_path)) in cams.iter().enumerate() {
        let image_path = if !by_order {
            indexed(*i).cloned()
        } else if images.len() == cams.len() {
            Some(images[k].clone())
        } else {
            None
        };
        let image_path = image_path.ok_or_else(|| {
            Error::format(
                &images_dir,
                format!(
                    "no image for {} (expected images/{i:08}.png or .jpg)",
                    cam_path.display()
                ),
            )
        })?;
        let cam = read_cam(cam_path)?;
        let (w, h) = image::image_dimensions(&image_path)
            .map_err(|e| Error::format(&image_path, format!("cannot read image size: {e}")))?;
        let camera = Camera::new(cam.k, cam.r, cam.t, w, h);
        check_size_against_intrinsics(&image_path, &camera).map_err(|e| match e {
            Error::Format { msg, .. } => {
                Error::format(cam_path, format!("{msg} (image {})", image_path.display()))
            }
            other => other,
        })?;
        views.push(View {
            name: image_path
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            image_path,
            camera,
            depth_range: cam.depth_range,
        });
    }
    let pair_path = root.join("pair.txt");
    let pairs = if pair_path.is_file() {
        Some(read_pairs(&pair_path, Some(views.len()))?)
    } else {
        None
    };
    Ok(Scene {
        root: root.to_path_buf(),
        format: SceneFormat::MvsNet,
        views,
        pairs,
        sparse: None,
    })
}

fn indexed_stem(p: &Path) -> Option<usize> {
    p.file_stem()?.to_str()?.parse().ok()
}

/// Writes `scene` in the MVSNet layout under `out`: images as `images/%08d.<ext>` (copied), cams with the
/// 4-number depth line, and pair.txt when the scene has pairs.
pub fn write_scene(scene: &Scene, out: &Path) -> Result<()> {
    let images = out.join("images");
    std::fs::create_dir_all(&images).map_err(|e| Error::io(&images, e))?;
    for (i, v) in scene.views.iter().enumerate() {
        let ext = v
            .image_path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("png")
            .to_ascii_lowercase();
        let dst = images.join(format!("{i:08}.{ext}"));
        if dst != v.image_path {
            std::fs::copy(&v.image_path, &dst).map_err(|e| Error::io(&v.image_path, e))?;
        }
        write_cam(
            &out.join("cams").join(format!("{i:08}_cam.txt")),
            &v.camera,
            v.depth_range.as_ref(),
        )?;
    }
    if let Some(p) = &scene.pairs {
        write_pairs(&out.join("pair.txt"), p)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAM: &str =
        "extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n100 0 50\n0 100 40\n0 0 1\n\n";

    #[test]
    fn depth_lines_of_two_three_and_four_numbers() {
        let p = Path::new("x_cam.txt");
        let r4 = parse_cam(p, &format!("{CAM}425 2.5 192 902.5\n"))
            .unwrap()
            .depth_range
            .unwrap();
        assert_eq!((r4.min, r4.max, r4.num), (425.0, 902.5, Some(192)));
        let r3 = parse_cam(p, &format!("{CAM}425 2.5 192\n"))
            .unwrap()
            .depth_range
            .unwrap();
        assert_eq!(r3.max, 902.5);
        let r2 = parse_cam(p, &format!("{CAM}425 2.5\n"))
            .unwrap()
            .depth_range
            .unwrap();
        assert_eq!((r2.max, r2.source), (902.5, RangeSource::CamMinInterval));
        let mm = parse_cam(p, &format!("{CAM}0.5 2.0\n"))
            .unwrap()
            .depth_range
            .unwrap();
        assert_eq!(
            (mm.min, mm.max, mm.source),
            (0.5, 2.0, RangeSource::CamMinMax)
        );
        assert!(parse_cam(p, CAM).unwrap().depth_range.is_none());
    }

    #[test]
    fn cam_errors_name_file_and_line() {
        let p = Path::new("bad_cam.txt");
        let e = parse_cam(p, "extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad_cam.txt") && e.contains("16 numbers"), "{e}");
        let e = parse_cam(p, &CAM.replace("0 0 1 0\n0 0 0 1", "0 0 nan 0\n0 0 0 1"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad_cam.txt:4") && e.contains("not"), "{e}");
        let e = parse_cam(p, &CAM.replace("0 1 0 0\n", "0 0 0 0\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad_cam.txt:2") && e.contains("rotation"), "{e}");
        let e = parse_cam(p, &format!("{CAM}1 2 3 4 5\n"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bad_cam.txt:12") && e.contains("2, 3 or 4"),
            "{e}"
        );
    }

    #[test]
    fn cam_round_trip() {
        let cam = Camera::look_at(
            Vector3::new(1.0, 2.0, 3.0),
            Vector3::zeros(),
            Vector3::y(),
            300.0,
            64,
            48,
        );
        let range = DepthRange {
            min: 1.0,
            max: 5.0,
            num: Some(64),
            source: RangeSource::CamMinInterval,
        };
        let parsed = parse_cam(Path::new("c"), &format_cam(&cam, Some(&range))).unwrap();
        assert!((parsed.r - cam.r).abs().max() < 1e-12 && (parsed.t - cam.t).abs().max() < 1e-12);
        assert_eq!(parsed.k, cam.k);
        let d = parsed.depth_range.unwrap();
        assert!((d.min - 1.0).abs() < 1e-12 && (d.max - 5.0).abs() < 1e-12 && d.num == Some(64));
    }

    #[test]
    fn pairs_round_trip_and_errors() {
        let pairs = vec![
            ViewPairs {
                reference: 0,
                sources: vec![(1, 10.5), (2, 3.25)],
            },
            ViewPairs {
                reference: 1,
                sources: vec![(0, 10.5)],
            },
            ViewPairs {
                reference: 2,
                sources: vec![],
            },
        ];
        let text = format_pairs(&pairs);
        assert_eq!(parse_pairs(Path::new("p"), &text, Some(3)).unwrap(), pairs);
        let e = parse_pairs(Path::new("pair.txt"), "1\n0\n1 7 1.0\n", Some(3))
            .unwrap_err()
            .to_string();
        assert!(e.contains("pair.txt:3") && e.contains("view 7"), "{e}");
        let e = parse_pairs(Path::new("pair.txt"), "2\n0\n0\n", Some(3))
            .unwrap_err()
            .to_string();
        assert!(e.contains("pair.txt") && e.contains("ends"), "{e}");
    }
}
