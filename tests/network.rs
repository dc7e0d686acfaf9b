//! The network without training: Gauss-Newton refinement on image features, the fused and differentiable GN
//! agreeing, the full network on generated scenes (3 and 5 views) and, with MSDER_DATA, on dtu_scan65.

mod common;

use candle_core::{Device, Tensor};
use msder::camera::ViewWarp;
use msder::io::read_pfm;
use msder::mvs::infer::{batch_views, infer_view, infer_view_cached, prepare_batch, ViewCache};
use msder::mvs::net::refine::{gauss_newton_step, gauss_newton_step_tensor, GnParams};
use msder::mvs::{Architecture, DepthConfig, Weights};
use msder::scene::Scene;
use msder::select::{select_views, SelectConfig};
use msder::synth::Preset;
use rand::{Rng, SeedableRng};

/// Grey image blurred by a 3x3 box: lightly smoothed "features" for the refinement test (more blur flattens the
/// texture gradients the step needs).
fn smoothed(img: &image::RgbImage) -> Vec<f32> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut a: Vec<f32> = img
        .pixels()
        .map(|p| (p.0[0] as f32 + p.0[1] as f32 + p.0[2] as f32) / 765.0)
        .collect();
    for _ in 0..1 {
        let mut b = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (mut s, mut n) = (0.0, 0.0);
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if xx >= 0 && yy >= 0 && (xx as usize) < w && (yy as usize) < h {
                            s += a[yy as usize * w + xx as usize];
                            n += 1.0;
                        }
                    }
                }
                b[y * w + x] = s / n;
            }
        }
        a = b;
    }
    a
}

struct GnSetup {
    gt: Vec<f32>,
    /// Pixels whose surface point every source sees (not occluded, inside): the photometric residual is
    /// meaningful only there.
    seen_by_all: Vec<bool>,
    noisy: Vec<f32>,
    f_ref: Vec<f32>,
    f_src: Vec<f32>,
    warps: Vec<ViewWarp>,
    dims: (usize, usize, usize),
    params: GnParams,
}

fn gn_setup() -> GnSetup {
    // Identical lighting in every view: the photometric residual is then zero at the true depth, which isolates
    // the Gauss-Newton mechanics from shading changes (learned features are what handles those).
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("s");
    let opts = msder::synth::SynthOptions {
        lighting_jitter: 0.0,
        ..common::small_options(Preset::Dtu, 8, 21)
    };
    msder::synth::write_scene(&opts, &root).unwrap();
    let scene = Scene::load(&root).unwrap();
    let sel = select_views(&scene, &SelectConfig::default()).unwrap();
    let r = 0;
    let sources: Vec<usize> = sel.pairs[r].sources.iter().take(4).map(|s| s.0).collect();
    let cam0 = &scene.views[r].camera;
    let (w, h) = (cam0.width as usize, cam0.height as usize);
    let gt = read_pfm(&root.join("gt_depth/00000000.pfm")).unwrap().data;
    let range = scene.views[r].depth_range.clone().unwrap();
    let interval2 = (range.max - range.min) / 47.0 * 0.25;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let noisy: Vec<f32> = gt
        .iter()
        .map(|&d| {
            if d > 0.0 {
                d + rng.random_range(-2.0..2.0) * interval2 as f32
            } else {
                0.0
            }
        })
        .collect();
    let f_ref = smoothed(&scene.load_image(r).unwrap());
    let f_src: Vec<f32> = sources
        .iter()
        .flat_map(|&s| smoothed(&scene.load_image(s).unwrap()))
        .collect();
    let warps: Vec<ViewWarp> = sources
        .iter()
        .map(|&s| ViewWarp::new(cam0, &scene.views[s].camera))
        .collect();
    let src_depth: Vec<_> = sources
        .iter()
        .map(|s| read_pfm(&root.join(format!("gt_depth/{s:08}.pfm"))).unwrap())
        .collect();
    // A pixel counts when every source sees its surface point, and the 9x9 neighbourhoods in the reference and
    // in each source show one smooth surface: the smoothed features mix surfaces near depth edges.
    let smooth_around = |d: &msder::io::FloatImage, u: f64, v: f64, z: f64| -> bool {
        let (ui, vi) = (u.round() as i64, v.round() as i64);
        (-4..=4).all(|dy| {
            (-4..=4).all(|dx| {
                let (xx, yy) = (ui + dx, vi + dy);
                xx >= 0
                    && yy >= 0
                    && (xx as usize) < d.width
                    && (yy as usize) < d.height
                    && (d.get(xx as usize, yy as usize) as f64 - z).abs() < 0.02 * z
            })
        })
    };
    let ref_depth = read_pfm(&root.join("gt_depth/00000000.pfm")).unwrap();
    let seen_by_all = (0..w * h)
        .map(|p| {
            let z = gt[p] as f64;
            let (x, y) = ((p % w) as f64, (p / w) as f64);
            z > 0.0
                && smooth_around(&ref_depth, x, y, z)
                && sources.iter().enumerate().all(|(k, &s)| {
                    let pt = cam0.back_project(x, y, z);
                    match scene.views[s].camera.project(&pt) {
                        Some((u, v, zs)) => {
                            src_depth[k]
                                .bilinear(u, v, true)
                                .is_some_and(|d| (d - zs).abs() < 0.005 * zs)
                                && smooth_around(&src_depth[k], u, v, zs)
                        }
                        None => false,
                    }
                })
        })
        .collect();
    GnSetup {
        gt,
        seen_by_all,
        noisy,
        f_ref,
        f_src,
        warps,
        dims: (1, h, w),
        params: GnParams {
            eps: 1e-6,
            max_step: 4.0 * interval2 as f32,
            max_step_per_depth_sq: None,
        },
    }
}

fn median_abs_error(d: &[f32], gt: &[f32], mask: &[bool]) -> f64 {
    let mut e: Vec<f64> = d
        .iter()
        .zip(gt)
        .zip(mask)
        .filter(|(_, &m)| m)
        .map(|((a, b), _)| (*a as f64 - *b as f64).abs())
        .collect();
    e.sort_by(f64::total_cmp);
    e[e.len() / 2]
}

#[test]
fn one_gauss_newton_step_halves_the_median_error() {
    let s = gn_setup();
    let before = median_abs_error(&s.noisy, &s.gt, &s.seen_by_all);
    let (after_map, stats) =
        gauss_newton_step(&s.noisy, &s.f_ref, &s.f_src, &s.warps, s.dims, s.params);
    let after = median_abs_error(&after_map, &s.gt, &s.seen_by_all);
    let n = s.seen_by_all.iter().filter(|&&m| m).count();
    println!(
        "median |depth error| over the {n} pixels all sources see: {before:.3} -> {after:.3} mm; accepted {} of {} pixels",
        stats.accepted, stats.considered
    );
    assert!(n > 5_000, "{n}");
    assert!(after <= 0.5 * before, "{before} -> {after}");
}

#[test]
fn accepted_updates_never_increase_the_residual() {
    let s = gn_setup();
    let (after, _) = gauss_newton_step(&s.noisy, &s.f_ref, &s.f_src, &s.warps, s.dims, s.params);
    let (_, h, w) = s.dims;
    let energy = |d: &[f32], p: usize| -> Option<f64> {
        let (x, y) = (p % w, p / w);
        let mut e = 0.0;
        for (k, wp) in s.warps.iter().enumerate() {
            // The sources the step used: those that see the pixel at its starting depth.
            let (u0, v0) = wp.project(&wp.ray(x as f64, y as f64), s.noisy[p] as f64)?;
            if !(u0 >= 0.0 && v0 >= 0.0 && u0 <= (w - 1) as f64 && v0 <= (h - 1) as f64) {
                continue;
            }
            let (u, v) = wp.project(&wp.ray(x as f64, y as f64), d[p] as f64)?;
            let taps = msder::sampling::bilinear_taps(u, v, h, w);
            let r =
                msder::sampling::sample(&s.f_src[k * h * w..(k + 1) * h * w], &taps) - s.f_ref[p];
            e += (r as f64).powi(2);
        }
        Some(e)
    };
    let mut changed = 0;
    for p in 0..h * w {
        if after[p] != s.noisy[p] {
            changed += 1;
            let (e0, e1) = (energy(&s.noisy, p).unwrap(), energy(&after, p).unwrap());
            assert!(
                e1 <= e0 * (1.0 + 1e-5) + 1e-9,
                "pixel {p}: residual {e0} -> {e1}"
            );
        }
    }
    assert!(changed > 1000, "only {changed} pixels changed");
}

#[test]
fn fused_and_differentiable_steps_agree() {
    let s = gn_setup();
    let (_, h, w) = s.dims;
    // A crop keeps the tensor version quick.
    let dev = Device::Cpu;
    // The fixed bound, and the bound that follows depth^2 (the same at the mean depth, half of it a third nearer).
    let mean = s.gt.iter().map(|&d| d as f64).sum::<f64>() / s.gt.len() as f64;
    let per_depth = GnParams {
        max_step_per_depth_sq: Some((s.params.max_step as f64 / (mean * mean)) as f32),
        ..s.params
    };
    for params in [s.params, per_depth] {
        let (fused, _) = gauss_newton_step(&s.noisy, &s.f_ref, &s.f_src, &s.warps, s.dims, params);
        let t = gauss_newton_step_tensor(
            &Tensor::from_vec(s.noisy.clone(), (h, w), &dev).unwrap(),
            &Tensor::from_vec(s.f_ref.clone(), (1, h, w), &dev).unwrap(),
            &Tensor::from_vec(s.f_src.clone(), (s.warps.len(), 1, h, w), &dev).unwrap(),
            &s.warps,
            params,
        )
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
        let close = fused
            .iter()
            .zip(&t)
            .filter(|(a, b)| (**a - **b).abs() <= 1e-3 * a.abs().max(1.0))
            .count();
        let share = close as f64 / fused.len() as f64;
        println!(
            "fused and differentiable Gauss-Newton agree on {share:.5} of the pixels ({params:?})"
        );
        assert!(share > 0.999, "{share}");
    }
}

fn run_network(views: usize, size: (u32, u32)) {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("s");
    let opts = msder::synth::SynthOptions {
        preset: Preset::Dtu,
        views: 6,
        width: size.0,
        height: size.1,
        seed: 22,
        gt_spacing: 4.0,
        lighting_jitter: 1.0,
        ..Default::default()
    };
    msder::synth::write_scene(&opts, &root).unwrap();
    let scene = Scene::load(&root).unwrap();
    let cfg = DepthConfig {
        num_views: views,
        ..Default::default()
    };
    let net = Weights::random(&cfg.architecture, 1)
        .unwrap()
        .network(&Device::Cpu)
        .unwrap();
    let sel = select_views(&scene, &SelectConfig::default()).unwrap();
    let sources: Vec<usize> = sel.pairs[0].sources.iter().map(|s| s.0).collect();
    let r = infer_view(&scene, &net, &cfg, 0, &sources, &Device::Cpu).unwrap();
    assert_eq!((r.width, r.height), (size.0 as usize, size.1 as usize));
    assert_eq!(r.sources.len(), views - 1);
    let range = scene.views[0].depth_range.clone().unwrap();
    assert!(r
        .depth
        .iter()
        .all(|d| d.is_finite() && *d as f64 > range.min * 0.5 && (*d as f64) < range.max * 1.5));
    assert!(r.confidence.iter().all(|c| (0.0..=1.0).contains(c)));
}

/// Every reference view of a generated scene at an odd size, inferred with views reused between batches (a
/// budget that keeps all, and one that keeps two and evicts) and without: the same maps, bit for bit.
#[test]
fn reusing_views_between_reference_views_changes_no_map() {
    let d = tempfile::tempdir().unwrap();
    let root = d.path().join("s");
    let opts = msder::synth::SynthOptions {
        preset: Preset::Dtu,
        views: 6,
        width: 163,
        height: 125,
        seed: 23,
        gt_spacing: 4.0,
        ..Default::default()
    };
    msder::synth::write_scene(&opts, &root).unwrap();
    let scene = Scene::load(&root).unwrap();
    let cfg = DepthConfig {
        num_views: 4,
        ..Default::default()
    };
    let net = Weights::random(&cfg.architecture, 2)
        .unwrap()
        .network(&Device::Cpu)
        .unwrap();
    let sel = select_views(&scene, &SelectConfig::default()).unwrap();
    let sources = |v: usize| -> Vec<usize> { sel.pairs[v].sources.iter().map(|s| s.0).collect() };
    let schedule: Vec<Vec<usize>> = (0..scene.len())
        .map(|v| batch_views(v, &sources(v), cfg.num_views))
        .collect();
    let plain: Vec<_> = (0..scene.len())
        .map(|v| infer_view(&scene, &net, &cfg, v, &sources(v), &Device::Cpu).unwrap())
        .collect();
    let mut hits = Vec::new();
    // A 168x128 view holds about 1.35 MiB: 3 MiB keeps two.
    for budget in [64, 3] {
        let mut cache = ViewCache::new(budget, schedule.clone());
        for (v, want) in plain.iter().enumerate() {
            let got =
                infer_view_cached(&scene, &net, &cfg, v, &sources(v), &Device::Cpu, &mut cache)
                    .unwrap();
            assert_eq!(
                got.depth, want.depth,
                "view {v}, budget {budget} MiB: depth"
            );
            assert_eq!(got.confidence, want.confidence, "view {v}: confidence");
            assert_eq!(got.stage1.data, want.stage1.data, "view {v}: stage-1 depth");
            assert_eq!(got.sources, want.sources);
        }
        assert_eq!(cache.hits + cache.misses, 6 * 4);
        hits.push(cache.hits);
    }
    // With room for every view each is computed once; with two, some twice.
    assert_eq!(hits[0], 6 * 4 - 6, "{hits:?}");
    assert!(hits[1] > 0 && hits[1] < hits[0], "{hits:?}");
}

#[test]
fn full_network_runs_with_3_and_5_views_at_640x512() {
    run_network(3, (640, 512));
    run_network(5, (640, 512));
}

#[test]
fn odd_image_sizes_are_padded_and_cropped_back() {
    run_network(3, (203, 117));
}

#[test]
fn weights_round_trip_and_mismatches_are_clear_errors() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("m.safetensors");
    let arch = Architecture::default();
    let w = Weights::random(&arch, 3).unwrap();
    w.save(&p).unwrap();
    let back = Weights::load(&p).unwrap();
    assert_eq!(back.arch, arch);
    for (k, t) in &w.tensors {
        let a = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = back.tensors[k]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(a, b, "{k}");
    }
    let other = Architecture {
        stage1_planes: 32,
        ..Default::default()
    };
    let e = back.check_architecture(&other, &p).unwrap_err().to_string();
    assert!(
        e.contains("m.safetensors") && e.contains("architecture"),
        "{e}"
    );
    // A file with a tensor of the wrong shape.
    let mut bad = Weights::random(&arch, 3).unwrap();
    let name = bad.tensors.keys().next().unwrap().clone();
    bad.tensors.insert(
        name.clone(),
        Tensor::zeros((2, 2), candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let q = d.path().join("bad.safetensors");
    bad.save(&q).unwrap();
    let e = Weights::load(&q).unwrap_err().to_string();
    assert!(e.contains("bad.safetensors") && e.contains(&name), "{e}");
    std::fs::write(&q, b"not a model").unwrap();
    assert!(Weights::load(&q)
        .unwrap_err()
        .to_string()
        .contains("bad.safetensors"));
}

#[test]
fn dtu_scan65_full_resolution_with_random_weights() {
    let Some(data) = common::real_data() else {
        eprintln!("skipped: MSDER_DATA is not set");
        return;
    };
    let scene = Scene::load(&data.join("dtu_scan65")).unwrap();
    let cfg = DepthConfig::default();
    let net = Weights::random(&cfg.architecture, 1)
        .unwrap()
        .network(&Device::Cpu)
        .unwrap();
    let sel = select_views(&scene, &SelectConfig::default()).unwrap();
    let sources: Vec<usize> = sel.pairs[24].sources.iter().map(|s| s.0).collect();
    let (batch, _) = prepare_batch(&scene, &[24, sources[0]], 0, &Device::Cpu).unwrap();
    assert_eq!(batch.images.dims4().unwrap(), (2, 3, 1200, 1600));
    let r = infer_view(&scene, &net, &cfg, 24, &sources, &Device::Cpu).unwrap();
    assert_eq!((r.width, r.height, r.sources.len()), (1600, 1200, 4));
    assert!(r.depth.iter().all(|d| d.is_finite()));
}

/// With random weights the learned costs carry no information, so a large census weight alone must bring the
/// stage-1 depth of a textured stereo pair close to the ground truth (a wrong sign or a misplaced warp would
/// drive it away).
#[test]
fn census_cost_steers_random_weights_to_the_true_depth() {
    let (_dir, root, _) = common::generated_scene(Preset::Stereo, 2, 23);
    let scene = Scene::load(&root).unwrap();
    let gt = read_pfm(&root.join("gt_depth/00000000.pfm")).unwrap();
    let range = scene.views[0].depth_range.clone().unwrap();
    let net = Weights::random(&Architecture::default(), 1)
        .unwrap()
        .network(&Device::Cpu)
        .unwrap();
    let median_rel = |census_weight: f64| {
        let cfg = DepthConfig {
            num_views: 2,
            census_weight,
            ..Default::default()
        };
        let r = infer_view(&scene, &net, &cfg, 0, &[1], &Device::Cpu).unwrap();
        // Stage 1 (at a quarter of the size, against the GT at each block's centre): stage 2 and the refinement
        // with random weights move the depth by up to an interval on their own.
        let s1 = &r.stage1;
        let mut rel = Vec::new();
        for y in 0..s1.height {
            for x in 0..s1.width {
                let g = gt.data[(4 * y + 2) * gt.width + 4 * x + 2] as f64;
                if g >= range.min && g <= range.max {
                    rel.push((s1.data[y * s1.width + x] as f64 - g).abs() / g);
                }
            }
        }
        rel.sort_by(f64::total_cmp);
        rel[rel.len() / 2]
    };
    let (without, with) = (median_rel(0.0), median_rel(128.0));
    println!(
        "random weights: median relative depth error {without:.4} without census, {with:.4} with"
    );
    assert!(with < 0.015, "{with}");
    assert!(with < 0.1 * without, "{with} vs {without}");
}
