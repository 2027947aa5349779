//! Simulator throughput: physics steps per second with the arm and six objects (the
//! LIBERO-Object milk scene: five groceries and the basket), and renders per second of that scene
//! (RGB + mask + depth, read back) at 224 and 256 on the CPU renderer.

use bas_sim::episode::Episode;
use bas_sim::intervention::Condition;
use bas_sim::task::load_dir;
use bas_sim::view::{CameraName, View};
use criterion::{Criterion, criterion_group, criterion_main};

fn scene() -> Episode {
    let tasks =
        load_dir(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/tasks")))
            .expect("tasks");
    let t = tasks.iter().find(|t| t.name == "object_milk").expect("object_milk");
    Episode::reset(t, Condition::Clean, 7).expect("reset").0
}

fn physics(c: &mut Criterion) {
    let mut ep = scene();
    assert_eq!(ep.scene.objects.len(), 6);
    c.bench_function("sim/physics_step_arm_6_objects", |b| b.iter(|| ep.scene.physics.step()));
}

fn render(c: &mut Criterion) {
    let ep = scene();
    for size in [224u32, 256] {
        let mut view = View::new(size, size).expect("renderer");
        c.bench_function(&format!("sim/render_{size}"), |b| {
            b.iter(|| view.render(&ep, CameraName::Agent).expect("render"))
        });
    }
}

criterion_group!(benches, physics, render);
criterion_main!(benches);
