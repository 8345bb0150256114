//! Criterion benches of the tracker's hot paths on a rendered yaw-sweep sequence:
//! the pose SFI warp, one CCA update, and one whole frame of tracking.
use criterion::{criterion_group, criterion_main, Criterion};
use facetrack::app::{rendered_sequence, RenderedSequence};
use facetrack::model::{Camera, FaceModel};
use facetrack::track::{Tracker, TrackerConfig};
use facetrack::warp::Normalisation;

fn benches(c: &mut Criterion) {
    let model = FaceModel::load_default(None).unwrap();
    let RenderedSequence {
        frames,
        states,
        texture,
        ..
    } = rendered_sequence(&model, "yaw-sweep", Some(40)).unwrap();
    let f0 = frames[0].view().unwrap();
    let cam = Camera::for_image(f0.width(), f0.height());
    let tracker = Tracker::train(
        &model,
        &f0,
        &states[0],
        &texture.shape_units,
        cam,
        TrackerConfig::default(),
    )
    .unwrap();
    let pts = tracker.clone().project_vertices(&states[0]);
    let pose = &tracker.sfis()[0];
    let mut out = vec![0.0f32; pose.template.len()];
    c.bench_function("warp pose SFI", |b| {
        b.iter(|| {
            pose.template
                .warp(&f0, &pts, Normalisation::ZeroMeanUnitVar, &mut out)
                .unwrap()
        })
    });
    let mut d = vec![0.0; pose.params.len()];
    c.bench_function("CCA update pose", |b| {
        b.iter(|| pose.g.apply_unchecked(&out, &mut d))
    });
    let views: Vec<_> = frames.iter().map(|f| f.view().unwrap()).collect();
    c.bench_function("track one frame", |b| {
        let mut t = tracker.clone();
        let mut k = 1;
        b.iter(|| {
            if k == views.len() {
                t = tracker.clone();
                k = 1;
            }
            t.track(&views[k]).unwrap();
            k += 1;
        })
    });
    c.bench_function("train three SFIs", |b| {
        b.iter(|| {
            Tracker::train(
                &model,
                &f0,
                &states[0],
                &texture.shape_units,
                cam,
                TrackerConfig::default(),
            )
            .unwrap()
        })
    });
}

criterion_group! {
    name = group;
    config = Criterion::default().sample_size(20);
    targets = benches
}
criterion_main!(group);
