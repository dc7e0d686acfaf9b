//! Training mechanics on tiny shapes: a few dozen steps on one sample drive the loss down, and the whole
//! network's gradients (features, both regularisers, the variance-cost op, our conv) agree with finite differences.

use candle_core::Device;
use msder::mvs::train::LossWeights;
use msder::mvs::train::{learning_rate, sample_loss, synthetic_sample, Adam};
use msder::mvs::{Architecture, DepthConfig, Weights};

fn tiny() -> DepthConfig {
    DepthConfig {
        architecture: Architecture {
            semantic_channels: 8,
            detail_channels: 4,
            stage1_channels: 4,
            reg_width: 4,
            stage1_planes: 16,
            stage2_planes: 4,
        },
        ..Default::default()
    }
}

#[test]
fn a_few_dozen_steps_overfit_one_sample() {
    let dev = Device::Cpu;
    // The learned parts alone: the census costs (fixed, and at their default weights decisive in stage 2) would
    // cap how far learning can move this loss (6.2 -> 4.0 with them on).
    let cfg = DepthConfig {
        census_weight: 0.0,
        census_weight_stage2: 0.0,
        edge_tolerance: 0.0,
        ..tiny()
    };
    let sample = synthetic_sample(7, 64, 48, 3, &dev).unwrap();
    let (vm, net) = Weights::random(&cfg.architecture, 3)
        .unwrap()
        .trainable(&dev)
        .unwrap();
    let mut adam = Adam::new(&vm).unwrap();
    let mut losses = Vec::new();
    for _ in 0..40 {
        let (loss, _) = sample_loss(&net, &cfg, &sample, Default::default()).unwrap();
        losses.push(loss.to_scalar::<f32>().unwrap());
        adam.apply(&loss.backward().unwrap(), 3e-3).unwrap();
    }
    let (first, last) = (
        losses[0],
        losses[losses.len() - 5..].iter().sum::<f32>() / 5.0,
    );
    println!("loss {first:.3} -> {last:.3}");
    assert!(last < 0.6 * first, "loss {first} -> {last}: {losses:?}");
}

#[test]
fn schedule_halves_at_10_12_14_of_16() {
    assert_eq!(learning_rate(1e-3, 0, 1600), 1e-3);
    assert_eq!(learning_rate(1e-3, 999, 1600), 1e-3);
    assert_eq!(learning_rate(1e-3, 1000, 1600), 5e-4);
    assert_eq!(learning_rate(1e-3, 1200, 1600), 2.5e-4);
    assert_eq!(learning_rate(1e-3, 1599, 1600), 1.25e-4);
}

/// Checks the weights `select` picks against central differences of the loss with `weights`.
fn check_against_finite_differences(
    weights: LossWeights,
    select: impl Fn(&str) -> bool,
) -> (usize, usize) {
    let dev = Device::Cpu;
    // Without the refinement step: its accept mask is piecewise constant, so finite differences straddle jumps.
    let cfg = DepthConfig {
        gn_steps: 0,
        ..tiny()
    };
    let sample = synthetic_sample(8, 32, 32, 3, &dev).unwrap();
    let (vm, net) = Weights::random(&cfg.architecture, 4)
        .unwrap()
        .trainable(&dev)
        .unwrap();
    let (loss, _) = sample_loss(&net, &cfg, &sample, weights).unwrap();
    let grads = loss.backward().unwrap();
    let vars = {
        let data = vm.data().lock().unwrap();
        let mut v: Vec<(String, candle_core::Var)> =
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let (mut checked, mut agree) = (0, 0);
    for (name, var) in vars
        .iter()
        .filter(|(n, _)| n.ends_with(".weight") && select(n))
    {
        let Some(g) = grads.get(var.as_tensor()) else {
            panic!("{name} gets no gradient")
        };
        let g = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let orig = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // The entry with the largest gradient: a clear signal above f32 noise.
        let (i, &gi) = g
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .unwrap();
        let h = 1e-2f32;
        let at = |delta: f32| -> f64 {
            let mut w = orig.clone();
            w[i] += delta;
            var.set(&candle_core::Tensor::from_vec(w, var.as_tensor().dims(), &dev).unwrap())
                .unwrap();
            let l = sample_loss(&net, &cfg, &sample, weights)
                .unwrap()
                .0
                .to_scalar::<f32>()
                .unwrap() as f64;
            var.set(
                &candle_core::Tensor::from_vec(orig.clone(), var.as_tensor().dims(), &dev).unwrap(),
            )
            .unwrap();
            l
        };
        let fd = (at(h) - at(-h)) / (2.0 * h as f64);
        let ok = (fd - gi as f64).abs() <= 0.1 * gi.abs() as f64 + 1e-3;
        println!(
            "{name}[{i}]: autograd {gi:.5}, finite difference {fd:.5} {}",
            if ok { "" } else { "<- differs" }
        );
        checked += 1;
        agree += ok as usize;
    }
    (checked, agree)
}

#[test]
fn network_gradients_match_finite_differences() {
    // Stage 2 plans its planes around the *detached* stage-1 depth, so a finite difference of a stage-1 weight
    // also moves stage 2 where autograd (by design) does not: check each stage's weights on that stage's loss.
    let stage1_only =
        |n: &str| n.contains("semantic") || n.contains("level1_out") || n.starts_with("reg1");
    let (c1, a1) = check_against_finite_differences(
        LossWeights {
            stage1: 1.0,
            stage2: 0.0,
            refined: 0.0,

            ..Default::default()
        },
        stage1_only,
    );
    let stage2_only = |n: &str| !stage1_only(n);
    let (c2, a2) = check_against_finite_differences(
        LossWeights {
            stage1: 0.0,
            stage2: 1.0,
            refined: 0.0,

            ..Default::default()
        },
        stage2_only,
    );
    let (checked, agree) = (c1 + c2, a1 + a2);
    assert!(checked >= 20, "only {checked} weights checked");
    // A ReLU or smooth-L1 kink can make a single central difference straddle a corner.
    assert!(agree * 10 >= checked * 9, "{agree} of {checked} agree");
}

/// Writes a generated scene in the MVSNet DTU training layout (cams for a quarter of the image size, 7 lights).
fn dtu_training_layout(src: &std::path::Path, dst: &std::path::Path) {
    let scene = msder::scene::Scene::load(src).unwrap();
    let pairs = msder::select::select_views(&scene, &msder::select::SelectConfig::default())
        .unwrap()
        .pairs;
    std::fs::create_dir_all(dst.join("Cameras/train")).unwrap();
    msder::scene::mvsnet::write_pairs(&dst.join("Cameras/pair.txt"), &pairs).unwrap();
    let scan = "scan1_train";
    std::fs::create_dir_all(dst.join("Rectified").join(scan)).unwrap();
    std::fs::create_dir_all(dst.join("Depths").join(scan)).unwrap();
    for (v, view) in scene.views.iter().enumerate() {
        let quarter = view
            .camera
            .scaled(view.camera.width / 4, view.camera.height / 4);
        let mut k = view.camera.k;
        for c in 0..3 {
            k[(0, c)] /= 4.0;
            k[(1, c)] /= 4.0;
        }
        let cam = msder::camera::Camera { k, ..quarter };
        msder::scene::mvsnet::write_cam(
            &dst.join(format!("Cameras/train/{v:08}_cam.txt")),
            &cam,
            view.depth_range.as_ref(),
        )
        .unwrap();
        for light in 0..7 {
            std::fs::copy(
                &view.image_path,
                dst.join(format!(
                    "Rectified/{scan}/rect_{:03}_{light}_r5000.png",
                    v + 1
                )),
            )
            .unwrap();
        }
        std::fs::copy(
            src.join(format!("gt_depth/{v:08}.pfm")),
            dst.join(format!("Depths/{scan}/depth_map_{v:04}.pfm")),
        )
        .unwrap();
    }
}

#[test]
fn folder_data_in_both_layouts_trains() {
    use msder::mvs::train::{train, TrainOptions};
    let d = tempfile::tempdir().unwrap();
    let src = d.path().join("scenes/a");
    let o = msder::synth::SynthOptions {
        views: 5,
        width: 128,
        height: 96,
        seed: 5,
        gt_spacing: 20.0,
        ..Default::default()
    };
    msder::synth::write_scene(&o, &src).unwrap();
    let dtu = d.path().join("dtu");
    dtu_training_layout(&src, &dtu);
    let cfg = tiny();
    for data in [d.path().join("scenes"), dtu] {
        let out = d.path().join(format!(
            "m{}.safetensors",
            data.file_name().unwrap().to_string_lossy()
        ));
        let opts = TrainOptions {
            data: data.display().to_string(),
            out: out.clone(),
            resume: None,
            init: None,
            epochs: 1,
            steps_per_epoch: 3,
            width: 64,
            height: 48,
            views: 3,
            seed: 1,
            lr: 1e-3,
            checkpoint_every: 3,
            validation_samples: 1,
            texture_dirs: vec![],
            photo_share: 0.5,
            sensor_noise: 0.0,
            unlabeled: vec![],
            unlabeled_share: 0.5,
            pseudo: Default::default(),
            pseudo_rounds: 1,
            loss: Default::default(),
            command: "test".into(),
            init_weights: None,
            extra_metadata: Vec::new(),
        };
        let (err, _) = train(&opts, &cfg, |_, _, _, _| {}).unwrap();
        assert!(err.is_finite(), "{}", data.display());
        let w = Weights::load(&out).unwrap();
        assert_eq!(
            w.metadata.get("msder.train.steps").map(String::as_str),
            Some("3")
        );
        assert!(w.metadata["msder.train.data"].contains(&data.display().to_string()));
        let depth: msder::mvs::DepthConfig =
            serde_json::from_str(&w.metadata["msder.train.depth_config"]).unwrap();
        assert_eq!(depth, cfg);
    }
}

#[test]
fn resume_continues_from_the_checkpoint() {
    use msder::mvs::train::{train, TrainOptions};
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("m.safetensors");
    let mut opts = TrainOptions {
        data: "synthetic".into(),
        out: out.clone(),
        resume: None,
        init: None,
        epochs: 1,
        steps_per_epoch: 2,
        width: 64,
        height: 48,
        views: 3,
        seed: 2,
        lr: 1e-3,
        checkpoint_every: 2,
        validation_samples: 1,
        texture_dirs: vec![],
        photo_share: 0.5,
        sensor_noise: 0.0,
        unlabeled: vec![],
        unlabeled_share: 0.5,
        pseudo: Default::default(),
        pseudo_rounds: 1,
        loss: Default::default(),
        command: "test".into(),
        init_weights: None,
        extra_metadata: Vec::new(),
    };
    train(&opts, &tiny(), |_, _, _, _| {}).unwrap();
    opts.epochs = 2;
    opts.resume = Some(out.with_extension("ckpt.safetensors"));
    let mut steps = Vec::new();
    train(&opts, &tiny(), |s, _, _, _| steps.push(s)).unwrap();
    assert_eq!(steps, vec![3, 4], "resumed at the checkpoint's step");
    assert_eq!(
        Weights::load(&out).unwrap().metadata["msder.train.steps"],
        "4"
    );
}
