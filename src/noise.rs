//! The noise level of a grey image plane: fusion's texture tests and the network's sub-pixel step both weigh
//! what they see against it.

use rayon::prelude::*;

/// The standard deviation of the image noise: the Laplacian difference mask of Immerkær (1996, "Fast noise
/// variance estimation") cancels smooth content and leaves 6 sigma of noise; the median of its absolute response
/// (0.6745 of that deviation for Gaussian noise) rather than Immerkær's mean, so that texture and edges, up to
/// half the image, do not count as noise. Zero for images under 3x3 (and where over half the image is flat).
pub fn noise_sigma(grey: &[f32], w: usize, h: usize) -> f32 {
    if w < 3 || h < 3 {
        return 0.0;
    }
    let mut responses: Vec<f32> = (1..h - 1)
        .into_par_iter()
        .flat_map_iter(|y| {
            let row = |dy: isize| &grey[(y as isize + dy) as usize * w..][..w];
            let (a, b, c) = (row(-1), row(0), row(1));
            (1..w - 1).map(move |x| {
                (a[x - 1] - 2.0 * a[x] + a[x + 1] - 2.0 * (b[x - 1] - 2.0 * b[x] + b[x + 1])
                    + c[x - 1]
                    - 2.0 * c[x]
                    + c[x + 1])
                    .abs()
            })
        })
        .collect();
    let mid = responses.len() / 2;
    let (_, median, _) = responses.select_nth_unstable_by(mid, f32::total_cmp);
    *median / (0.6745 * 6.0)
}
