//! Writes frame N of a video as a PNG: `cargo run --release --example frame_png VIDEO N OUT.png`.
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(a.len() == 4, "usage: frame_png VIDEO N OUT.png");
    let mut r = facetrack::video::VideoReader::open(Path::new(&a[1]))?;
    let n: usize = a[2].parse()?;
    for _ in 0..n {
        r.read_bgr()?;
    }
    let f = r
        .read_bgr()?
        .ok_or_else(|| anyhow::anyhow!("no frame {n}"))?;
    facetrack::video::write_image(Path::new(&a[3]), f.view()?)?;
    Ok(())
}
