//! Plain photos in: calibrating a folder of images with COLMAP's structure from motion (the `colmap` binary: feature
//! extraction, matching, mapping, undistortion to PINHOLE), so that `msder reconstruct PHOTOS` continues with the
//! dense pipeline on the undistorted workspace. We use an existing SfM engine rather than writing one.
//!
//! Everything lives in `OUT/sfm/`: COLMAP's database, its sparse models, the undistorted workspace (`dense/`), one
//! log per step (`logs/`) and `sfm.json`, the report that also marks a finished calibration, which a rerun with
//! the same photos and `[sfm]` settings reuses.

use crate::error::{Error, Result};
use crate::scene::colmap::{find_model_dir, read_model, ColmapModel};
use serde::{Deserialize, Serialize};
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

/// `[sfm]` in pipeline.toml: how COLMAP calibrates plain photos (passed through to it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SfmConfig {
    /// The COLMAP binary (a name on PATH or a path); the environment variable MSDER_COLMAP overrides it.
    pub colmap: String,
    /// COLMAP's camera model for the photos (`ImageReader.camera_model`); undistorted to PINHOLE afterwards.
    pub camera_model: String,
    /// One camera for all photos (`ImageReader.single_camera`): right for photos from one camera and zoom.
    pub single_camera: bool,
    /// `auto` (exhaustive up to `exhaustive_max_images`, sequential beyond), `exhaustive` or `sequential`
    /// (photos in the order they were taken).
    pub matcher: String,
    pub exhaustive_max_images: usize,
    /// Images each one is matched with under the sequential matcher (`SequentialMatching.overlap`).
    pub sequential_overlap: usize,
}

impl Default for SfmConfig {
    fn default() -> Self {
        SfmConfig {
            colmap: "colmap".into(),
            camera_model: "SIMPLE_RADIAL".into(),
            single_camera: true,
            matcher: "auto".into(),
            exhaustive_max_images: 100,
            sequential_overlap: 10,
        }
    }
}

impl SfmConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !["auto", "exhaustive", "sequential"].contains(&self.matcher.as_str()) {
            return Err(format!(
                "sfm.matcher = '{}': expected auto, exhaustive or sequential",
                self.matcher
            ));
        }
        const MODELS: &[&str] = &[
            "SIMPLE_PINHOLE",
            "PINHOLE",
            "SIMPLE_RADIAL",
            "RADIAL",
            "OPENCV",
            "FULL_OPENCV",
            "OPENCV_FISHEYE",
            "SIMPLE_RADIAL_FISHEYE",
            "RADIAL_FISHEYE",
            "THIN_PRISM_FISHEYE",
            "FOV",
        ];
        if !MODELS.contains(&self.camera_model.as_str()) {
            return Err(format!(
                "sfm.camera_model = '{}': not a COLMAP camera model ({})",
                self.camera_model,
                MODELS.join(", ")
            ));
        }
        if self.sequential_overlap == 0 {
            return Err("sfm.sequential_overlap must be >= 1".into());
        }
        Ok(())
    }

    /// The binary to run: MSDER_COLMAP if set, else `colmap`.
    pub fn binary(&self) -> PathBuf {
        std::env::var_os("MSDER_COLMAP")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from(&self.colmap))
    }
}

/// What a calibration did (`OUT/sfm/sfm.json`, and `sfm` in run.json).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SfmReport {
    pub photos: String,
    /// The undistorted workspace the dense pipeline reads.
    pub workspace: String,
    pub images: usize,
    pub registered: usize,
    pub points3d: usize,
    /// Mean reprojection error of the sparse points, pixels.
    pub mean_reprojection_error_px: f64,
    pub matcher: String,
    pub seconds: Vec<(String, f64)>,
    /// Whether this run reused an earlier calibration.
    #[serde(default)]
    pub reused: bool,
    /// Photos and settings this calibration was made from.
    pub fingerprint: String,
    pub warnings: Vec<String>,
}

const PHOTO_EXTENSIONS: &[&str] = &["jpg", "jpeg", "png", "tif", "tiff", "bmp"];

/// The folder holding the photos of a folder of plain photos (`DIR/images/` or `DIR` itself), or None where `dir`
/// is a calibrated scene (MVSNet `cams/` or a COLMAP model) or holds no image.
pub fn plain_photos_dir(dir: &Path) -> Option<PathBuf> {
    if dir.join("cams").is_dir() || find_model_dir(dir).is_some() {
        return None;
    }
    let images = dir.join("images");
    let folder = if images.is_dir() {
        images
    } else {
        dir.to_path_buf()
    };
    (!list_photos(&folder).is_empty()).then_some(folder)
}

/// The photo files in `dir`, sorted by name.
fn list_photos(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut photos: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| PHOTO_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    photos.sort();
    photos
}

/// Fingerprint of the photos (names and sizes) and the settings: a finished calibration with the same one is reused.
fn calibration_fingerprint(photos: &[PathBuf], cfg: &SfmConfig) -> String {
    let mut text = serde_json::to_string(cfg).unwrap_or_default();
    for p in photos {
        let len = std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
        text += &format!("\n{}:{len}", p.display());
    }
    format!("{:016x}", crate::select::fingerprint(text.as_bytes()))
}

/// Checks that COLMAP can be run, with a message that says how to install it.
pub fn check_colmap(cfg: &SfmConfig) -> Result<PathBuf> {
    let bin = cfg.binary();
    match Command::new(&bin).arg("help").stdout(Stdio::null()).stderr(Stdio::null()).status() {
        Ok(s) if s.success() => Ok(bin),
        _ => Err(Error::Other(format!(
            "a folder of plain photos is calibrated with COLMAP, but `{}` cannot be run: install it with \
             `bash scripts/install-colmap.sh` (Debian's colmap package, or `apt-get install colmap`), or point \
             MSDER_COLMAP or [sfm] colmap at the binary. A calibrated scene (MVSNet cams/ or a COLMAP workspace) \
             skips this step.",
            bin.display()
        ))),
    }
}

/// Calibrates the photos in `photos` (a folder of plain photos, see `plain_photos_dir`) into `sfm_dir`, or reuses a
/// finished calibration there. `progress(stage, done, total)` follows COLMAP's own progress lines.
pub fn calibrate(
    photos: &Path,
    sfm_dir: &Path,
    cfg: &SfmConfig,
    progress: &(dyn Fn(&str, usize, usize) + Sync),
) -> Result<SfmReport> {
    cfg.validate().map_err(Error::Config)?;
    let files = list_photos(photos);
    let n = files.len();
    if n < 3 {
        return Err(Error::format(
            photos,
            format!(
                "{n} photo(s): calibrating plain photos needs at least 3 overlapping photos of the scene \
                 (jpg, png, tif or bmp)"
            ),
        ));
    }
    let fingerprint = calibration_fingerprint(&files, cfg);
    let report_path = sfm_dir.join("sfm.json");
    if let Ok(text) = std::fs::read_to_string(&report_path) {
        if let Ok(mut old) = serde_json::from_str::<SfmReport>(&text) {
            if old.fingerprint == fingerprint && find_model_dir(Path::new(&old.workspace)).is_some()
            {
                log::info!(
                    "{}: reusing the calibration in {}",
                    photos.display(),
                    old.workspace
                );
                old.reused = true;
                return Ok(old);
            }
        }
    }
    let bin = check_colmap(cfg)?;
    // A calibration that did not finish is redone from the start (COLMAP's database would keep its features).
    for stale in ["database.db", "sparse", "dense", "sfm.json"] {
        let p = sfm_dir.join(stale);
        if p.is_dir() {
            std::fs::remove_dir_all(&p).map_err(|e| Error::io(&p, e))?;
        } else if p.exists() {
            std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
        }
    }
    let logs = sfm_dir.join("logs");
    std::fs::create_dir_all(&logs).map_err(|e| Error::io(&logs, e))?;
    let sparse = sfm_dir.join("sparse");
    std::fs::create_dir_all(&sparse).map_err(|e| Error::io(&sparse, e))?;
    let db = sfm_dir.join("database.db");
    let matcher = match cfg.matcher.as_str() {
        "auto" if n <= cfg.exhaustive_max_images => "exhaustive",
        "auto" => "sequential",
        m => m,
    };
    let mut seconds = Vec::new();
    let mut step = |name: &str, args: Vec<std::ffi::OsString>, total: usize| -> Result<()> {
        let t = Instant::now();
        run_step(
            &bin,
            name,
            &args,
            &logs.join(format!("{name}.log")),
            total,
            progress,
        )?;
        seconds.push((name.to_string(), t.elapsed().as_secs_f64()));
        Ok(())
    };
    let os = |s: &str| std::ffi::OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_os_string();
    step(
        "feature_extractor",
        vec![
            os("feature_extractor"),
            os("--database_path"),
            p(&db),
            os("--image_path"),
            p(photos),
            os("--ImageReader.camera_model"),
            os(&cfg.camera_model),
            os("--ImageReader.single_camera"),
            os(if cfg.single_camera { "1" } else { "0" }),
            os("--SiftExtraction.use_gpu"),
            os("0"),
        ],
        n,
    )?;
    let mut match_args = vec![
        os(&format!("{matcher}_matcher")),
        os("--database_path"),
        p(&db),
        os("--SiftMatching.use_gpu"),
        os("0"),
    ];
    if matcher == "sequential" {
        match_args.extend([
            os("--SequentialMatching.overlap"),
            os(&cfg.sequential_overlap.to_string()),
        ]);
    }
    step(&format!("{matcher}_matcher"), match_args, n)?;
    // The mapper exits with an error when no two photos match: that is the "registered none" case below.
    let mapped = step(
        "mapper",
        vec![
            os("mapper"),
            os("--database_path"),
            p(&db),
            os("--image_path"),
            p(photos),
            os("--output_path"),
            p(&sparse),
        ],
        n,
    );
    // The model with the most registered images (the mapper may split the photos into several).
    let mut best: Option<(PathBuf, ColmapModel)> = None;
    if let Ok(entries) = std::fs::read_dir(&sparse) {
        let mut dirs: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        dirs.sort();
        for d in dirs.into_iter().filter(|d| find_model_dir(d).is_some()) {
            let m = read_model(&d)?;
            if best
                .as_ref()
                .is_none_or(|(_, b)| m.images.len() > b.images.len())
            {
                best = Some((d, m));
            }
        }
    }
    let Some((model_dir, model)) = best.filter(|(_, m)| m.images.len() >= 2) else {
        if let Err(e) = mapped {
            log::warn!("{e}");
        }
        return Err(Error::format(
            photos,
            format!(
                "COLMAP registered none of the {n} photos (log: {}): are they photos of one scene, taken with \
                 enough overlap and texture?",
                logs.join("mapper.log").display()
            ),
        ));
    };
    if let Err(e) = &mapped {
        log::warn!("{e} (it still wrote a model, which is used)");
    }
    let registered = model.images.len();
    let dense = sfm_dir.join("dense");
    step(
        "image_undistorter",
        vec![
            os("image_undistorter"),
            os("--image_path"),
            p(photos),
            os("--input_path"),
            p(&model_dir),
            os("--output_path"),
            p(&dense),
            os("--output_type"),
            os("COLMAP"),
        ],
        registered,
    )?;
    let mut warnings = Vec::new();
    if 2 * registered < n {
        warnings.push(format!(
            "COLMAP registered only {registered} of the {n} photos: the cloud covers what they see (log: {})",
            logs.join("mapper.log").display()
        ));
    }
    let errors: Vec<f64> = model.points.values().map(|p| p.error).collect();
    let report = SfmReport {
        photos: photos.display().to_string(),
        workspace: dense.display().to_string(),
        images: n,
        registered,
        points3d: model.points.len(),
        mean_reprojection_error_px: errors.iter().sum::<f64>() / errors.len().max(1) as f64,
        matcher: matcher.to_string(),
        seconds,
        reused: false,
        fingerprint,
        warnings,
    };
    crate::io::write_json(&report_path, &report)?;
    Ok(report)
}

/// Runs one COLMAP step with its output in `log`, following its progress lines (`[i/N]` while extracting and
/// matching, `Registering image #id (k)` while mapping); a failure names the step and its log.
fn run_step(
    bin: &Path,
    name: &str,
    args: &[std::ffi::OsString],
    log: &Path,
    total: usize,
    progress: &(dyn Fn(&str, usize, usize) + Sync),
) -> Result<()> {
    let stage = format!("sfm {name}");
    progress(&stage, 0, total);
    // GLOG_logtostderr: COLMAP's glog lines come into our log instead of files of their own in /tmp.
    let mut child = Command::new(bin)
        .args(args)
        .env("GLOG_logtostderr", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| Error::Other(format!("cannot run {} {name}: {e}", bin.display())))?;
    let file = std::fs::File::create(log).map_err(|e| Error::io(log, e))?;
    let file = std::sync::Mutex::new(std::io::BufWriter::new(file));
    let (stdout, stderr) = (child.stdout.take(), child.stderr.take());
    std::thread::scope(|s| {
        let follow = |reader: Box<dyn std::io::Read + Send>| {
            for line in std::io::BufReader::new(reader)
                .lines()
                .map_while(|l| l.ok())
            {
                if let Some(done) = progress_of(&line) {
                    progress(&stage, done.min(total), total);
                }
                let _ = writeln!(file.lock().expect("log lock"), "{line}");
            }
        };
        if let Some(out) = stdout {
            s.spawn(move || follow(Box::new(out)));
        }
        if let Some(err) = stderr {
            s.spawn(move || follow(Box::new(err)));
        }
    });
    let status = child
        .wait()
        .map_err(|e| Error::Other(format!("{name}: {e}")))?;
    let _ = file.into_inner().map(|mut f| f.flush());
    if !status.success() {
        let tail: Vec<String> = std::fs::read_to_string(log)
            .unwrap_or_default()
            .lines()
            .rev()
            .take(5)
            .map(str::to_string)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect();
        return Err(Error::Other(format!(
            "COLMAP's {name} failed ({status}); its log is {}:\n{}",
            log.display(),
            tail.join("\n")
        )));
    }
    progress(&stage, total, total);
    Ok(())
}

/// Done count in one of COLMAP's progress lines.
fn progress_of(line: &str) -> Option<usize> {
    let line = line.trim();
    if let Some(rest) = line.strip_prefix("Registering image #") {
        // "Registering image #12 (11)": the 11th registered image.
        let k = rest.split_once('(')?.1.trim_end_matches(')');
        return k.trim().parse().ok();
    }
    // "Processed file [3/16]", "Matching block [1/2, 1/2]", "Matching image [4/16]", "Undistorting image [2/13]".
    let inner = line.split_once('[')?.1.split(']').next()?;
    let first = inner.split(',').next()?;
    let (done, _) = first.split_once('/')?;
    done.trim().parse().ok()
}

/// Removes the stamps of an earlier dense run in `out` (after a new calibration its cameras are no longer ours).
pub fn invalidate_dense_run(out: &Path) -> Result<()> {
    let dir = out.join("depth");
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok(());
    };
    for e in entries.filter_map(|e| e.ok()) {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "stamp") {
            std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
        }
    }
    Ok(())
}

/// How recovered cameras compare with known ones after the similarity that best maps the recovered centres onto the
/// known (Umeyama's least squares), over the views both have (matched by image name).
#[derive(Clone, Debug, Serialize)]
pub struct CameraComparison {
    pub views: usize,
    pub scale: f64,
    /// Rotation error of each matched camera, degrees: median and largest.
    pub rotation_median_deg: f64,
    pub rotation_max_deg: f64,
    /// Centre error relative to the known cameras' spread (mean distance from their centroid: a ring's radius).
    pub center_median_rel: f64,
    pub center_max_rel: f64,
    /// The similarity, recovered world to known world (a `msder score tnt --trans` matrix).
    #[serde(skip)]
    pub similarity: nalgebra::Matrix4<f64>,
}

/// Compares the cameras of `recovered` (an SfM calibration) with those of `known` (see `CameraComparison`).
pub fn compare_cameras(
    known: &crate::scene::Scene,
    recovered: &crate::scene::Scene,
) -> Result<CameraComparison> {
    use nalgebra::{Matrix3, Vector3};
    let pairs: Vec<(&crate::camera::Camera, &crate::camera::Camera)> = recovered
        .views
        .iter()
        .filter_map(|r| {
            let file = |n: &str| Path::new(n).file_name().map(|f| f.to_os_string());
            known
                .views
                .iter()
                .find(|k| file(&k.name) == file(&r.name))
                .map(|k| (&k.camera, &r.camera))
        })
        .collect();
    if pairs.len() < 3 {
        return Err(Error::Other(format!(
            "only {} of the recovered views have a known camera of the same name: at least 3 are needed",
            pairs.len()
        )));
    }
    let n = pairs.len() as f64;
    let (dst, src): (Vec<Vector3<f64>>, Vec<Vector3<f64>>) =
        pairs.iter().map(|(k, r)| (k.center(), r.center())).unzip();
    let mean = |v: &[Vector3<f64>]| v.iter().sum::<Vector3<f64>>() / n;
    let (mu_d, mu_s) = (mean(&dst), mean(&src));
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (d, s) in dst.iter().zip(&src) {
        cov += (d - mu_d) * (s - mu_s).transpose() / n;
        var_s += (s - mu_s).norm_squared() / n;
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u.expect("u"), svd.v_t.expect("v_t"));
    let sign = (u.determinant() * v_t.determinant()).signum();
    let d = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, sign));
    let rotation = u * d * v_t;
    let scale = (svd
        .singular_values
        .component_mul(&Vector3::new(1.0, 1.0, sign)))
    .sum()
        / var_s;
    let translation = mu_d - scale * rotation * mu_s;
    let spread = dst.iter().map(|d| (d - mu_d).norm()).sum::<f64>() / n;
    let mut rot_err: Vec<f64> = pairs
        .iter()
        .map(|(k, r)| {
            let e = k.r * rotation * r.r.transpose();
            let cos = ((e.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
            cos.acos().to_degrees()
        })
        .collect();
    let mut center_err: Vec<f64> = dst
        .iter()
        .zip(&src)
        .map(|(d, s)| (scale * rotation * s + translation - d).norm() / spread)
        .collect();
    rot_err.sort_by(f64::total_cmp);
    center_err.sort_by(f64::total_cmp);
    let mut similarity = nalgebra::Matrix4::identity();
    similarity
        .fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(scale * rotation));
    similarity
        .fixed_view_mut::<3, 1>(0, 3)
        .copy_from(&translation);
    Ok(CameraComparison {
        views: pairs.len(),
        scale,
        rotation_median_deg: rot_err[rot_err.len() / 2],
        rotation_max_deg: rot_err[rot_err.len() - 1],
        center_median_rel: center_err[center_err.len() / 2],
        center_max_rel: center_err[center_err.len() - 1],
        similarity,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn progress_lines_of_colmap_are_read() {
        assert_eq!(progress_of("Processed file [3/16]"), Some(3));
        assert_eq!(progress_of("Matching block [2/4, 1/4] in 8.152s"), Some(2));
        assert_eq!(progress_of("Registering image #12 (11)"), Some(11));
        assert_eq!(progress_of("Undistorting image [2/13]"), Some(2));
        assert_eq!(progress_of("  Features:        1604"), None);
        assert_eq!(progress_of("Bundle adjustment report"), None);
    }

    #[test]
    fn a_folder_is_plain_photos_only_without_cameras() {
        let d = tempfile::tempdir().unwrap();
        assert_eq!(plain_photos_dir(d.path()), None, "no images");
        std::fs::write(d.path().join("a.JPG"), b"x").unwrap();
        std::fs::write(d.path().join("notes.txt"), b"x").unwrap();
        assert_eq!(plain_photos_dir(d.path()), Some(d.path().to_path_buf()));
        std::fs::create_dir(d.path().join("images")).unwrap();
        std::fs::write(d.path().join("images/b.png"), b"x").unwrap();
        assert_eq!(plain_photos_dir(d.path()), Some(d.path().join("images")));
        std::fs::create_dir(d.path().join("cams")).unwrap();
        assert_eq!(plain_photos_dir(d.path()), None, "an MVSNet scene");
    }

    #[test]
    fn cameras_moved_by_a_similarity_compare_exactly_and_the_similarity_is_found() {
        use crate::camera::Camera;
        use nalgebra::{Rotation3, Vector3};
        let known: Vec<Camera> = (0..8)
            .map(|i| {
                let a = i as f64 * 0.7;
                let eye = Vector3::new(3.0 * a.cos(), 0.5 * (i % 3) as f64, 3.0 * a.sin());
                Camera::look_at(eye, Vector3::zeros(), Vector3::y(), 500.0, 640, 480)
            })
            .collect();
        // Recovered world = known world mapped by x -> s R x + t (then the recovered cameras see the same images).
        let (s, r, t) = (
            0.37,
            Rotation3::from_euler_angles(0.3, -1.1, 2.0).into_inner(),
            Vector3::new(4.0, -2.0, 9.0),
        );
        let recovered: Vec<Camera> = known
            .iter()
            .map(|c| {
                let rr = c.r * r.transpose();
                let center = s * r * c.center() + t;
                Camera::new(c.k, rr, -rr * center, 640, 480)
            })
            .collect();
        let scene = |cams: &[Camera]| crate::scene::Scene {
            root: PathBuf::new(),
            format: crate::scene::SceneFormat::Colmap,
            views: cams
                .iter()
                .enumerate()
                .map(|(i, c)| crate::scene::View {
                    name: format!("{i:08}.png"),
                    image_path: PathBuf::new(),
                    camera: c.clone(),
                    depth_range: None,
                })
                .collect(),
            pairs: None,
            sparse: None,
        };
        let c = compare_cameras(&scene(&known), &scene(&recovered)).unwrap();
        assert_eq!(c.views, 8);
        assert!((c.scale - 1.0 / s).abs() < 1e-9, "{}", c.scale);
        assert!(
            c.rotation_max_deg < 1e-5 && c.center_max_rel < 1e-9,
            "{c:?}"
        );
        let p = Vector3::new(0.3, 0.2, -0.1);
        let q = s * r * p + t;
        let back = c.similarity * q.push(1.0);
        assert!((back.xyz() - p).norm() < 1e-9);
    }

    #[test]
    fn bad_settings_are_refused() {
        let bad = |f: fn(&mut SfmConfig)| {
            let mut c = SfmConfig::default();
            f(&mut c);
            c.validate().unwrap_err()
        };
        assert!(bad(|c| c.matcher = "vocab".into()).contains("sfm.matcher"));
        assert!(bad(|c| c.camera_model = "FISH".into()).contains("sfm.camera_model"));
        assert!(SfmConfig::default().validate().is_ok());
    }
}
