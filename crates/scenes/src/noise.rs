//! Seeded procedural noise: hashed gradient noise (1D and 2D, optionally periodic in the second
//! coordinate so textures wrap seamlessly around the tube), band-limited fBm and Worley cell noise.
//!
//! Everything is a pure function of (coordinates, seed): no global state, so rendering is
//! deterministic and parallel-safe.

/// A 32-bit integer hash of three integers and a seed: a linear combination with odd
/// constants, then one round of the lowbias32 finaliser (Chris Wellons).
#[inline]
pub fn hash3(x: i32, y: i32, z: u32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ z.wrapping_mul(0xcb1a_b31f)
        ^ seed.wrapping_mul(0x9e37_79b9);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7feb_352d);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846c_a68b);
    h ^= h >> 16;
    h
}

/// floor() without a libm call (baseline x86-64 has no rounding instruction).
#[inline]
pub fn fast_floor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}

/// Uniform in [0, 1) from a hash.
#[inline]
pub fn unit(h: u32) -> f64 {
    (h >> 8) as f64 * (1.0 / 16_777_216.0)
}

#[inline]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

#[inline]
fn dfade(t: f64) -> f64 {
    30.0 * t * t * (t * (t - 2.0) + 1.0)
}

/// 1D gradient noise in about [-0.5, 0.5], zero at integers.
pub fn noise1(x: f64, seed: u32) -> f64 {
    let i = fast_floor(x);
    let f = x - i;
    let i = i as i32;
    let g0 = unit(hash3(i, 0, 7, seed)) * 2.0 - 1.0;
    let g1 = unit(hash3(i + 1, 0, 7, seed)) * 2.0 - 1.0;
    let a = g0 * f;
    let b = g1 * (f - 1.0);
    a + (b - a) * fade(f)
}

/// 1D fBm: `octaves` octaves of [`noise1`], about [-1, 1].
pub fn fbm1(x: f64, octaves: u32, seed: u32) -> f64 {
    let mut sum = 0.0;
    let mut amp = 1.0;
    let mut freq = 1.0;
    for k in 0..octaves {
        sum += amp * noise1(x * freq, seed.wrapping_add(k * 1013));
        amp *= 0.5;
        freq *= 2.0;
    }
    sum * 1.2
}

const GRADS: [(f64, f64); 16] = {
    // Unit gradients at 16 evenly spaced angles (cos, sin of k * 22.5 degrees).
    [
        (1.0, 0.0),
        (0.923_879_532_511_286_7, 0.382_683_432_365_089_8),
        (
            std::f64::consts::FRAC_1_SQRT_2,
            std::f64::consts::FRAC_1_SQRT_2,
        ),
        (0.382_683_432_365_089_8, 0.923_879_532_511_286_7),
        (0.0, 1.0),
        (-0.382_683_432_365_089_8, 0.923_879_532_511_286_7),
        (
            -std::f64::consts::FRAC_1_SQRT_2,
            std::f64::consts::FRAC_1_SQRT_2,
        ),
        (-0.923_879_532_511_286_7, 0.382_683_432_365_089_8),
        (-1.0, 0.0),
        (-0.923_879_532_511_286_7, -0.382_683_432_365_089_8),
        (
            -std::f64::consts::FRAC_1_SQRT_2,
            -std::f64::consts::FRAC_1_SQRT_2,
        ),
        (-0.382_683_432_365_089_8, -0.923_879_532_511_286_7),
        (0.0, -1.0),
        (0.382_683_432_365_089_8, -0.923_879_532_511_286_7),
        (
            std::f64::consts::FRAC_1_SQRT_2,
            -std::f64::consts::FRAC_1_SQRT_2,
        ),
        (0.923_879_532_511_286_7, -0.382_683_432_365_089_8),
    ]
};

#[inline]
fn wrap(i: i32, period: i32) -> i32 {
    if period > 0 {
        i.rem_euclid(period)
    } else {
        i
    }
}

/// 2D gradient noise with analytic derivatives: returns (value, d/dx, d/dy), value in about
/// [-0.7, 0.7]. With `period_y > 0` the lattice wraps in y with that many cells (seamless).
pub fn noise2(x: f64, y: f64, period_y: i32, seed: u32) -> (f64, f64, f64) {
    let xi = fast_floor(x);
    let yi = fast_floor(y);
    let fx = x - xi;
    let fy = y - yi;
    let xi = xi as i32;
    let yi = yi as i32;
    let y0 = wrap(yi, period_y);
    let y1 = wrap(yi + 1, period_y);
    let g = |ix: i32, iy: i32| GRADS[(hash3(ix, iy, 11, seed) >> 28) as usize];
    let g00 = g(xi, y0);
    let g10 = g(xi + 1, y0);
    let g01 = g(xi, y1);
    let g11 = g(xi + 1, y1);
    let n00 = g00.0 * fx + g00.1 * fy;
    let n10 = g10.0 * (fx - 1.0) + g10.1 * fy;
    let n01 = g01.0 * fx + g01.1 * (fy - 1.0);
    let n11 = g11.0 * (fx - 1.0) + g11.1 * (fy - 1.0);
    let u = fade(fx);
    let v = fade(fy);
    let du = dfade(fx);
    let dv = dfade(fy);
    let nx0 = n00 + u * (n10 - n00);
    let nx1 = n01 + u * (n11 - n01);
    let value = nx0 + v * (nx1 - nx0);
    // Derivatives of the bilinear blend of the four corner planes.
    let dnx0_dx = g00.0 + u * (g10.0 - g00.0) + du * (n10 - n00);
    let dnx1_dx = g01.0 + u * (g11.0 - g01.0) + du * (n11 - n01);
    let dnx0_dy = g00.1 + u * (g10.1 - g00.1);
    let dnx1_dy = g01.1 + u * (g11.1 - g01.1);
    let dx = dnx0_dx + v * (dnx1_dx - dnx0_dx);
    let dy = dnx0_dy + v * (dnx1_dy - dnx0_dy) + dv * (nx1 - nx0);
    (value, dx, dy)
}

/// Weight of an octave of wavelength `lambda` when one pixel covers `footprint` on the surface:
/// 1 when the wavelength spans at least 4 footprints, 0 below 2 (it would alias), smooth between.
#[inline]
pub fn band_weight(lambda: f64, footprint: f64) -> f64 {
    let x = lambda / (2.0 * footprint.max(1e-12));
    if x >= 2.0 {
        1.0
    } else if x <= 1.0 {
        0.0
    } else {
        let t = x - 1.0;
        t * t * (3.0 - 2.0 * t)
    }
}

/// A coordinate system on the unrolled tube: `u` along the centerline (mm) and `v` around it
/// (mm at the reference radius), with circumference `circ` so that lattices wrap exactly.
#[derive(Debug, Clone, Copy)]
pub struct TubeCoords {
    /// Along the centerline (mm).
    pub u: f64,
    /// Around it (mm at the reference radius).
    pub v: f64,
    /// Circumference (mm) at which `v` wraps.
    pub circ: f64,
}

/// The number of lattice cells around the tube for a target cell size (at least 1), so that
/// the noise is periodic with the circumference.
#[inline]
pub fn cells_around(circ: f64, cell: f64) -> i32 {
    ((circ / cell).round() as i32).max(1)
}

/// Band-limited fBm of 2D gradient noise on the tube: `octaves` octaves starting at wavelength
/// `lambda0` mm, halving each octave; octaves finer than the pixel footprint fade out.
/// Returns (value, d/du, d/dv) with value in about [-1, 1].
pub fn fbm2(
    c: TubeCoords,
    lambda0: f64,
    octaves: u32,
    footprint: f64,
    seed: u32,
) -> (f64, f64, f64) {
    let mut sum = 0.0;
    let mut du = 0.0;
    let mut dv = 0.0;
    let mut amp = 1.0;
    let mut lambda = lambda0;
    let mut norm = 0.0;
    for k in 0..octaves {
        let n = cells_around(c.circ, lambda);
        let cell = c.circ / n as f64;
        let w = band_weight(cell, footprint);
        norm += amp;
        if w > 0.0 {
            let (val, dx, dy) = noise2(c.u / cell, c.v / cell, n, seed.wrapping_add(k * 7919));
            sum += w * amp * val;
            du += w * amp * dx / cell;
            dv += w * amp * dy / cell;
        }
        amp *= 0.5;
        lambda *= 0.5;
    }
    let s = 1.4 / norm;
    (sum * s, du * s, dv * s)
}

/// Worley cell noise on the tube (one feature point per cell, cells wrap around): returns the
/// distances to the nearest and second-nearest feature points (F1, F2) in mm and the
/// approximate distance to the nearest cell border, (F2² − F1²) / (2 |p2 − p1|), in mm.
pub fn worley(c: TubeCoords, cell_target: f64, seed: u32) -> (f64, f64, f64) {
    let n = cells_around(c.circ, cell_target);
    let cell = c.circ / n as f64;
    let x = c.u / cell;
    let y = c.v / cell;
    let xi = fast_floor(x) as i32;
    let yi = fast_floor(y) as i32;
    let mut best = [(f64::INFINITY, 0.0, 0.0); 2];
    for dy in -1..=1 {
        for dx in -1..=1 {
            let cx = xi + dx;
            let cy = yi + dy;
            let h = hash3(cx, cy.rem_euclid(n), 23, seed);
            let px = cx as f64 + 0.1 + 0.8 * unit(h);
            let py = cy as f64 + 0.1 + 0.8 * unit(hash3(h as i32, 5, 29, seed));
            let d2 = (px - x) * (px - x) + (py - y) * (py - y);
            if d2 < best[0].0 {
                best[1] = best[0];
                best[0] = (d2, px, py);
            } else if d2 < best[1].0 {
                best[1] = (d2, px, py);
            }
        }
    }
    let f1 = best[0].0.sqrt() * cell;
    let f2 = best[1].0.sqrt() * cell;
    let sep = ((best[1].1 - best[0].1).powi(2) + (best[1].2 - best[0].2).powi(2)).sqrt() * cell;
    let border = (f2 * f2 - f1 * f1) / (2.0 * sep.max(1e-12));
    (f1, f2, border)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise2_derivatives_match_finite_differences() {
        let h = 1e-6;
        for k in 0..50 {
            let x = 0.37 * k as f64 - 3.1;
            let y = 0.53 * k as f64 + 0.2;
            let (_, dx, dy) = noise2(x, y, 0, 4);
            let fdx = (noise2(x + h, y, 0, 4).0 - noise2(x - h, y, 0, 4).0) / (2.0 * h);
            let fdy = (noise2(x, y + h, 0, 4).0 - noise2(x, y - h, 0, 4).0) / (2.0 * h);
            assert!((dx - fdx).abs() < 1e-5, "dx {dx} vs {fdx}");
            assert!((dy - fdy).abs() < 1e-5, "dy {dy} vs {fdy}");
        }
    }

    #[test]
    fn periodic_noise_wraps_exactly() {
        for k in 0..20 {
            let x = 0.77 * k as f64;
            let y = 0.31 * k as f64;
            let a = noise2(x, y, 9, 1).0;
            let b = noise2(x, y + 9.0, 9, 1).0;
            assert!((a - b).abs() < 1e-12);
        }
        let c0 = TubeCoords {
            u: 3.0,
            v: 1.0,
            circ: 140.0,
        };
        let c1 = TubeCoords {
            u: 3.0,
            v: 141.0,
            circ: 140.0,
        };
        assert!((worley(c0, 7.0, 3).2 - worley(c1, 7.0, 3).2).abs() < 1e-9);
        assert!((fbm2(c0, 8.0, 6, 0.01, 2).0 - fbm2(c1, 8.0, 6, 0.01, 2).0).abs() < 1e-9);
    }

    #[test]
    fn band_weight_cuts_fine_octaves() {
        assert_eq!(band_weight(1.0, 1.0), 0.0);
        assert_eq!(band_weight(4.0, 1.0), 1.0);
        let mid = band_weight(3.0, 1.0);
        assert!(mid > 0.0 && mid < 1.0);
    }

    #[test]
    fn worley_f1_le_f2_and_border_nonnegative() {
        for k in 0..100 {
            let c = TubeCoords {
                u: 0.13 * k as f64,
                v: 0.71 * k as f64,
                circ: 150.0,
            };
            let (f1, f2, b) = worley(c, 5.0, 9);
            assert!(f1 <= f2 + 1e-12);
            assert!(b >= -1e-9);
        }
    }
}
