//! A z-buffered, texture-mapping triangle rasteriser.
//!
//! Every output pixel whose centre (pixel `(i, j)` has its centre at `(i, j)`, as in
//! [`crate::model::camera`]) lies inside a projected triangle (edges included) takes the
//! texture colour, sampled bilinearly, at the barycentrically interpolated texture
//! coordinate; where triangles overlap the one nearest to the camera (smallest
//! interpolated distance) wins; triangles flagged invisible (back-facing) are skipped.
//!
//! Interpolation inside a triangle is **affine** in screen space (not perspective
//! correct), for depth and texture coordinates alike: this is what the tracker's piecewise
//! affine warp assumes, so a rendered frame warps back to the texture exactly, up to
//! resampling. At 640×480 with a face ~180 px wide the difference to perspective-correct
//! mapping is well below a pixel.

use crate::frame::{Frame, PixelFormat};

use super::SynthError;

/// The per-vertex data of one mesh draw.
#[derive(Debug, Clone, Copy)]
pub struct MeshDraw<'a> {
    /// Triangles (vertex indices).
    pub triangles: &'a [[usize; 3]],
    /// Per triangle: draw it (false for back-facing ones).
    pub visible: &'a [bool],
    /// Per vertex: position in the output image, pixels.
    pub screen: &'a [[f64; 2]],
    /// Per vertex: distance to the camera (smaller is nearer).
    pub depth: &'a [f64],
    /// Per vertex: position in the texture image, pixels.
    pub tex_coords: &'a [[f64; 2]],
}

/// Samples a Bgr8 frame bilinearly at `(x, y)` (pixel centres at integers; clamped to the
/// border). Returns B, G, R in 0..=255.
#[inline]
pub fn sample_bilinear(tex: &Frame, x: f64, y: f64) -> [f32; 3] {
    let xm = (tex.width - 1) as f64;
    let ym = (tex.height - 1) as f64;
    let x = if x.is_finite() { x.clamp(0.0, xm) } else { 0.0 };
    let y = if y.is_finite() { y.clamp(0.0, ym) } else { 0.0 };
    let x0 = x.floor() as usize;
    let y0 = y.floor() as usize;
    let x1 = (x0 + 1).min(tex.width - 1);
    let y1 = (y0 + 1).min(tex.height - 1);
    let fx = (x - x0 as f64) as f32;
    let fy = (y - y0 as f64) as f32;
    let d = &tex.data;
    let (r0, r1) = (y0 * tex.stride, y1 * tex.stride);
    let mut out = [0.0f32; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let a = d[r0 + 3 * x0 + c] as f32;
        let b = d[r0 + 3 * x1 + c] as f32;
        let e = d[r1 + 3 * x0 + c] as f32;
        let f = d[r1 + 3 * x1 + c] as f32;
        let top = a + (b - a) * fx;
        let bot = e + (f - e) * fx;
        *o = top + (bot - top) * fy;
    }
    out
}

/// Checks that `f` is a Bgr8 frame whose buffer holds its geometry.
pub(crate) fn check_bgr(f: &Frame, what: &'static str) -> Result<(), SynthError> {
    if f.format != PixelFormat::Bgr8 {
        return Err(SynthError::Frame {
            what,
            message: format!("expected a Bgr8 frame, got {:?}", f.format),
        });
    }
    f.view().map(|_| ()).map_err(|e| SynthError::Frame {
        what,
        message: e.to_string(),
    })
}

/// A rasteriser with its z-buffer, for frames of one size.
#[derive(Debug, Clone)]
pub struct Rasterizer {
    width: usize,
    height: usize,
    zbuf: Vec<f64>,
}

#[inline]
fn edge(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
}

impl Rasterizer {
    /// A rasteriser for `width × height` frames, z-buffer cleared.
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            zbuf: vec![f64::INFINITY; width * height],
        }
    }

    /// Clears the z-buffer (call before each frame).
    pub fn clear(&mut self) {
        self.zbuf.fill(f64::INFINITY);
    }

    /// The z-buffer: per pixel the depth drawn there (`+∞` where nothing was drawn).
    pub fn depth(&self) -> &[f64] {
        &self.zbuf
    }

    /// Draws `mesh` textured from `texture` into `dst` (both Bgr8; `dst` of the
    /// rasteriser's size), z-tested against what was drawn since the last [`clear`].
    /// Returns the number of pixel writes. Triangles with a non-finite vertex (behind the
    /// camera) or no area are skipped.
    ///
    /// [`clear`]: Rasterizer::clear
    pub fn draw(
        &mut self,
        mesh: &MeshDraw<'_>,
        texture: &Frame,
        dst: &mut Frame,
    ) -> Result<usize, SynthError> {
        check_bgr(texture, "texture")?;
        check_bgr(dst, "output frame")?;
        if dst.width != self.width || dst.height != self.height {
            return Err(SynthError::Frame {
                what: "output frame",
                message: format!(
                    "is {}x{} but the rasteriser was made for {}x{}",
                    dst.width, dst.height, self.width, self.height
                ),
            });
        }
        let nv = mesh.screen.len();
        if mesh.depth.len() != nv
            || mesh.tex_coords.len() != nv
            || mesh.visible.len() != mesh.triangles.len()
            || mesh.triangles.iter().flatten().any(|&i| i >= nv)
        {
            return Err(SynthError::Frame {
                what: "mesh",
                message: format!(
                    "inconsistent mesh: {nv} screen points, {} depths, {} texture coordinates, {} triangles with {} visibility flags (indices must be < {nv})",
                    mesh.depth.len(),
                    mesh.tex_coords.len(),
                    mesh.triangles.len(),
                    mesh.visible.len()
                ),
            });
        }
        let mut writes = 0;
        for (tri, &vis) in mesh.triangles.iter().zip(mesh.visible) {
            if !vis {
                continue;
            }
            let [mut i0, i1, mut i2] = *tri;
            let ok = [i0, i1, i2].iter().all(|&i| {
                mesh.screen[i][0].is_finite()
                    && mesh.screen[i][1].is_finite()
                    && mesh.depth[i].is_finite()
                    && mesh.tex_coords[i][0].is_finite()
                    && mesh.tex_coords[i][1].is_finite()
            });
            if !ok {
                continue;
            }
            let mut area = edge(mesh.screen[i0], mesh.screen[i1], mesh.screen[i2]);
            if area.abs() < 1e-12 {
                continue;
            }
            if area < 0.0 {
                std::mem::swap(&mut i0, &mut i2);
                area = -area;
            }
            writes += self.triangle([i0, i1, i2], area, mesh, texture, dst);
        }
        Ok(writes)
    }

    fn triangle(
        &mut self,
        idx: [usize; 3],
        area: f64,
        mesh: &MeshDraw<'_>,
        texture: &Frame,
        dst: &mut Frame,
    ) -> usize {
        let p = idx.map(|i| mesh.screen[i]);
        let z = idx.map(|i| mesh.depth[i]);
        let uv = idx.map(|i| mesh.tex_coords[i]);
        let minx = p
            .iter()
            .map(|q| q[0])
            .fold(f64::INFINITY, f64::min)
            .ceil()
            .max(0.0);
        let maxx = p
            .iter()
            .map(|q| q[0])
            .fold(f64::NEG_INFINITY, f64::max)
            .floor()
            .min(self.width as f64 - 1.0);
        let miny = p
            .iter()
            .map(|q| q[1])
            .fold(f64::INFINITY, f64::min)
            .ceil()
            .max(0.0);
        let maxy = p
            .iter()
            .map(|q| q[1])
            .fold(f64::NEG_INFINITY, f64::max)
            .floor()
            .min(self.height as f64 - 1.0);
        if minx > maxx || miny > maxy {
            return 0;
        }
        let inv = 1.0 / area;
        // Tolerance so that pixel centres exactly on a shared edge are never lost to
        // rounding (they may be drawn twice; the z-test keeps that harmless).
        let eps = -1e-9 * area;
        let mut writes = 0;
        for y in miny as usize..=maxy as usize {
            let row = y * dst.stride;
            for x in minx as usize..=maxx as usize {
                let q = [x as f64, y as f64];
                let w0 = edge(p[1], p[2], q);
                let w1 = edge(p[2], p[0], q);
                let w2 = edge(p[0], p[1], q);
                if w0 < eps || w1 < eps || w2 < eps {
                    continue;
                }
                let (l0, l1, l2) = (w0 * inv, w1 * inv, w2 * inv);
                let d = l0 * z[0] + l1 * z[1] + l2 * z[2];
                let zi = y * self.width + x;
                if d >= self.zbuf[zi] {
                    continue;
                }
                self.zbuf[zi] = d;
                let s = l0 * uv[0][0] + l1 * uv[1][0] + l2 * uv[2][0];
                let t = l0 * uv[0][1] + l1 * uv[1][1] + l2 * uv[2][1];
                let c = sample_bilinear(texture, s, t);
                let o = row + 3 * x;
                for (out, v) in dst.data[o..o + 3].iter_mut().zip(c) {
                    *out = (v + 0.5).clamp(0.0, 255.0) as u8;
                }
                writes += 1;
            }
        }
        writes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bgr(w: usize, h: usize, f: impl Fn(usize, usize) -> [u8; 3]) -> Frame {
        let mut fr = Frame::filled(w, h, PixelFormat::Bgr8, 0);
        for y in 0..h {
            for x in 0..w {
                let o = y * fr.stride + 3 * x;
                fr.data[o..o + 3].copy_from_slice(&f(x, y));
            }
        }
        fr
    }

    fn px(f: &Frame, x: usize, y: usize) -> [u8; 3] {
        let o = y * f.stride + 3 * x;
        [f.data[o], f.data[o + 1], f.data[o + 2]]
    }

    #[test]
    fn constant_triangle_coverage() {
        let tex = bgr(4, 4, |_, _| [10, 20, 30]);
        let mut dst = Frame::filled(64, 64, PixelFormat::Bgr8, 0);
        let mut r = Rasterizer::new(64, 64);
        let screen = [[10.0, 10.0], [50.0, 10.0], [10.0, 50.0]];
        let mesh = MeshDraw {
            triangles: &[[0, 1, 2]],
            visible: &[true],
            screen: &screen,
            depth: &[1.0; 3],
            tex_coords: &[[1.0, 1.0]; 3],
        };
        let n = r.draw(&mesh, &tex, &mut dst).unwrap();
        // Centres with x, y >= 10 and x + y <= 60: sum over y = 10..=50 of (61 - y - 10 + 1)... = 41·42/2.
        assert_eq!(n, 41 * 42 / 2);
        for y in 0..64 {
            for x in 0..64 {
                let inside = x >= 10 && y >= 10 && x + y <= 60;
                let want = if inside { [10, 20, 30] } else { [0, 0, 0] };
                assert_eq!(px(&dst, x, y), want, "({x}, {y})");
            }
        }
        // Either winding draws the same; invisible draws nothing.
        let mut dst2 = Frame::filled(64, 64, PixelFormat::Bgr8, 0);
        r.clear();
        let mesh2 = MeshDraw {
            triangles: &[[0, 2, 1]],
            ..mesh
        };
        r.draw(&mesh2, &tex, &mut dst2).unwrap();
        assert_eq!(dst, dst2);
        r.clear();
        let mesh3 = MeshDraw {
            visible: &[false],
            ..mesh
        };
        assert_eq!(r.draw(&mesh3, &tex, &mut dst2).unwrap(), 0);
    }

    #[test]
    fn gradient_texture_is_interpolated_affinely() {
        // Texture value = 2·x + y (B), x (G), y (R).
        let tex = bgr(100, 100, |x, y| [(x + y) as u8, x as u8, y as u8]);
        let mut dst = Frame::filled(40, 40, PixelFormat::Bgr8, 0);
        let mut r = Rasterizer::new(40, 40);
        // Screen (0,0)-(30,0)-(0,30) maps to texture (10,20)-(70,20)-(10,80): scale 2, shift.
        let mesh = MeshDraw {
            triangles: &[[0, 1, 2]],
            visible: &[true],
            screen: &[[0.0, 0.0], [30.0, 0.0], [0.0, 30.0]],
            depth: &[1.0; 3],
            tex_coords: &[[10.0, 20.0], [70.0, 20.0], [10.0, 80.0]],
        };
        r.draw(&mesh, &tex, &mut dst).unwrap();
        for (x, y) in [(0, 0), (5, 7), (20, 10), (0, 30), (12, 3)] {
            let (s, t) = (10 + 2 * x, 20 + 2 * y);
            assert_eq!(
                px(&dst, x, y),
                [(s + t) as u8, s as u8, t as u8],
                "({x}, {y})"
            );
        }
        // Half-pixel texture coordinates average neighbours.
        let c = sample_bilinear(&tex, 10.5, 20.25);
        assert!((c[1] - 10.5).abs() < 1e-4 && (c[2] - 20.25).abs() < 1e-4);
    }

    #[test]
    fn nearest_triangle_wins() {
        let red = bgr(2, 2, |x, _| if x == 0 { [0, 0, 255] } else { [255, 0, 0] });
        // Two overlapping triangles; the first (texture x = 0, red) is farther.
        let screen = [
            [0.0, 0.0],
            [20.0, 0.0],
            [0.0, 20.0],
            [0.0, 0.0],
            [20.0, 0.0],
            [0.0, 20.0],
        ];
        let tc = [[0.0, 0.0]; 3]
            .into_iter()
            .chain([[1.0, 0.0]; 3])
            .collect::<Vec<_>>();
        for (d_red, d_blue, want) in [(5.0, 3.0, [255, 0, 0]), (3.0, 5.0, [0, 0, 255])] {
            let mut dst = Frame::filled(24, 24, PixelFormat::Bgr8, 0);
            let mut r = Rasterizer::new(24, 24);
            let depth = [d_red, d_red, d_red, d_blue, d_blue, d_blue];
            let mesh = MeshDraw {
                triangles: &[[0, 1, 2], [3, 4, 5]],
                visible: &[true, true],
                screen: &screen,
                depth: &depth,
                tex_coords: &tc,
            };
            r.draw(&mesh, &red, &mut dst).unwrap();
            assert_eq!(px(&dst, 5, 5), want);
            assert_eq!(r.depth()[5 * 24 + 5], d_red.min(d_blue));
        }
        // Depth interpolates: a sloped triangle crossing a flat one splits the overlap.
        let screen = [
            [0.0, 0.0],
            [20.0, 0.0],
            [0.0, 20.0],
            [0.0, 0.0],
            [20.0, 0.0],
            [0.0, 20.0],
        ];
        let depth = [4.0, 4.0, 4.0, 3.0, 5.0, 3.0]; // second: depth 3 + x/10
        let mut dst = Frame::filled(24, 24, PixelFormat::Bgr8, 0);
        let mut r = Rasterizer::new(24, 24);
        let mesh = MeshDraw {
            triangles: &[[0, 1, 2], [3, 4, 5]],
            visible: &[true, true],
            screen: &screen,
            depth: &depth,
            tex_coords: &tc,
        };
        r.draw(&mesh, &red, &mut dst).unwrap();
        assert_eq!(px(&dst, 2, 2), [255, 0, 0]); // depth 3.2 < 4: second (blue)
        assert_eq!(px(&dst, 15, 2), [0, 0, 255]); // depth 4.5 > 4: first (red)
    }

    #[test]
    fn bad_inputs_are_errors() {
        let tex = Frame::filled(4, 4, PixelFormat::Gray8, 0);
        let mut dst = Frame::filled(8, 8, PixelFormat::Bgr8, 0);
        let mut r = Rasterizer::new(8, 8);
        let mesh = MeshDraw {
            triangles: &[[0, 1, 5]],
            visible: &[true],
            screen: &[[0.0; 2]; 3],
            depth: &[1.0; 3],
            tex_coords: &[[0.0; 2]; 3],
        };
        assert!(r
            .draw(&mesh, &tex, &mut dst)
            .unwrap_err()
            .to_string()
            .contains("Bgr8"));
        let tex = Frame::filled(4, 4, PixelFormat::Bgr8, 0);
        assert!(r
            .draw(&mesh, &tex, &mut dst)
            .unwrap_err()
            .to_string()
            .contains("inconsistent mesh"));
        let mut small = Frame::filled(4, 4, PixelFormat::Bgr8, 0);
        let ok = MeshDraw {
            triangles: &[[0, 1, 2]],
            ..mesh
        };
        assert!(r.draw(&ok, &tex, &mut small).is_err());
        // Off-screen and NaN triangles draw nothing, without panicking.
        let off = MeshDraw {
            screen: &[[-50.0, -50.0], [-40.0, -50.0], [-50.0, f64::NAN]],
            ..ok
        };
        assert_eq!(r.draw(&off, &tex, &mut dst).unwrap(), 0);
    }
}
