//! The renderer end to end on the machine's adapter (lavapipe or llvmpipe on CPU machines).

use crate::*;
use glam::{Mat4, Vec3};

/// A renderer or a clear panic: tests must fail, not skip, without an adapter.
fn renderer(width: u32, height: u32) -> Renderer {
    Renderer::new(width, height).unwrap_or_else(|e| panic!("{e}"))
}

fn translation(t: [f32; 3]) -> Mat4 {
    Mat4::from_cols_array_2d(&[
        [1., 0., 0., 0.],
        [0., 1., 0., 0.],
        [0., 0., 1., 0.],
        [t[0], t[1], t[2], 1.],
    ])
}

fn rotation_z(angle: f32, t: [f32; 3]) -> Mat4 {
    let (s, c) = angle.sin_cos();
    Mat4::from_cols_array_2d(&[
        [c, s, 0., 0.],
        [-s, c, 0., 0.],
        [0., 0., 1., 0.],
        [t[0], t[1], t[2], 1.],
    ])
}

/// Camera 2 m in front of the origin (at -Y) looking along +Y, Z up.
fn front_camera() -> Camera {
    Camera {
        eye: [0.0, -2.0, 0.5],
        target: [0.0, 0.0, 0.5],
        up: [0.0, 0.0, 1.0],
        fov_y_deg: 50.0,
        near: 0.05,
        far: 10.0,
    }
}

fn draw(mesh: MeshId, model: Mat4, color: [f32; 3], object_id: u32) -> Draw {
    Draw { mesh, model, material: Material::solid(color), object_id }
}

fn at(frame: &Frame, camera: &Camera, world: [f32; 3]) -> usize {
    let (x, y, _) = camera.project(world, frame.width, frame.height).expect("point not in view");
    frame.index_of(x, y).expect("projected outside the frame")
}

#[test]
fn meshes_face_outwards_and_have_consistent_attributes() {
    let meshes = [
        ("cuboid", Mesh::cuboid([0.1, 0.2, 0.3])),
        ("cylinder", Mesh::cylinder(0.05, 0.1, 16)),
        ("bowl", Mesh::bowl(0.08, 0.05, 0.008, 24)),
        ("sphere", Mesh::sphere(0.04, 12)),
    ];
    for (name, m) in &meshes {
        assert!(!m.indices.is_empty(), "{name}");
        assert_eq!(m.normals.len(), m.positions.len(), "{name}");
        assert_eq!(m.uvs.len(), m.positions.len(), "{name}");
        for tri in m.indices.chunks_exact(3) {
            let [p0, p1, p2] = [0, 1, 2].map(|k| Vec3::from(m.positions[tri[k] as usize]));
            let face = (p1 - p0).cross(p2 - p0);
            assert!(face.dot(face) > 0.0, "{name}: degenerate triangle {tri:?}");
            // CCW-from-outside winding: the geometric normal agrees with the vertex normals.
            for &i in tri {
                assert!(
                    face.dot(Vec3::from(m.normals[i as usize])) > 0.0,
                    "{name}: triangle {tri:?} faces inwards"
                );
            }
        }
    }
    let extent = |m: &Mesh, k: usize| m.positions.iter().map(|p| p[k].abs()).fold(0.0f32, f32::max);
    let cuboid = &meshes[0].1;
    assert_eq!((cuboid.positions.len(), cuboid.indices.len()), (24, 36));
    assert_eq!([0, 1, 2].map(|k| extent(cuboid, k)), [0.1, 0.2, 0.3]);
    assert!(
        (extent(&meshes[1].1, 0) - 0.05).abs() < 1e-6
            && (extent(&meshes[1].1, 2) - 0.1).abs() < 1e-6
    );
    assert!(
        (extent(&meshes[2].1, 0) - 0.08).abs() < 1e-6
            && (extent(&meshes[2].1, 2) - 0.025).abs() < 1e-6
    );
    let sphere = &meshes[3].1;
    assert!(sphere.positions.iter().all(|p| (Vec3::from(*p).length() - 0.04).abs() < 1e-6));
}

#[test]
fn projection_matches_view_proj_conventions() {
    let cam = front_camera();
    // The target is the image centre, at the eye-target distance.
    let (x, y, d) = cam.project(cam.target, 256, 224).unwrap();
    assert!((x - 128.0).abs() < 1e-3 && (y - 112.0).abs() < 1e-3 && (d - 2.0).abs() < 1e-5);
    // +Z (up) is towards row 0, +X is to the right for a camera looking along +Y.
    let (_, y_up, _) = cam.project([0.0, 0.0, 0.7], 256, 224).unwrap();
    let (x_right, _, _) = cam.project([0.2, 0.0, 0.5], 256, 224).unwrap();
    assert!(y_up < 112.0 && x_right > 128.0);
    assert!(cam.project([0.0, -3.0, 0.5], 256, 224).is_none(), "behind the camera");
    assert!(cam.project([5.0, 0.0, 0.5], 256, 224).is_none(), "off to the side");
    // A top-down camera with Z-up still has a valid basis.
    let top = Camera { eye: [0.0, 0.0, 2.0], target: [0.0; 3], ..cam };
    assert!(top.view_proj(1.0).is_finite());
    assert!(top.project([0.0; 3], 64, 64).is_some());
}

#[test]
fn two_cuboids_mask_depth_and_colour() {
    let mut r = renderer(256, 256);
    let cube = r.add_mesh(&Mesh::cuboid([0.1, 0.1, 0.1]));
    let cam = front_camera();
    let (red, green) = ([0.8, 0.1, 0.1], [0.1, 0.7, 0.15]);
    let draws = [
        draw(cube, translation([-0.3, 0.0, 0.5]), red, 3),
        draw(cube, translation([0.35, 0.5, 0.4]), green, 7),
    ];
    let f = r.render(&cam, &Lighting::default(), &draws, [0.05, 0.05, 0.08]).unwrap();
    assert_eq!((f.width, f.height), (256, 256));
    assert_eq!((f.rgb.len(), f.mask.len(), f.depth.len()), (256 * 256 * 3, 256 * 256, 256 * 256));
    // Front faces (y = centre - 0.1) are perpendicular to the camera axis: depth is exact there.
    for (centre, id, depth) in [([-0.3, 0.0, 0.5], 3, 1.9), ([0.35, 0.5, 0.4], 7, 2.4)] {
        let front = [centre[0], centre[1] - 0.1, centre[2]];
        let i = at(&f, &cam, front);
        assert_eq!(f.mask[i], id);
        assert!(
            (f.depth[i] - depth).abs() < 0.01,
            "id {id}: depth {} expected {depth}",
            f.depth[i]
        );
        let [r, g, b] = [0, 1, 2].map(|k| f.rgb[3 * i + k] as i32);
        match id {
            3 => assert!(r > 2 * g && r > 2 * b, "red cube looks {r},{g},{b}"),
            _ => assert!(g > 2 * r && g > 2 * b, "green cube looks {r},{g},{b}"),
        }
    }
    // Background: between the cubes, and the image corners.
    let gap = at(&f, &cam, [0.02, 0.0, 0.5]);
    for i in [gap, 0, 255, 256 * 255, 256 * 256 - 1] {
        assert_eq!(f.mask[i], 0, "pixel {i}");
        assert_eq!(f.depth[i], f32::INFINITY, "pixel {i}");
    }
    let ids: std::collections::BTreeSet<u32> = f.mask.iter().copied().collect();
    assert_eq!(ids.into_iter().collect::<Vec<_>>(), [0, 3, 7]);
}

#[test]
fn nearer_object_hides_farther_one_whatever_the_draw_order() {
    let mut r = renderer(224, 224);
    let cube = r.add_mesh(&Mesh::cuboid([0.1, 0.1, 0.1]));
    let big = r.add_mesh(&Mesh::cuboid([0.3, 0.3, 0.3]));
    let cam = front_camera();
    let near = draw(cube, translation([0.0, -0.5, 0.5]), [0.9, 0.2, 0.2], 1);
    let far = draw(big, rotation_z(0.3, [0.0, 0.6, 0.5]), [0.2, 0.2, 0.9], 2);
    let light = Lighting::default();
    let a = r.render(&cam, &light, &[near, far], [0.0; 3]).unwrap();
    let b = r.render(&cam, &light, &[far, near], [0.0; 3]).unwrap();
    assert_eq!(a.mask, b.mask);
    let centre = at(&a, &cam, [0.0, 0.6, 0.5]);
    assert_eq!(a.mask[centre], 1, "the near cube must cover the far one's centre");
    assert!((a.depth[centre] - 1.4).abs() < 0.01);
    let beside = at(&a, &cam, [0.25, 0.6, 0.72]);
    assert_eq!(a.mask[beside], 2, "the far cube shows beside the near one");
    assert!(a.depth[beside] > 2.0);
}

fn pattern_scene(r: &mut Renderer) -> (Camera, Vec<Draw>) {
    let cuboid = r.add_mesh(&Mesh::cuboid([0.12, 0.12, 0.12]));
    let cylinder = r.add_mesh(&Mesh::cylinder(0.08, 0.12, 24));
    let bowl = r.add_mesh(&Mesh::bowl(0.12, 0.08, 0.01, 32));
    let sphere = r.add_mesh(&Mesh::sphere(0.1, 24));
    let grey = [0.7, 0.7, 0.7];
    let materials = [
        Material {
            pattern: Pattern::Checker { color: [0.05, 0.05, 0.05], scale: 20.0 },
            ..Material::solid(grey)
        },
        Material {
            pattern: Pattern::Stripes { color: [0.9, 0.8, 0.1], scale: 25.0 },
            ..Material::solid(grey)
        },
        Material {
            pattern: Pattern::Noise { amount: 0.6, scale: 30.0 },
            specular: 0.0,
            ..Material::solid(grey)
        },
        Material { specular: 0.8, shininess: 64.0, ..Material::solid([0.2, 0.4, 0.9]) },
    ];
    let meshes = [cuboid, cylinder, bowl, sphere];
    let draws = (0..4)
        .map(|k| Draw {
            mesh: meshes[k],
            model: rotation_z(0.4 * k as f32, [-0.45 + 0.3 * k as f32, 0.0, 0.5]),
            material: materials[k],
            object_id: k as u32 + 1,
        })
        .collect();
    let cam = Camera { eye: [0.0, -1.2, 1.1], ..front_camera() };
    (cam, draws)
}

#[test]
fn rendering_is_deterministic_and_patterns_show() {
    let mut r = renderer(256, 256);
    let (cam, draws) = pattern_scene(&mut r);
    let light = Lighting::default();
    let a = r.render(&cam, &light, &draws, [0.1, 0.1, 0.1]).unwrap();
    let b = r.render(&cam, &light, &draws, [0.1, 0.1, 0.1]).unwrap();
    assert_eq!(a.rgb, b.rgb);
    assert_eq!(a.mask, b.mask);
    assert!(a.depth.iter().zip(&b.depth).all(|(x, y)| x.to_bits() == y.to_bits()));
    // Every object is visible, and each patterned one shows both light and dark texels.
    for id in 1..=4u32 {
        let lum: Vec<i32> = (0..a.mask.len())
            .filter(|&i| a.mask[i] == id)
            .map(|i| (0..3).map(|k| a.rgb[3 * i + k] as i32).sum())
            .collect();
        assert!(lum.len() > 200, "object {id} covers only {} pixels", lum.len());
        let spread = lum.iter().max().unwrap() - lum.iter().min().unwrap();
        if id <= 3 {
            assert!(spread > 120, "pattern on object {id} is not visible (spread {spread})");
        }
    }
    // Swapping the palette changes the colours but not the geometry.
    let mut restyled = draws.clone();
    restyled[0].material.pattern = Pattern::Solid;
    let c = r.render(&cam, &light, &restyled, [0.1, 0.1, 0.1]).unwrap();
    assert_eq!(c.mask, a.mask);
    assert_ne!(c.rgb, a.rgb);
}

#[test]
fn sizes_224_256_and_padded_rows_work() {
    let mut r = renderer(224, 224);
    let cube = r.add_mesh(&Mesh::cuboid([0.1, 0.1, 0.1]));
    let cam = front_camera();
    let draws = [draw(cube, translation([0.2, 0.0, 0.6]), [0.8, 0.1, 0.1], 5)];
    // 100 px rows are 400 bytes, padded to 512 for the copy: checks the unpadding.
    for (w, h) in [(224, 224), (256, 256), (100, 60), (224, 224)] {
        r.resize(w, h).unwrap();
        let f = r.render(&cam, &Lighting::default(), &draws, [0.0; 3]).unwrap();
        assert_eq!(
            (f.width, f.height, f.mask.len(), f.rgb.len()),
            (w, h, (w * h) as usize, (w * h * 3) as usize)
        );
        assert_eq!(f.mask[at(&f, &cam, [0.2, -0.1, 0.6])], 5, "{w}x{h}");
        assert_eq!(f.mask[0], 0, "{w}x{h}");
    }
    assert!(matches!(r.resize(0, 10), Err(RenderError::Size { .. })));
}

#[test]
fn many_draws_grow_the_uniform_buffer_and_unknown_meshes_are_errors() {
    let mut r = renderer(128, 128);
    let cube = r.add_mesh(&Mesh::cuboid([0.03, 0.03, 0.03]));
    let cam = front_camera();
    // 40 > the initial 16 slots; each cube gets its own id.
    let draws: Vec<Draw> = (0..40)
        .map(|k| {
            let p = [-0.5 + 0.1 * (k % 10) as f32, 0.0, 0.2 + 0.2 * (k / 10) as f32];
            draw(cube, translation(p), [0.5, 0.5, 0.5], k + 1)
        })
        .collect();
    let mut frame = Frame::default();
    r.render_into(&cam, &Lighting::default(), &draws, [0.0; 3], &mut frame).unwrap();
    let ids: std::collections::BTreeSet<u32> =
        frame.mask.iter().copied().filter(|&id| id != 0).collect();
    assert_eq!(ids.len(), 40);
    let bad = Draw { mesh: MeshId(99), ..draws[0] };
    assert!(matches!(
        r.render(&cam, &Lighting::default(), &[bad], [0.0; 3]),
        Err(RenderError::UnknownMesh(99))
    ));
}
