//! `msder bench`: timings measured in one process, medians of several runs (the machines are noisy), and the
//! process's peak resident memory. Speed is measured here, never asserted in tests.

use crate::error::{Error, Result};
use crate::mvs::net::conv::{set_gemm_conv, set_stock_conv, Conv2d};
use candle_core::{Device, Module, Tensor, Var};
use std::time::Instant;

pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Median seconds of `runs` calls of `f` (after one warm-up call).
pub fn time_it(runs: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut t = Vec::new();
    for _ in 0..runs {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64());
    }
    Ok(median(t))
}

/// Median seconds of each of `fs`, run in turn `runs` times: the machine's slow and fast phases fall on all of
/// them alike. Each timed call follows an untimed one of the same function, so each is measured warm.
pub fn time_interleaved(
    runs: usize,
    fs: &mut [&mut dyn FnMut() -> Result<()>],
) -> Result<Vec<f64>> {
    let mut times = vec![Vec::with_capacity(runs); fs.len()];
    for _ in 0..runs {
        for (f, t) in fs.iter_mut().zip(&mut times) {
            f()?;
            let s = Instant::now();
            f()?;
            t.push(s.elapsed().as_secs_f64());
        }
    }
    Ok(times.into_iter().map(median).collect())
}

fn ce(e: candle_core::Error) -> Error {
    Error::Other(e.to_string())
}

/// One conv shape: (batch, in, out, h, w, k, stride).
pub type ConvShape = (usize, usize, usize, usize, usize, usize, usize);

/// Forward and forward+backward of candle's conv2d and ours (the direct kernel where it applies, and im2col + gemm),
/// and a plain matmul of the same FLOPs.
pub fn bench_conv(shape: ConvShape, runs: usize) -> Result<serde_json::Value> {
    let (b, c, o, h, w, k, stride) = shape;
    let dev = Device::Cpu;
    let x =
        Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, c, h, w), &dev).map_err(ce)?).map_err(ce)?;
    let wt = Var::from_tensor(
        &(Tensor::randn(0f32, 1.0, (o, c, k, k), &dev).map_err(ce)? * 0.1).map_err(ce)?,
    )
    .map_err(ce)?;
    let conv = Conv2d::new(wt.as_tensor().clone(), None, stride, k / 2);
    let (ho, wo) = (
        (h + 2 * (k / 2) - k) / stride + 1,
        (w + 2 * (k / 2) - k) / stride + 1,
    );
    let flops = 2.0 * (b * ho * wo) as f64 * (c * k * k) as f64 * o as f64;
    let mut row = serde_json::json!({"shape": format!("{b}x{c}x{h}x{w} -> {o}, {k}x{k}, stride {stride}"), "gflop": flops / 1e9});
    let a = Tensor::randn(0f32, 1.0, (b * ho * wo, c * k * k), &dev).map_err(ce)?;
    let m = Tensor::randn(0f32, 1.0, (c * k * k, o), &dev).map_err(ce)?;
    let forward = |stock: bool| {
        set_stock_conv(stock);
        conv.forward(x.as_tensor()).map(|_| ()).map_err(ce)
    };
    let forward_backward = |stock: bool| {
        set_stock_conv(stock);
        let y = conv.forward(x.as_tensor()).map_err(ce)?;
        y.sum_all().map_err(ce)?.backward().map_err(ce)?;
        Ok(())
    };
    let times = time_interleaved(
        runs,
        &mut [
            &mut || forward(true),
            &mut || forward(false),
            &mut || forward_backward(true),
            &mut || forward_backward(false),
            &mut || a.matmul(&m).map(|_| ()).map_err(ce),
            &mut || {
                set_gemm_conv(true);
                let r = forward(false);
                set_gemm_conv(false);
                r
            },
        ],
    )?;
    set_stock_conv(false);
    // Ours through im2col + gemm, where the direct kernel would run (the same bits).
    row["ours_gemm_forward_ms"] = (times[5] * 1e3).into();
    row["ours_gemm_forward_gflops"] = (flops / times[5] / 1e9).into();
    for (label, fwd, fb) in [("stock", times[0], times[2]), ("ours", times[1], times[3])] {
        row[format!("{label}_forward_ms")] = (fwd * 1e3).into();
        row[format!("{label}_forward_gflops")] = (flops / fwd / 1e9).into();
        row[format!("{label}_fwd_bwd_ms")] = (fb * 1e3).into();
    }
    let g = times[4];
    // The same two back to back (`runs` calls each): the gemm's best case, with its buffers hot in cache.
    row["ours_forward_back_to_back_ms"] = (time_it(runs, || forward(false))? * 1e3).into();
    row["gemm_back_to_back_ms"] =
        (time_it(runs, || a.matmul(&m).map(|_| ()).map_err(ce))? * 1e3).into();
    row["gemm_ms"] = (g * 1e3).into();
    row["gemm_gflops"] = (flops / g / 1e9).into();
    Ok(row)
}

/// Seconds per view of `infer_view` on `scene` (reference `view`, `views` views in all) and the peak RSS after.
/// With `references` > 1 each run infers that many reference views from `view` on, as `msder infer` does (one
/// `ViewCache` of `[depth] view_cache_mb` per run), and the times and parts are per reference view.
#[allow(clippy::too_many_arguments)]
pub fn bench_infer(
    scene: &crate::scene::Scene,
    weights: &crate::mvs::Weights,
    view: usize,
    views: usize,
    runs: usize,
    max_dim: u32,
    depth: &crate::mvs::DepthConfig,
    references: usize,
) -> Result<serde_json::Value> {
    let cfg = crate::mvs::DepthConfig {
        num_views: views,
        max_dim,
        ..depth.clone()
    };
    let net = weights.network(&Device::Cpu)?;
    let pairs = crate::select::select_views(scene, &crate::select::SelectConfig::default())?.pairs;
    let references = references.max(1);
    if view + references > scene.len() {
        return Err(Error::Other(format!(
            "bench infer: views {view}..{} of a scene of {}",
            view + references,
            scene.len()
        )));
    }
    let sources_of = |v: usize| -> Vec<usize> { pairs[v].sources.iter().map(|s| s.0).collect() };
    let schedule: Vec<Vec<usize>> = (view..view + references)
        .map(|v| crate::mvs::infer::batch_views(v, &sources_of(v), cfg.num_views))
        .collect();
    let (mut hits, mut misses) = (0, 0);
    // Each timed run infers the views and writes their maps (as `infer` does), its parts profiled on their own.
    let out = std::env::temp_dir().join(format!("msder-bench-infer-{}", std::process::id()));
    let mut parts_per_run: Vec<crate::profile::PartTimes> = Vec::new();
    let s = time_it(runs, || {
        crate::profile::reset();
        let budget = if references > 1 { cfg.view_cache_mb } else { 0 };
        let mut cache = crate::mvs::infer::ViewCache::new(budget, schedule.clone());
        for v in view..view + references {
            let r = crate::mvs::infer::infer_view_cached(
                scene,
                &net,
                &cfg,
                v,
                &sources_of(v),
                &Device::Cpu,
                &mut cache,
            )?;
            crate::mvs::infer::write_view(&out, scene, &r)?;
        }
        (hits, misses) = (cache.hits, cache.misses);
        let mut parts = crate::profile::PartTimes::now();
        parts.0.iter_mut().for_each(|p| p.1 /= references as f64);
        parts_per_run.push(parts);
        Ok(())
    });
    let _ = std::fs::remove_dir_all(&out);
    let s = s? / references as f64;
    // The first call is the untimed warm-up.
    let timed_runs = &parts_per_run[1..];
    let parts: Vec<(String, f64)> = crate::profile::Part::ALL
        .iter()
        .enumerate()
        .map(|(i, p)| {
            (
                p.name().to_string(),
                median(timed_runs.iter().map(|t| t.0[i].1).collect()),
            )
        })
        .collect();
    // The fastest run per part as well: on a shared machine the minimum is the steadier figure for comparing
    // two kernels (noise only ever adds time), the median the one to quote.
    let parts_min: Vec<(String, f64)> = crate::profile::Part::ALL
        .iter()
        .enumerate()
        .map(|(i, p)| {
            (
                p.name().to_string(),
                timed_runs
                    .iter()
                    .map(|t| t.0[i].1)
                    .fold(f64::INFINITY, f64::min),
            )
        })
        .collect();
    // The convolutions' arithmetic per part (the same in every run) and the rate each reaches, against the rate
    // of one large gemm on all threads: the physical limit of a convolution done as im2col + gemm here.
    // (Counted over the last run's reference views, as the times are per reference view.)
    let gflop: Vec<(String, f64)> = crate::profile::conv_gflop()
        .into_iter()
        .map(|(name, g)| (name, g / references as f64))
        .collect();
    let gemm = gemm_gflops()?;
    let conv_rates: serde_json::Map<String, serde_json::Value> = gflop
        .iter()
        .map(|(name, g)| {
            let t = parts
                .iter()
                .find(|(n, _)| n == name)
                .map_or(f64::NAN, |p| p.1);
            (
                name.clone(),
                serde_json::json!({"gflop": g, "gflops": g / t, "share_of_gemm": g / t / gemm}),
            )
        })
        .collect();
    let cam = &scene.views[view].camera;
    Ok(serde_json::json!({
        "conv_arithmetic": conv_rates,
        "gemm_gflops": gemm,
        "parts_min_s": crate::profile::PartTimes(parts_min).to_json(),
        "size": format!("{}x{}", cam.width, cam.height),
        "views": views,
        "runs": runs,
        "median_s_per_view": s,
        "references": references,
        "view_cache_mb": if references > 1 { cfg.view_cache_mb } else { 0 },
        "cached_views_reused": hits,
        "views_computed": misses,
        "parts_median_s": crate::profile::PartTimes(parts).to_json(),
        "peak_rss_mb": crate::pipeline::peak_rss_mb(),
        "threads": rayon::current_num_threads(),
    }))
}

/// GFLOP/s of a 1024^3 f32 matmul on all threads (candle's, i.e. the gemm crate), the best of 5.
fn gemm_gflops() -> Result<f64> {
    let ce = |e: candle_core::Error| crate::error::Error::Other(e.to_string());
    let n = 1024;
    let a = Tensor::ones((n, n), candle_core::DType::F32, &Device::Cpu).map_err(ce)?;
    let b = (Tensor::ones((n, n), candle_core::DType::F32, &Device::Cpu).map_err(ce)? * 0.5)
        .map_err(ce)?;
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = std::time::Instant::now();
        let c = a.matmul(&b).map_err(ce)?;
        drop(c);
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (n * n * n) as f64 / best / 1e9)
}

/// `bench_infer`'s row as a table: each part's median seconds and share of their sum.
pub fn infer_parts_table(row: &serde_json::Value) -> String {
    let Some(parts) = row["parts_median_s"].as_object() else {
        return String::new();
    };
    let total: f64 = parts.values().filter_map(|v| v.as_f64()).sum();
    let mut out = format!("{:<24} {:>9} {:>6}\n", "part", "median s", "share");
    for name in crate::profile::Part::ALL.map(|p| p.name()) {
        let v = parts.get(name).and_then(|v| v.as_f64()).unwrap_or(f64::NAN);
        out += &format!(
            "{name:<24} {v:>9.3} {:>5.1}%\n",
            100.0 * v / total.max(1e-12)
        );
    }
    out += &format!("{:<24} {total:>9.3}\n", "sum of parts");
    if let (Some(conv), Some(gemm)) = (
        row["conv_arithmetic"].as_object(),
        row["gemm_gflops"].as_f64(),
    ) {
        out += &format!(
            "\nconvolutions            {:>9} {:>8} {:>8}   (1024^3 gemm: {gemm:.1} GFLOP/s)\n",
            "GFLOP", "GFLOP/s", "of gemm"
        );
        for (name, v) in conv {
            let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
            out += &format!(
                "{name:<24} {:>9.2} {:>8.1} {:>7.0}%\n",
                f("gflop"),
                f("gflops"),
                100.0 * f("share_of_gemm")
            );
        }
    }
    out
}

/// One reference view's filtering and fusion (`fusion::filter::check_view_into`) on one thread, its maps loaded
/// once beforehand: the kernel of `msder fuse` without the disk, the thread pool and the PLY writer.
pub fn bench_fuse_view(
    scene: &crate::scene::Scene,
    pairs: &[crate::scene::ViewPairs],
    run: &std::path::Path,
    cfg: &crate::fusion::FusionConfig,
    view: usize,
    runs: usize,
) -> Result<serde_json::Value> {
    use crate::fusion::{filter, fusion_sources, load_confidence, MapCache};
    if view >= scene.len() {
        return Err(Error::Other(format!(
            "view {view} is not in the scene ({} views)",
            scene.len()
        )));
    }
    let cache = MapCache::new(scene, run, cfg.num_sources + 2);
    let reference = cache.get(view)?;
    let src = fusion_sources(scene, pairs, view, cfg)
        .iter()
        .map(|&s| cache.get(s))
        .collect::<Result<Vec<_>>>()?;
    let conf = load_confidence(run, view, &reference, cfg)?;
    let mut cloud = filter::empty_fused_cloud();
    let mut stats = None;
    let seconds = time_it(runs, || {
        stats = Some(filter::check_view_into(
            view,
            &reference,
            conf.as_ref(),
            &src,
            cfg,
            &mut cloud,
            None,
        ));
        Ok(())
    })?;
    let stats = stats.expect("timed at least once");
    let trips = stats.photometric * src.len();
    Ok(serde_json::json!({
        "bench": "fuse_view",
        "view": view,
        "sources": src.len(),
        "pixels": reference.depth.width * reference.depth.height,
        "photometric": stats.photometric,
        "kept": stats.kept,
        "median_s": seconds,
        "ns_per_round_trip": seconds * 1e9 / trips.max(1) as f64,
    }))
}
