//! Per-frame face detection (`DETECT=reacquire` for the re-acquisition's search) and
//! frame-change statistics (mean absolute difference, histogram distance) of a video,
//! with every tenth frame written as PNG into THUMB_DIR: how the clips of
//! `tests/reacquire.rs` were labelled.
//! `cargo run --release --example scan_video -- VIDEO [THUMB_DIR]`.
use facetrack::video::detect::{DetectOptions, FaceDetector};
use facetrack::video::VideoReader;

fn hist(f: &facetrack::frame::Frame) -> anyhow::Result<[f64; 32]> {
    let mut h = [0.0; 32];
    let v = f.view()?;
    let n = (v.width() * v.height()) as f64;
    for y in 0..v.height() {
        for x in 0..v.width() {
            h[(v.luma(x, y) as usize / 8).min(31)] += 1.0 / n;
        }
    }
    Ok(h)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let mut det = FaceDetector::new()?;
    let opts = match std::env::var("DETECT").as_deref() {
        Ok("reacquire") => DetectOptions::reacquire(),
        _ => DetectOptions::default(),
    };
    let mut r = VideoReader::open(std::path::Path::new(&args[1]))?;
    println!("{:?}", r.info());
    let mut prev: Option<(facetrack::frame::Frame, [f64; 32])> = None;
    let mut i = 0;
    while let Some(f) = r.read_gray()? {
        let h = hist(&f)?;
        let (mad, bh) = match &prev {
            Some((p, ph)) => {
                let mad = f
                    .data
                    .iter()
                    .zip(&p.data)
                    .map(|(a, b)| (*a as f64 - *b as f64).abs())
                    .sum::<f64>()
                    / f.data.len() as f64;
                let bc: f64 = h.iter().zip(ph).map(|(a, b)| (a * b).sqrt()).sum();
                (mad, (1.0 - bc).max(0.0).sqrt())
            }
            None => (0.0, 0.0),
        };
        let t = std::time::Instant::now();
        let d = det.detect_with(&f.view()?, &opts)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let ds = match &d {
            Some(d) => format!(
                "face {:.0},{:.0} {:.0}x{:.0} eyes {}",
                d.face[0],
                d.face[1],
                d.face[2],
                d.face[3],
                d.eyes.is_some()
            ),
            None => "-".into(),
        };
        println!("{i:4} mad {mad:6.2} bhat {bh:5.3} det {ms:6.1} ms {ds}");
        if let Some(dir) = args.get(2) {
            if i % 10 == 0 {
                facetrack::video::write_image(
                    &std::path::Path::new(dir).join(format!("{i:04}.png")),
                    f.view()?,
                )?;
            }
        }
        prev = Some((f, h));
        i += 1;
    }
    Ok(())
}
