//! Semi-supervised training on scenes without ground truth (`msder train --unlabeled`): pseudo-labels keep only
//! geometrically consistent pixels (checked against a generated scene's exact depth), training uses and caches them,
//! and folders that cannot be trained on are named.

mod common;

use msder::mvs::train::unlabeled::{open_unlabeled, pseudo_label_scene, PseudoLabelConfig};
use msder::mvs::DepthConfig;
use msder::synth::Preset;

fn shipped_net() -> msder::mvs::MsderNet {
    let (w, _, _) = msder::pipeline::ModelSource::Shipped.load().unwrap();
    w.network(&candle_core::Device::Cpu).unwrap()
}

/// Relative errors of `depth` against GT where both are known.
fn relative_errors(depth: &[f32], gt: &[f32]) -> Vec<f64> {
    let mut e: Vec<f64> = depth
        .iter()
        .zip(gt)
        .filter(|(d, g)| **d > 0.0 && **g > 0.0)
        .map(|(d, g)| ((*d - *g) / *g).abs() as f64)
        .collect();
    e.sort_by(f64::total_cmp);
    e
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q) as usize]
}

#[test]
fn pseudo_labels_keep_only_consistent_pixels() {
    let (_d, root, _) = common::generated_scene(Preset::Dtu, 6, 17);
    let (scene, pairs) = open_unlabeled(&root).unwrap();
    let cache = _d.path().join("pseudo");
    let pl = PseudoLabelConfig {
        max_dim: 320,
        ..Default::default()
    };
    let net = shipped_net();
    let cfg = DepthConfig::default();
    let ps = pseudo_label_scene(&scene, &pairs, &net, &cfg, &pl, &cache, |_, _| {}).unwrap();
    assert_eq!(ps.views.len(), 6);
    let (mut all, mut kept, mut labelled, mut pixels) = (Vec::new(), Vec::new(), 0usize, 0usize);
    for (v, pv) in ps.views.iter().enumerate() {
        let gt = msder::io::read_pfm(&root.join(format!("gt_depth/{v:08}.pfm"))).unwrap();
        assert_eq!((gt.width, gt.height), (320, 256));
        let map = msder::io::read_pfm(&msder::mvs::infer::run_paths(&cache, v).depth).unwrap();
        all.extend(relative_errors(&map.data, &gt.data));
        kept.extend(relative_errors(&pv.depth, &gt.data));
        labelled += pv.depth.iter().filter(|&&d| d > 0.0).count();
        pixels += gt.data.iter().filter(|&&g| g > 0.0).count();
        // Weights are the confidence where a label is kept, 0 elsewhere.
        for (d, w) in pv.depth.iter().zip(&pv.weight) {
            assert!((*d > 0.0 || *w == 0.0) && (0.0..=1.0).contains(w));
        }
    }
    all.sort_by(f64::total_cmp);
    kept.sort_by(f64::total_cmp);
    let share = labelled as f64 / pixels as f64;
    let over = |e: &[f64]| e.iter().filter(|&&x| x > 0.01).count() as f64 / e.len() as f64;
    println!(
        "labelled {:.1}% of the GT pixels; median rel. error all {:.4}% kept {:.4}%; p90 all {:.3}% kept {:.3}%; \
         > 1%: all {:.1}% kept {:.1}%",
        100.0 * share,
        100.0 * quantile(&all, 0.5),
        100.0 * quantile(&kept, 0.5),
        100.0 * quantile(&all, 0.9),
        100.0 * quantile(&kept, 0.9),
        100.0 * over(&all),
        100.0 * over(&kept)
    );
    assert!(share > 0.2, "only {:.1}% labelled", 100.0 * share);
    // The check removes the wrong pixels: few kept labels are off by more than 1%, far fewer than in the maps.
    assert!(
        over(&kept) < 0.05,
        "{:.1}% of the kept labels off by > 1%",
        100.0 * over(&kept)
    );
    assert!(over(&kept) < 0.5 * over(&all));
    assert!(quantile(&kept, 0.9) < quantile(&all, 0.9));
    // The maps were cached: a second call reads them back and gives the same labels.
    let again = pseudo_label_scene(&scene, &pairs, &net, &cfg, &pl, &cache, |_, _| {}).unwrap();
    assert!(again
        .views
        .iter()
        .zip(&ps.views)
        .all(|(a, b)| a.depth == b.depth));
}

#[test]
fn unlabeled_folders_that_cannot_be_trained_on_are_named() {
    let d = tempfile::tempdir().unwrap();
    let empty = d.path().join("not-a-scene");
    std::fs::create_dir_all(&empty).unwrap();
    let e = open_unlabeled(&empty).err().unwrap().to_string();
    assert!(e.contains("not-a-scene"), "{e}");
    // A scene whose pair.txt gives no view a source.
    let (_s, root, _) = common::generated_scene(Preset::Dtu, 3, 3);
    let mut text = String::from("3\n");
    for v in 0..3 {
        text += &format!("{v}\n0\n");
    }
    std::fs::write(root.join("pair.txt"), text).unwrap();
    let e = open_unlabeled(&root).err().unwrap().to_string();
    assert!(
        e.contains(&root.display().to_string()) && e.contains("no view has a usable source"),
        "{e}"
    );
    // Through the CLI: a clear error and a non-zero exit.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_msder"))
        .args(["train", "--epochs", "1", "--steps-per-epoch", "1", "--out"])
        .arg(d.path().join("m.safetensors"))
        .arg("--unlabeled")
        .arg(&empty)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("not-a-scene") && !err.contains("panicked"),
        "{err}"
    );
}

#[test]
fn training_with_unlabeled_scenes_uses_their_pseudo_labels_and_resumes() {
    use msder::mvs::train::{pseudo_dir, train, TrainOptions};
    use msder::mvs::Weights;
    let (d, root, _) = common::generated_scene(Preset::Dtu, 5, 23);
    // No ground truth beside it: it is an unlabeled scene.
    std::fs::remove_dir_all(root.join("gt_depth")).unwrap();
    let out = d.path().join("m.safetensors");
    let mut opts = TrainOptions {
        out: out.clone(),
        epochs: 1,
        steps_per_epoch: 2,
        width: 128,
        height: 96,
        views: 3,
        seed: 4,
        lr: 1e-4,
        checkpoint_every: 2,
        validation_samples: 1,
        unlabeled: vec![root.clone()],
        unlabeled_share: 1.0,
        pseudo: PseudoLabelConfig {
            max_dim: 160,
            ..Default::default()
        },
        pseudo_rounds: 2,
        // Both unlabeled losses on, so that their gradients go through a training step.
        loss: msder::mvs::train::LossWeights {
            photometric: 1.0,
            smoothness: 0.1,
            ..Default::default()
        },
        command: "test".into(),
        ..Default::default()
    };

    let cfg = DepthConfig::default();
    opts.init = Some(d.path().join("shipped.safetensors"));
    std::fs::write(opts.init.as_ref().unwrap(), msder::pipeline::SHIPPED_MODEL).unwrap();
    let mut losses = Vec::new();
    train(&opts, &cfg, |_, _, l, _| losses.push(l)).unwrap();
    assert!(losses.iter().all(|l| l.is_finite()), "{losses:?}");
    // Two rounds of one step each: each made its own labels (five views' maps and labels).
    for round in 0..2 {
        let dir = pseudo_dir(&out, round, 0);
        for v in 0..5 {
            assert!(
                dir.join(format!("pseudo/{v:08}.pfm")).is_file(),
                "round {round} view {v}"
            );
        }
    }
    // Resuming for one more step (round 1 of a 3-step, 2-round run) reuses round 1's maps.
    let stamp = std::fs::metadata(pseudo_dir(&out, 1, 0).join("depth/00000000.pfm"))
        .unwrap()
        .modified()
        .unwrap();
    opts.init = None;
    opts.resume = Some(out.with_extension("ckpt.safetensors"));
    opts.steps_per_epoch = 3;
    let mut steps = Vec::new();
    train(&opts, &cfg, |s, _, _, _| steps.push(s)).unwrap();
    assert_eq!(steps, vec![3]);
    let again = std::fs::metadata(pseudo_dir(&out, 1, 0).join("depth/00000000.pfm"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(stamp, again, "the cached maps were reused");
    let w = Weights::load(&out).unwrap();
    assert!(w.metadata["msder.train.options"].contains("unlabeled"));
}

/// A generated scene's reference and two sources as raw images, cameras and the reference's exact depth.
fn photometric_setup(
    seed: u64,
) -> (
    tempfile::TempDir,
    candle_core::Tensor,
    Vec<msder::camera::Camera>,
    Vec<f32>,
    (usize, usize),
) {
    let (d, root, _) = common::generated_scene(Preset::Dtu, 6, seed);
    let (scene, pairs) = open_unlabeled(&root).unwrap();
    let sources: Vec<usize> = pairs
        .iter()
        .find(|p| p.reference == 0)
        .unwrap()
        .sources
        .iter()
        .take(2)
        .map(|s| s.0)
        .collect();
    let views: Vec<usize> = std::iter::once(0).chain(sources).collect();
    let imgs: Vec<_> = views
        .iter()
        .map(|&v| scene.load_image(v).unwrap())
        .collect();
    let cams = views
        .iter()
        .map(|&v| scene.views[v].camera.clone())
        .collect();
    let raw = msder::mvs::train::photometric::raw_images(&imgs, &candle_core::Device::Cpu).unwrap();
    let gt = msder::io::read_pfm(&root.join("gt_depth/00000000.pfm")).unwrap();
    // Pixels without a surface keep the mean depth: they cost the same at every scale below.
    let valid: Vec<f32> = gt.data.iter().copied().filter(|&g| g > 0.0).collect();
    let mean = valid.iter().sum::<f32>() / valid.len() as f32;
    let depth = gt
        .data
        .iter()
        .map(|&g| if g > 0.0 { g } else { mean })
        .collect();
    (d, raw, cams, depth, (gt.width, gt.height))
}

#[test]
fn the_photometric_loss_is_lowest_at_the_true_depth_and_grows_away_from_it() {
    use candle_core::Tensor;
    use msder::mvs::train::photometric::{photometric_loss, smoothness_loss};
    let (_d, raw, cams, depth, (w, h)) = photometric_setup(31);
    let dev = candle_core::Device::Cpu;
    let loss_at = |scale: f32| {
        let d: Vec<f32> = depth.iter().map(|&x| x * scale).collect();
        let t = Tensor::from_vec(d, (h, w), &dev).unwrap();
        let (l, seen) = photometric_loss(&raw, &cams, &t, 1).unwrap();
        (l.to_scalar::<f32>().unwrap(), seen)
    };
    let scales = [0.96f32, 0.98, 0.99, 1.0, 1.01, 1.02, 1.04];
    let losses: Vec<(f32, f64)> = scales.iter().map(|&s| loss_at(s)).collect();
    println!("{:?}", scales.iter().zip(&losses).collect::<Vec<_>>());
    let (at_truth, seen) = losses[3];
    assert!(
        seen > 0.5,
        "the sources see {:.0}% of the reference",
        100.0 * seen
    );
    for i in 0..3 {
        assert!(
            losses[i].0 > losses[i + 1].0,
            "not growing below the truth: {losses:?}"
        );
    }
    for i in 3..6 {
        assert!(
            losses[i + 1].0 > losses[i].0,
            "not growing above the truth: {losses:?}"
        );
    }
    assert!(
        losses[0].0 > 1.5 * at_truth && losses[6].0 > 1.5 * at_truth,
        "{losses:?}"
    );
    // Smoothness: a depth that is smooth where the image is has a lower cost than the same depth with noise.
    let truth = Tensor::from_vec(depth.clone(), (h, w), &dev).unwrap();
    let noisy: Vec<f32> = depth
        .iter()
        .enumerate()
        .map(|(i, &x)| x * (1.0 + 0.01 * ((i * 7919 % 13) as f32 / 6.0 - 1.0)))
        .collect();
    let noisy = Tensor::from_vec(noisy, (h, w), &dev).unwrap();
    let reference = raw.get(0).unwrap();
    let s_truth = smoothness_loss(&reference, &truth)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let s_noisy = smoothness_loss(&reference, &noisy)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(s_noisy > 2.0 * s_truth, "{s_truth} vs {s_noisy}");
}

#[test]
fn the_photometric_loss_gradient_matches_finite_differences() {
    use candle_core::{Tensor, Var};
    use msder::mvs::train::photometric::photometric_loss;
    let (_d, raw, cams, depth, (w, h)) = photometric_setup(37);
    let dev = candle_core::Device::Cpu;
    // Off the truth, where the loss has a slope.
    let start: Vec<f32> = depth.iter().map(|&x| x * 1.01).collect();
    let var = Var::from_vec(start.clone(), (h, w), &dev).unwrap();
    let (l, _) = photometric_loss(&raw, &cams, var.as_tensor(), 1).unwrap();
    let grads = l.backward().unwrap();
    let g: Vec<f32> = grads
        .get(var.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    // A smooth direction (a ramp across the image): its directional derivative against central differences.
    let dir: Vec<f32> = (0..h * w)
        .map(|i| ((i % w) as f32 / w as f32) + 0.5)
        .collect();
    let analytic: f64 = g.iter().zip(&dir).map(|(a, b)| (*a * *b) as f64).sum();
    let at = |eps: f32| {
        let d: Vec<f32> = start
            .iter()
            .zip(&dir)
            .map(|(x, v)| x + eps * v * x * 1e-2)
            .collect();
        let t = Tensor::from_vec(d, (h, w), &dev).unwrap();
        photometric_loss(&raw, &cams, &t, 1)
            .unwrap()
            .0
            .to_scalar::<f32>()
            .unwrap() as f64
    };
    let eps = 0.05f32;
    // The direction scaled by x * 1e-2 per unit of eps: undo it for the analytic side.
    let analytic_scaled: f64 = g
        .iter()
        .zip(&dir)
        .zip(&start)
        .map(|((a, v), x)| (*a * *v * *x * 1e-2) as f64)
        .sum();
    let numeric = (at(eps) - at(-eps)) / (2.0 * eps as f64);
    println!("analytic {analytic_scaled:.6e} numeric {numeric:.6e} (unscaled {analytic:.3e})");
    assert!(numeric.abs() > 0.0);
    assert!(
        (analytic_scaled - numeric).abs() < 0.1 * numeric.abs(),
        "analytic {analytic_scaled} vs numeric {numeric}"
    );
}

#[test]
fn adaptation_lowers_the_unlabeled_loss_on_a_generated_scene() {
    use msder::mvs::adapt::{adapt_model, AdaptOptions};
    use msder::mvs::train::sample_loss;
    use rand::SeedableRng;
    let (d, root, _) = common::generated_scene(Preset::Dtu, 6, 29);
    std::fs::remove_dir_all(root.join("gt_depth")).unwrap();
    let (base, fp, _) = msder::pipeline::ModelSource::Shipped.load().unwrap();
    let cfg = DepthConfig::default();
    let opts = AdaptOptions {
        steps: 24,
        width: 320,
        height: 256,
        lr: 5e-5,
        pseudo: PseudoLabelConfig {
            max_dim: 320,
            ..Default::default()
        },
        ..Default::default()
    };
    let out = d.path().join("run");
    let (adapted, report) = adapt_model(&root, &base, fp, &cfg, &opts, &out, &|_, _| {}).unwrap();
    assert_eq!(report.losses.len(), 24);
    assert!(!report.reused && report.resumed_at_step == 0);
    // The same windows (the pseudo-labels the adaptation made), before and after.
    let (scene, pairs) = open_unlabeled(&root).unwrap();
    let net = base.network(&candle_core::Device::Cpu).unwrap();
    let cache = msder::mvs::train::pseudo_dir(&msder::mvs::adapt::adapted_path(&out), 0, 0);
    let ps =
        pseudo_label_scene(&scene, &pairs, &net, &cfg, &opts.pseudo, &cache, |_, _| {}).unwrap();
    let after_net = adapted.network(&candle_core::Device::Cpu).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let (mut before, mut after, mut n) = (0.0, 0.0, 0);
    while n < 8 {
        let Ok(s) = ps.sample(&mut rng, 320, 256, 3, &candle_core::Device::Cpu) else {
            continue;
        };
        let loss = |net: &msder::mvs::MsderNet| {
            sample_loss(net, &cfg, &s, opts.loss)
                .unwrap()
                .0
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        before += loss(&net);
        after += loss(&after_net);
        n += 1;
    }
    println!("unlabeled loss over 8 windows: {before:.3} -> {after:.3}");
    assert!(after < 0.95 * before, "{before} -> {after}");
    // Asking again with the same base and options reuses the adapted model.
    let (_, again) = adapt_model(&root, &base, fp, &cfg, &opts, &out, &|_, _| {}).unwrap();
    assert!(again.reused && again.losses.is_empty());
}

#[test]
fn reconstruct_adapt_resumes_after_a_kill_and_records_the_adaptation() {
    let (d, root, _) = common::generated_scene(Preset::Dtu, 5, 43);
    let out = d.path().join("run");
    let cmd = || {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_msder"));
        c.args([
            "reconstruct",
            "--quiet",
            "--adapt",
            "--adapt-steps",
            "10",
            "-o",
        ])
        .arg(&out)
        .arg(&root)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
        c
    };
    // Killed once its first checkpoint (step 5) is written.
    let ckpt = out.join("adapted.ckpt.safetensors");
    let mut child = cmd().spawn().unwrap();
    let start = std::time::Instant::now();
    while !ckpt.is_file() && start.elapsed().as_secs() < 600 {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let killed = child.try_wait().unwrap().is_none();
    child.kill().ok();
    child.wait().unwrap();
    assert!(ckpt.is_file(), "no checkpoint was written");
    let status = cmd().status().unwrap();
    assert!(status.success());
    let report = common::read_json(&out.join("run.json"));
    let a = &report["adaptation"];
    println!("{a}");
    assert_eq!(a["steps"], 10);
    if killed {
        let at = a["resumed_at_step"].as_u64().unwrap();
        assert!((5..10).contains(&at), "resumed at {at}");
        assert_eq!(a["losses"].as_array().unwrap().len() as u64, 10 - at);
    }
    assert!(report["model"]
        .as_str()
        .unwrap()
        .contains("adapted.safetensors"));
    assert!(report["stages"]
        .as_array()
        .unwrap()
        .iter()
        .any(|s| s["stage"] == "adapt"));
    let w = msder::mvs::Weights::load(&out.join("adapted.safetensors")).unwrap();
    assert_eq!(w.metadata["msder.train.steps"], "10");
    assert!(report["points"].as_u64().unwrap() > 1000);
    // A rerun reuses the adapted model and the views it inferred.
    assert!(cmd().status().unwrap().success());
    let report = common::read_json(&out.join("run.json"));
    assert_eq!(report["adaptation"]["reused"], true);
    assert_eq!(report["views_inferred"].as_array().unwrap().len(), 0);
}
