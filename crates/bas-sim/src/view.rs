//! What the cameras see: every collider of the scene drawn as its primitive (bowls as one bowl
//! mesh), object colours (or the style intervention's palette and textures), the lighting of the
//! condition, the third-person ("agentview") and wrist cameras, and seeded pixel noise.

use crate::catalog::Kind;
use crate::episode::Episode;
use crate::intervention::Appearance;
use crate::physics::{ARM_ID, TABLE_ID};
use bas_render::{
    Camera, Draw, Frame, Lighting, Material, Mesh, MeshId, Pattern, RenderError, Renderer,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Mat4, Vec3};
use rapier3d::prelude::*;
use std::collections::HashMap;

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum CameraName {
    /// Third person, across the table facing the robot (LIBERO's agentview).
    Agent,
    /// On the gripper, looking along the approach axis.
    Wrist,
}

pub const BACKGROUND: [f32; 3] = [0.55, 0.62, 0.70];

pub struct View {
    renderer: Renderer,
    meshes: HashMap<[u32; 4], MeshId>,
}

/// HSV hue rotation of a linear colour, for the style palette.
fn hue_rotate(c: [f32; 3], turn: f32) -> [f32; 3] {
    let (r, g, b) = (c[0], c[1], c[2]);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let h = if d < 1e-6 {
        0.0
    } else if max == r {
        ((g - b) / d).rem_euclid(6.0)
    } else if max == g {
        (b - r) / d + 2.0
    } else {
        (r - g) / d + 4.0
    } / 6.0;
    let s = if max > 0.0 { d / max } else { 0.0 };
    // A grey stays grey but gets tinted, so every object's look changes.
    let (h, s) = ((h + turn).rem_euclid(1.0), s.max(0.35));
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (max * (1.0 - s), max * (1.0 - f * s), max * (1.0 - (1.0 - f) * s));
    match i as i32 % 6 {
        0 => [max, t, p],
        1 => [q, max, p],
        2 => [p, max, t],
        3 => [p, q, max],
        4 => [t, p, max],
        _ => [max, p, q],
    }
}

/// Each object's material: its colour, or under the style intervention a palette and texture
/// drawn from the style seed (per object id, so the change is consistent over an episode).
pub fn material(id: u32, base: [f32; 3], style: Option<u64>) -> Material {
    let Some(seed) = style else {
        return match id {
            TABLE_ID => Material {
                color: [0.62, 0.47, 0.32],
                pattern: Pattern::Noise { amount: 0.12, scale: 12.0 },
                specular: 0.05,
                shininess: 8.0,
            },
            ARM_ID => Material {
                color: [0.18, 0.18, 0.20],
                pattern: Pattern::Solid,
                specular: 0.5,
                shininess: 48.0,
            },
            _ => Material::solid(base),
        };
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (u64::from(id) << 32));
    let color = hue_rotate(base, rng.random_range(0.2..0.8));
    let other = hue_rotate(color, 0.5);
    let pattern = match rng.random_range(0..3) {
        0 => Pattern::Checker { color: other, scale: rng.random_range(20.0..60.0) },
        1 => Pattern::Stripes { color: other, scale: rng.random_range(20.0..60.0) },
        _ => Pattern::Noise { amount: 0.35, scale: rng.random_range(20.0..60.0) },
    };
    Material { color, pattern, specular: rng.random_range(0.0..0.6), shininess: 24.0 }
}

impl View {
    pub fn new(width: u32, height: u32) -> Result<Self, RenderError> {
        Ok(Self { renderer: Renderer::new(width, height)?, meshes: HashMap::new() })
    }

    pub fn adapter_info(&self) -> String {
        self.renderer.adapter_info()
    }

    fn mesh(&mut self, key: [u32; 4], make: impl FnOnce() -> Mesh) -> MeshId {
        if let Some(&m) = self.meshes.get(&key) {
            return m;
        }
        let m = self.renderer.add_mesh(&make());
        self.meshes.insert(key, m);
        m
    }

    /// Every collider as a draw, with materials for `appearance`.
    pub fn draws(&mut self, ep: &Episode, appearance: &Appearance) -> Vec<Draw> {
        let w = &ep.scene.physics.world;
        let bowls: HashMap<u32, (RigidBodyHandle, f32, f32)> = ep
            .scene
            .objects
            .iter()
            .filter(|o| matches!(o.spec.kind, Kind::BlackBowl | Kind::Ramekin))
            .map(|o| {
                let h = o.spec.half_extents();
                (o.id, (o.body, h[0], 2.0 * h[2]))
            })
            .collect();
        let colors: HashMap<u32, [f32; 3]> =
            ep.scene.objects.iter().map(|o| (o.id, o.spec.color)).collect();
        let mut out = Vec::with_capacity(w.colliders.len());
        let mut bowl_drawn = std::collections::HashSet::new();
        for (_, c) in w.colliders.iter() {
            let id = c.user_data as u32;
            let style = match appearance.background_seed {
                Some(seed) if id == TABLE_ID => Some(seed),
                _ => appearance.style_seed,
            };
            let mat = material(id, colors.get(&id).copied().unwrap_or([0.5; 3]), style);
            if let Some(&(body, r, h)) = bowls.get(&id) {
                if bowl_drawn.insert(id) {
                    let mesh =
                        self.mesh([2, r.to_bits(), h.to_bits(), 0], || Mesh::bowl(r, h, 0.006, 32));
                    let model = w.bodies[body].position().to_mat4()
                        * Mat4::from_translation(Vec3::new(0.0, 0.0, h / 2.0));
                    out.push(Draw { mesh, model, material: mat, object_id: id });
                }
                continue;
            }
            let pose = c.position().to_mat4();
            let (mesh, model) = if let Some(b) = c.shape().as_cuboid() {
                let he = b.half_extents;
                (
                    self.mesh([0, he.x.to_bits(), he.y.to_bits(), he.z.to_bits()], || {
                        Mesh::cuboid([he.x, he.y, he.z])
                    }),
                    pose,
                )
            } else if let Some(cy) = c.shape().as_cylinder() {
                // Rapier's cylinders run along local Y, the mesh's along Z.
                let m = self.mesh([1, cy.radius.to_bits(), cy.half_height.to_bits(), 0], || {
                    Mesh::cylinder(cy.radius, cy.half_height, 24)
                });
                (m, pose * Mat4::from_rotation_x(-std::f32::consts::FRAC_PI_2))
            } else {
                continue;
            };
            out.push(Draw { mesh, model, material: mat, object_id: id });
        }
        out
    }

    pub fn camera(ep: &Episode, name: CameraName, appearance: &Appearance) -> Camera {
        let add = |a: [f32; 3], b: [f32; 3]| [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
        match name {
            CameraName::Agent => Camera {
                eye: add([0.82, 0.0, 0.50], appearance.eye_offset),
                target: add([0.31, 0.0, 0.04], appearance.target_offset),
                up: [0.0, 0.0, 1.0],
                fov_y_deg: 48.0,
                near: 0.05,
                far: 3.0,
            },
            CameraName::Wrist => {
                let arm = &ep.scene.physics.arm;
                let t = arm.kinematics.tcp(&arm.joints(&ep.scene.physics.world));
                let p = t.w_axis.truncate().as_vec3();
                let z = t.z_axis.truncate().as_vec3();
                let x = t.x_axis.truncate().as_vec3();
                let eye = p - z * 0.13 + x * 0.04;
                Camera {
                    eye: eye.to_array(),
                    target: (p + z * 0.1).to_array(),
                    up: x.to_array(),
                    fov_y_deg: 70.0,
                    near: 0.02,
                    far: 2.0,
                }
            }
        }
    }

    pub fn lighting(appearance: &Appearance) -> Lighting {
        let l = Lighting::default();
        let k = appearance.light_intensity;
        let t = appearance.light_tint;
        Lighting {
            ambient: [l.ambient[0] * k * t[0], l.ambient[1] * k * t[1], l.ambient[2] * k * t[2]],
            color: t,
            intensity: l.intensity * k,
            ..l
        }
    }

    /// Renders the episode's current state from `camera` as its condition makes it look.
    pub fn render(&mut self, ep: &Episode, camera: CameraName) -> Result<Frame, RenderError> {
        let appearance = ep.applied.appearance.clone();
        self.render_with(ep, camera, &appearance)
    }

    /// As `render`, with an explicit appearance (e.g. the clean one for a probe view).
    pub fn render_with(
        &mut self,
        ep: &Episode,
        camera: CameraName,
        appearance: &Appearance,
    ) -> Result<Frame, RenderError> {
        let draws = self.draws(ep, appearance);
        let cam = Self::camera(ep, camera, appearance);
        let mut frame =
            self.renderer.render(&cam, &Self::lighting(appearance), &draws, BACKGROUND)?;
        if appearance.noise_sigma > 0.0 {
            add_noise(
                &mut frame.rgb,
                appearance.noise_sigma,
                appearance.noise_seed ^ ep.steps as u64,
            );
        }
        Ok(frame)
    }
}

/// Gaussian pixel noise (Box-Muller), sigma in 8-bit units, seeded.
pub fn add_noise(rgb: &mut [u8], sigma: f32, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for px in rgb.iter_mut() {
        let (u1, u2): (f32, f32) = (rng.random_range(1e-7..1.0), rng.random());
        let n = (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos();
        *px = (f32::from(*px) + sigma * n).round().clamp(0.0, 255.0) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::intervention::{Condition, Preserving};
    use crate::task::load_dir;

    fn task(name: &str) -> crate::task::Task {
        load_dir(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/tasks"))
            .unwrap()
            .into_iter()
            .find(|t| t.name == name)
            .unwrap()
    }

    #[test]
    fn mask_ids_match_the_rendered_objects() {
        let mut view = View::new(256, 256).unwrap();
        for name in ["object_milk", "spatial_bowl_next_to_ramekin_on_plate"] {
            let t = task(name);
            let (ep, _) = Episode::reset(&t, Condition::Clean, 7).unwrap();
            let f = view.render(&ep, CameraName::Agent).unwrap();
            let cam = View::camera(&ep, CameraName::Agent, &ep.applied.appearance);
            for o in &ep.scene.objects {
                // The top centre of each object: visible from the agentview camera above the table.
                let (p, _) = ep.scene.pose(o);
                let top = [p.x, p.y, p.z + o.spec.height() * 0.9];
                let (x, y, _) = cam
                    .project(top, f.width, f.height)
                    .unwrap_or_else(|| panic!("{name}: {} is off camera", o.name));
                let i = f.index_of(x, y).unwrap();
                assert_eq!(
                    f.mask[i], o.id,
                    "{name}: the mask at {}'s top reads {}",
                    o.name, f.mask[i]
                );
                let c = &f.rgb[i * 3..i * 3 + 3];
                assert!(c.iter().any(|&v| v > 5), "{name}: {} is drawn", o.name);
            }
            // The table and the arm are in the mask too; the sky is background.
            assert!(f.mask.contains(&TABLE_ID) && f.mask.contains(&ARM_ID) && f.mask.contains(&0));
            let wrist = view.render(&ep, CameraName::Wrist).unwrap();
            assert!(wrist.depth.iter().any(|d| d.is_finite()), "the wrist camera sees the table");
        }
    }

    #[test]
    fn preserving_interventions_change_pixels_not_masks() {
        let mut view = View::new(224, 224).unwrap();
        let t = task("object_milk");
        let (clean, _) = Episode::reset(&t, Condition::Clean, 7).unwrap();
        let base = view.render(&clean, CameraName::Agent).unwrap();
        for p in [
            Preserving::Illumination,
            Preserving::Style,
            Preserving::NoiseMargin,
            Preserving::NoiseHard,
        ] {
            let (ep, _) = Episode::reset(&t, Condition::Preserve(p), 7).unwrap();
            let f = view.render(&ep, CameraName::Agent).unwrap();
            assert_eq!(f.mask, base.mask, "{p:?} keeps the geometry");
            let diff: u64 =
                f.rgb.iter().zip(&base.rgb).map(|(a, b)| u64::from(a.abs_diff(*b))).sum();
            assert!(
                diff > (f.rgb.len() as u64),
                "{p:?} changes the pixels (mean diff {})",
                diff as f64 / f.rgb.len() as f64
            );
        }
        // Background restyles the table and nothing else: every other pixel is the clean one.
        let (ep, _) = Episode::reset(&t, Condition::Preserve(Preserving::Background), 7).unwrap();
        let f = view.render(&ep, CameraName::Agent).unwrap();
        assert_eq!(f.mask, base.mask);
        let (mut table, mut rest) = (0u64, 0u64);
        for (i, id) in f.mask.iter().enumerate() {
            let d: u64 =
                (0..3).map(|c| u64::from(f.rgb[3 * i + c].abs_diff(base.rgb[3 * i + c]))).sum();
            if *id == TABLE_ID { table += d } else { rest += d }
        }
        let table_px = f.mask.iter().filter(|&&m| m == TABLE_ID).count() as u64;
        assert!(table > 3 * table_px, "the table is restyled (mean diff {})", table / table_px);
        assert_eq!(rest, 0, "the arm, the objects and the sky are untouched");
        let (ep, _) = Episode::reset(&t, Condition::Preserve(Preserving::Viewpoint), 7).unwrap();
        assert_ne!(
            view.render(&ep, CameraName::Agent).unwrap().mask,
            base.mask,
            "viewpoint moves the camera"
        );
        let (ep, _) = Episode::reset(&t, Condition::Preserve(Preserving::Clutter), 7).unwrap();
        let f = view.render(&ep, CameraName::Agent).unwrap();
        assert!(
            f.mask.iter().any(|&m| m as usize > t.objects.len() && m < 1000),
            "clutter objects are drawn with their own ids"
        );
    }
}
