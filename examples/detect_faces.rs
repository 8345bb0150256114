//! Prints the Haar detection (face box, eyes) and its time for images and frame 0 of
//! videos (`DETECT_PNG=F.png` also writes the last of them as a PNG, to look at):
//! `cargo run --release --example detect_faces -- FILE...`.
use facetrack::video::detect::FaceDetector;
use facetrack::video::{read_image, VideoReader};

fn main() -> anyhow::Result<()> {
    let t = std::time::Instant::now();
    let mut det = FaceDetector::new()?;
    println!(
        "cascades loaded in {:.1} ms",
        t.elapsed().as_secs_f64() * 1e3
    );
    for f in std::env::args().skip(1) {
        let p = std::path::PathBuf::from(&f);
        let frame = match p.extension().and_then(|e| e.to_str()) {
            Some("jpg" | "png" | "ppm" | "jpeg") => read_image(&p)?,
            _ => VideoReader::open(&p)?
                .read_gray()?
                .ok_or_else(|| anyhow::anyhow!("{f}: no frames"))?,
        };
        let t = std::time::Instant::now();
        let d = det.detect(&frame.view()?)?;
        println!("detection: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
        if let Some(out) = std::env::var_os("DETECT_PNG") {
            facetrack::video::write_image(std::path::Path::new(&out), frame.view()?)?;
        }
        println!("{f} {}x{}: {d:?}", frame.width, frame.height);
    }
    Ok(())
}
