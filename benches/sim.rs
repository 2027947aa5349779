//! Simulator throughput: physics steps per second with the arm and six objects (the
//! LIBERO-Object milk scene: five groceries and the basket), and renders per second of that scene
//! (RGB + mask + depth, read back) at 224 and 256 on the CPU renderer.

use bas_sim::episode::Episode;
use bas_sim::intervention::Condition;
use bas_sim::task::load_dir;
use bas_sim::view::{CameraName, View};

mod support;
use support::Bench;

fn scene() -> Episode {
    let tasks =
        load_dir(std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/assets/tasks")))
            .expect("tasks");
    let t = tasks.iter().find(|t| t.name == "object_milk").expect("object_milk");
    Episode::reset(t, Condition::Clean, 7).expect("reset").0
}

fn main() {
    let mut b = Bench::from_args();
    let mut ep = scene();
    assert_eq!(ep.scene.objects.len(), 6);
    b.run("sim/physics_step_arm_6_objects", || ep.scene.physics.step());
    let ep = scene();
    for size in [224u32, 256] {
        let name = format!("sim/render_{size}");
        if b.wants(&name) {
            let mut view = View::new(size, size).expect("renderer");
            b.run(&name, || view.render(&ep, CameraName::Agent).expect("render"));
        }
    }
}
