//! A hand-like occluder drawn over a rendered face (the `occlusion` scenario): a palm (an
//! elongated ellipse) and four fingers (thin ellipses) in a skin colour with a fixed
//! texture (creases and mottling that move with the hand), placed over the lower half of
//! the face on the image right, slid sideways out of the frame by an offset. It is drawn
//! into the video only: the ground truth is the face's state, as if the hand were not
//! there.

use crate::frame::Frame;

/// Skin colour of the hand (B, G, R).
const SKIN_BGR: [f64; 3] = [112.0, 142.0, 196.0];

/// An ellipse in the hand's own frame (units of [`SCALE`] face widths; x to the image right, y
/// down, origin at the palm's centre).
struct Ellipse {
    centre: [f64; 2],
    /// Semi-axes along the hand's x and y.
    semi: [f64; 2],
    /// Rotation in the hand's frame, radians.
    angle: f64,
}

impl Ellipse {
    fn contains(&self, p: [f64; 2]) -> bool {
        let (s, c) = self.angle.sin_cos();
        let (dx, dy) = (p[0] - self.centre[0], p[1] - self.centre[1]);
        let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
        (u / self.semi[0]).powi(2) + (v / self.semi[1]).powi(2) <= 1.0
    }
}

/// The palm and the four fingers, pointing to the upper left (over the mouth and cheek).
fn parts() -> [Ellipse; 5] {
    let finger = |cx: f64, cy: f64| Ellipse {
        centre: [cx, cy],
        semi: [0.26, 0.055],
        angle: -0.45,
    };
    [
        Ellipse {
            centre: [0.0, 0.0],
            semi: [0.24, 0.19],
            angle: -0.45,
        },
        finger(-0.34, -0.02),
        finger(-0.30, 0.11),
        finger(-0.25, 0.23),
        finger(-0.36, -0.15),
    ]
}

/// Where the hand is on the face: its palm centre relative to the face box (fractions of
/// the face width from the box centre; image axes).
const PLACE: [f64; 2] = [0.30, 0.27];

/// Size of the hand: its parts are in units of this many face widths (with 1.3 the hand
/// covers ~30 % of the rendered face's pixels, `synth::tests`).
const SCALE: f64 = 1.3;

/// A texture value in [−1, 1] at hand-frame point `p`: crease lines across the fingers
/// and a mottled pattern, fixed to the hand.
fn texture(p: [f64; 2]) -> f64 {
    let creases = (p[0] * 60.0 + p[1] * 25.0).sin() * (p[1] * 17.0).cos();
    let mottle =
        ((p[0] * 113.0).sin() * (p[1] * 97.0).sin() + (p[0] * 37.0 + p[1] * 53.0).cos()) / 2.0;
    0.6 * creases + 0.4 * mottle
}

/// Draws the hand into `frame` (Bgr8) over a face whose projected vertices are `screen`
/// (their bounding box places and sizes the hand): at `offset` 0 in place over the lower
/// right of the face, at 1 slid to the right by 1.7 face widths (beside it). Returns the
/// pixels drawn. Non-finite vertices are ignored; with none finite nothing is drawn.
pub fn draw_hand(frame: &mut Frame, screen: &[[f64; 2]], offset: f64) -> usize {
    let finite = screen
        .iter()
        .filter(|p| p[0].is_finite() && p[1].is_finite());
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in finite {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    if lo[0] > hi[0] {
        return 0;
    }
    let face_width = hi[0] - lo[0];
    let centre = [
        (lo[0] + hi[0]) / 2.0 + (PLACE[0] + 1.7 * offset) * face_width,
        (lo[1] + hi[1]) / 2.0 + PLACE[1] * face_width,
    ];
    let width = SCALE * face_width;
    let parts = parts();
    // The hand's extent (fingers reach 0.36 + 0.26 from the palm).
    let reach = 0.7 * width;
    let (w, h) = (frame.width as f64, frame.height as f64);
    let x0 = (centre[0] - reach).floor().clamp(0.0, w) as usize;
    let x1 = (centre[0] + reach).ceil().clamp(0.0, w) as usize;
    let y0 = (centre[1] - reach).floor().clamp(0.0, h) as usize;
    let y1 = (centre[1] + reach).ceil().clamp(0.0, h) as usize;
    let mut drawn = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            let p = [
                (x as f64 - centre[0]) / width,
                (y as f64 - centre[1]) / width,
            ];
            if !parts.iter().any(|e| e.contains(p)) {
                continue;
            }
            let shade = 1.0 + 0.12 * texture(p) - 0.25 * p[1].max(0.0);
            let i = y * frame.stride + 3 * x;
            for (k, c) in SKIN_BGR.iter().enumerate() {
                frame.data[i + k] = (c * shade).round().clamp(0.0, 255.0) as u8;
            }
            drawn += 1;
        }
    }
    drawn
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::PixelFormat;

    /// A face box 100 px wide, 130 high, centred at (200, 150).
    fn face_box() -> Vec<[f64; 2]> {
        vec![[150.0, 85.0], [250.0, 215.0], [f64::NAN, 0.0]]
    }

    #[test]
    fn in_place_it_covers_the_lower_right_of_the_face_and_beside_it_nothing() {
        let mut f = Frame::filled(400, 300, PixelFormat::Bgr8, 0);
        let n = draw_hand(&mut f, &face_box(), 0.0);
        assert!(n > 0);
        let covered = |f: &Frame, x: usize, y: usize| f.data[y * f.stride + 3 * x] != 0;
        // Inside the face box: the lower right is covered, the eyes (upper half) are not.
        let (mut inside, mut upper) = (0, 0);
        for y in 85..215 {
            for x in 150..250 {
                if covered(&f, x, y) {
                    inside += 1;
                    upper += usize::from(y < 130);
                }
            }
        }
        let frac = inside as f64 / (100.0 * 130.0);
        println!("the hand covers {:.1} % of the face box", 100.0 * frac);
        assert!((0.2..0.4).contains(&frac), "covers {frac} of the box");
        assert!(
            upper * 10 < inside,
            "{upper} of {inside} in the upper third"
        );
        assert!(covered(&f, 225, 180) && !covered(&f, 170, 100));
        // Slid out: nothing inside the face box.
        let mut g = Frame::filled(400, 300, PixelFormat::Bgr8, 0);
        draw_hand(&mut g, &face_box(), 1.0);
        assert!((85..215).all(|y| (150..250).all(|x| !covered(&g, x, y))));
        // No finite vertex: nothing drawn.
        assert_eq!(draw_hand(&mut g, &[[f64::NAN; 2]], 0.0), 0);
    }

    #[test]
    fn it_is_textured_in_skin_colours() {
        let mut f = Frame::filled(400, 300, PixelFormat::Bgr8, 0);
        draw_hand(&mut f, &face_box(), 0.0);
        let px: Vec<[u8; 3]> = f
            .data
            .chunks(3)
            .filter(|c| c[0] != 0)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        // Red above green above blue everywhere; many distinct shades.
        assert!(px.iter().all(|p| p[2] > p[1] && p[1] > p[0]));
        let mut reds: Vec<u8> = px.iter().map(|p| p[2]).collect();
        reds.sort_unstable();
        reds.dedup();
        assert!(reds.len() > 20, "{} shades", reds.len());
    }
}
