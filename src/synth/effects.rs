//! Deterministic image effects: sensor noise, blur, illumination gain (seeded with the
//! crate's generator, [`SplitMix64`]).

use crate::frame::Frame;
pub use crate::rng::SplitMix64;

#[allow(clippy::excessive_precision)] // Acklam's published coefficients, kept verbatim.
/// The standard normal quantile function (Acklam's rational approximation, relative error
/// < 1.2e-9), for `p` in (0, 1).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e+01,
        2.209460984245205e+02,
        -2.759285104469687e+02,
        1.383577518672690e+02,
        -3.066479806614716e+01,
        2.506628277459239e+00,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e+01,
        1.615858368580409e+02,
        -1.556989798598866e+02,
        6.680131188771972e+01,
        -1.328068155288572e+01,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e+00,
        -2.549732539343734e+00,
        4.374664141464968e+00,
        2.938163982698783e+00,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-03,
        3.224671290700398e-01,
        2.445134137142996e+00,
        3.754408661907416e+00,
    ];
    let p = p.clamp(1e-300, 1.0 - 1e-16);
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// Gaussian noise by table lookup: 65536 equiprobable quantiles of N(0, σ²), indexed by 16
/// random bits (4 samples per 64-bit draw). Its tails end at ±4.3σ; its standard
/// deviation is σ within 0.1%.
#[derive(Debug, Clone)]
pub struct GaussianTable {
    table: Vec<f32>,
}

impl GaussianTable {
    /// The table for standard deviation `sigma`.
    pub fn new(sigma: f64) -> Self {
        let n = 1usize << 16;
        let table = (0..n)
            .map(|i| (sigma * normal_quantile((i as f64 + 0.5) / n as f64)) as f32)
            .collect();
        Self { table }
    }

    /// One sample from 16 random bits.
    #[inline]
    pub fn sample(&self, bits16: u64) -> f32 {
        self.table[(bits16 & 0xFFFF) as usize]
    }
}

/// 3×3 binomial blur (`[1 2 1]/4` in x then y, borders replicated) of a packed
/// (stride = width·channels) frame, in place; `tmp` is scratch space.
pub fn blur_binomial3(frame: &mut Frame, tmp: &mut Vec<u16>) {
    let (w, h, c) = (frame.width, frame.height, frame.format.channels());
    let stride = frame.stride;
    tmp.resize(w * h * c, 0);
    // Horizontal pass into tmp (×4).
    for y in 0..h {
        let row = &frame.data[y * stride..y * stride + w * c];
        let out = &mut tmp[y * w * c..(y + 1) * w * c];
        for x in 0..w {
            let xl = x.saturating_sub(1);
            let xr = (x + 1).min(w - 1);
            for k in 0..c {
                out[x * c + k] =
                    row[xl * c + k] as u16 + 2 * row[x * c + k] as u16 + row[xr * c + k] as u16;
            }
        }
    }
    // Vertical pass back (÷16, rounded).
    let wc = w * c;
    for y in 0..h {
        let (yu, yd) = (y.saturating_sub(1), (y + 1).min(h - 1));
        let (u, m, d) = (
            &tmp[yu * wc..(yu + 1) * wc],
            &tmp[y * wc..(y + 1) * wc],
            &tmp[yd * wc..(yd + 1) * wc],
        );
        let out = &mut frame.data[y * stride..y * stride + wc];
        for i in 0..wc {
            out[i] = ((u[i] + 2 * m[i] + d[i] + 8) >> 4) as u8;
        }
    }
}

/// Multiplies every sample by `gain` and adds Gaussian noise from `noise` (if any), drawing
/// random bits from `rng`; results are rounded and clamped to 0..=255.
pub fn gain_and_noise(
    frame: &mut Frame,
    gain: f32,
    noise: Option<&GaussianTable>,
    rng: &mut SplitMix64,
) {
    let wc = frame.width * frame.format.channels();
    for y in 0..frame.height {
        let row = &mut frame.data[y * frame.stride..y * frame.stride + wc];
        match noise {
            None => {
                for v in row.iter_mut() {
                    *v = (*v as f32 * gain + 0.5).clamp(0.0, 255.0) as u8;
                }
            }
            Some(t) => {
                for chunk in row.chunks_mut(4) {
                    let mut bits = rng.next_u64();
                    for v in chunk {
                        let n = t.sample(bits);
                        bits >>= 16;
                        *v = (*v as f32 * gain + n + 0.5).clamp(0.0, 255.0) as u8;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::PixelFormat;

    #[test]
    fn gaussian_table_moments() {
        assert!((normal_quantile(0.975) - 1.959963985).abs() < 1e-8);
        assert!(normal_quantile(0.5).abs() < 1e-12);
        let t = GaussianTable::new(2.0);
        let n = t.table.len() as f64;
        let mean = t.table.iter().map(|&v| v as f64).sum::<f64>() / n;
        let sd = (t.table.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / n).sqrt();
        assert!(mean.abs() < 1e-6 && (sd - 2.0).abs() < 0.002, "{mean} {sd}");
    }

    #[test]
    fn blur_keeps_constants_and_spreads_an_impulse() {
        let mut f = Frame::filled(5, 5, PixelFormat::Gray8, 100);
        let mut tmp = Vec::new();
        blur_binomial3(&mut f, &mut tmp);
        assert!(f.data.iter().all(|&v| v == 100));
        let mut f = Frame::filled(5, 5, PixelFormat::Gray8, 0);
        f.data[12] = 160;
        blur_binomial3(&mut f, &mut tmp);
        assert_eq!(&f.data[6..9], &[10, 20, 10]);
        assert_eq!(&f.data[11..14], &[20, 40, 20]);
    }

    #[test]
    fn noise_has_the_asked_sigma() {
        let mut f = Frame::filled(200, 100, PixelFormat::Bgr8, 128);
        let t = GaussianTable::new(2.0);
        gain_and_noise(&mut f, 1.0, Some(&t), &mut SplitMix64::new(3));
        let n = f.data.len() as f64;
        let mean = f.data.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = f
            .data
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n;
        // Rounding adds 1/12 to the variance.
        assert!(
            (mean - 128.0).abs() < 0.05 && (var - 4.0 - 1.0 / 12.0).abs() < 0.15,
            "{mean} {var}"
        );
        let mut g = Frame::filled(2, 1, PixelFormat::Gray8, 200);
        gain_and_noise(&mut g, 1.5, None, &mut SplitMix64::new(0));
        assert_eq!(g.data, vec![255, 255]);
    }
}
