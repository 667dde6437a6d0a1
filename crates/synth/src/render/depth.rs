//! Depth output: sensor-like noise and holes on the render's exact depth ([`noisy_depth`]) and the
//! PNG values of a depth map ([`depth_to_u16`]).

use rand::Rng;

use super::frame::{Render, standard_normal};

/// Sensor-like depth: the render's depth with axial noise and holes, metres (0 = hole).
///
/// - Axial noise: Gaussian with sigma(z) = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2, the Kinect model of
///   Nguyen, Izadi and Lovell (3DIMPVT 2012), about 1.9 mm at 1 m;
/// - holes at grazing angles: surfaces seen at more than 80 degrees from their normal;
/// - holes at depth discontinuities: a pixel whose 4-neighbour is over 2 cm farther or nearer is
///   dropped with probability 1/2 (the edge "shadow" of structured-light and stereo sensors);
/// - random dropouts: 0.2 % of the pixels.
///
/// Every pixel draws the same number of random values, so the output depends only on the render
/// and the generator's state.
pub fn noisy_depth(render: &Render, rng: &mut impl Rng) -> Vec<f32> {
    let (width, height) = (render.width as usize, render.height as usize);
    let depth = &render.depth_m;
    let mut out = vec![0.0f32; depth.len()];
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let noise = standard_normal(rng);
            let edge_draw: f32 = rng.random();
            let dropout_draw: f32 = rng.random();
            let z = depth[i];
            if z <= 0.0 {
                continue;
            }
            let mut step = false;
            for (dx, dy) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if nx >= 0 && ny >= 0 && (nx as usize) < width && (ny as usize) < height {
                    let neighbour = depth[ny as usize * width + nx as usize];
                    step |= (neighbour - z).abs() > 0.02;
                }
            }
            let grazing = render.cos_incidence[i] < 0.17;
            if grazing || (step && edge_draw < 0.5) || dropout_draw < 0.002 {
                continue;
            }
            let sigma = 0.0012 + 0.0019 * (z - 0.4) * (z - 0.4);
            out[i] = z + sigma * noise;
        }
    }
    out
}

/// Depth in metres -> PNG values: `round(z * 1000 / depth_scale)` (millimetres / depth_scale);
/// 0 stays 0 and depths beyond the u16 range become 0 (invalid).
pub fn depth_to_u16(depth_m: &[f32], depth_scale: f32) -> Vec<u16> {
    depth_m
        .iter()
        .map(|&z| {
            let v = (z * 1000.0 / depth_scale).round();
            if z > 0.0 && v <= f32::from(u16::MAX) {
                v as u16
            } else {
                0
            }
        })
        .collect()
}

#[cfg(test)]
mod tests;
