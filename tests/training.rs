//! Training mechanics on tiny shapes: a few dozen steps on one sample drive the loss down, and the whole
//! network's gradients (features, both regularisers, the variance-cost op, our conv) agree with finite differences.

use candle_core::Device;
use msder::mvs::loss::LossWeights;
use msder::mvs::model::{Architecture, DepthConfig, Weights};
use msder::mvs::train::{learning_rate, sample_loss, synthetic_sample, Adam};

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
    let cfg = tiny();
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
        },
        stage1_only,
    );
    let stage2_only = |n: &str| !stage1_only(n);
    let (c2, a2) = check_against_finite_differences(
        LossWeights {
            stage1: 0.0,
            stage2: 1.0,
            refined: 0.0,
        },
        stage2_only,
    );
    let (checked, agree) = (c1 + c2, a1 + a2);
    assert!(checked >= 20, "only {checked} weights checked");
    // A ReLU or smooth-L1 kink can make a single central difference straddle a corner.
    assert!(agree * 10 >= checked * 9, "{agree} of {checked} agree");
}
