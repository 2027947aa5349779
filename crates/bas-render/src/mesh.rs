//! Triangle meshes in object space: boxes, cylinders, bowls and spheres (surfaces of revolution
//! share one lathe).

use glam::Vec3;

/// Triangle mesh in object space. `uvs` are surface coordinates in metres (not 0..1), so procedural
/// patterns have the same physical size on every object. Triangles are counter-clockwise seen from
/// outside (back faces are culled).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    pub uvs: Vec<[f32; 2]>,
    pub indices: Vec<u32>,
}

/// A point of a lathe profile: radius, height, and the outward normal in the (r, z) plane.
type ProfilePoint = [f32; 4];

impl Mesh {
    /// Box centred on the origin; flat-shaded, 4 vertices per face.
    pub fn cuboid(half_extents: [f32; 3]) -> Mesh {
        // (normal axis, u axis, v axis) with u x v = normal, so the quads wind CCW from outside.
        const FACES: [([f32; 3], [f32; 3], [f32; 3]); 6] = [
            ([1., 0., 0.], [0., 1., 0.], [0., 0., 1.]),
            ([-1., 0., 0.], [0., 0., 1.], [0., 1., 0.]),
            ([0., 1., 0.], [0., 0., 1.], [1., 0., 0.]),
            ([0., -1., 0.], [1., 0., 0.], [0., 0., 1.]),
            ([0., 0., 1.], [1., 0., 0.], [0., 1., 0.]),
            ([0., 0., -1.], [0., 1., 0.], [1., 0., 0.]),
        ];
        let extent = |axis: [f32; 3]| Vec3::from(axis.map(f32::abs)).dot(Vec3::from(half_extents));
        let mut mesh = Mesh::default();
        for (n, u, v) in FACES {
            let (dn, du, dv) = (extent(n), extent(u), extent(v));
            let base = mesh.positions.len() as u32;
            for (su, sv) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                mesh.positions
                    .push(std::array::from_fn(|k| n[k] * dn + u[k] * su * du + v[k] * sv * dv));
                mesh.normals.push(n);
                mesh.uvs.push([su * du, sv * dv]);
            }
            mesh.indices.extend([0, 1, 2, 0, 2, 3].map(|i| base + i));
        }
        mesh
    }

    /// Closed cylinder around the local Z axis, centred on the origin, with flat caps; `segments`
    /// (at least 3) around the axis.
    pub fn cylinder(radius: f32, half_height: f32, segments: u32) -> Mesh {
        let (r, h) = (radius, half_height);
        lathe(
            &[
                &[[0.0, -h, 0.0, -1.0], [r, -h, 0.0, -1.0]],
                &[[r, -h, 1.0, 0.0], [r, h, 1.0, 0.0]],
                &[[r, h, 0.0, 1.0], [0.0, h, 0.0, 1.0]],
            ],
            segments,
        )
    }

    /// Open-topped bowl around the local Z axis, spanning z in [-height/2, height/2]: a flat foot of
    /// radius 0.7 * `outer_radius`, a straight flared outer wall up to `outer_radius` at the rim, and
    /// an inner surface `wall` metres inside it (floor `wall` above the base, flat rim annulus on top).
    /// `wall` is clamped to keep the shape valid; `segments` (at least 3) around the axis.
    pub fn bowl(outer_radius: f32, height: f32, wall: f32, segments: u32) -> Mesh {
        let (rim, foot) = (outer_radius, 0.7 * outer_radius);
        let (bottom, top) = (-0.5 * height, 0.5 * height);
        let wall = wall.clamp(1e-4, 0.45 * height.min(foot));
        let slant = (rim - foot).hypot(height);
        // Outward normal of the flared wall in (r, z), and the horizontal width of a wall that is
        // `wall` thick perpendicular to its surface.
        let (nr, nz) = (height / slant, -(rim - foot) / slant);
        let inset = wall * slant / height;
        let floor = bottom + wall;
        let inner_rim = rim - inset;
        let inner_foot = foot + (rim - foot) * (floor - bottom) / height - inset;
        // The profile runs counter-clockwise around the wall's cross-section: base outwards, up the
        // outside, across the rim, down the inside, along the floor back to the axis.
        lathe(
            &[
                &[[0.0, bottom, 0.0, -1.0], [foot, bottom, 0.0, -1.0]],
                &[[foot, bottom, nr, nz], [rim, top, nr, nz]],
                &[[rim, top, 0.0, 1.0], [inner_rim, top, 0.0, 1.0]],
                &[[inner_rim, top, -nr, -nz], [inner_foot, floor, -nr, -nz]],
                &[[inner_foot, floor, 0.0, 1.0], [0.0, floor, 0.0, 1.0]],
            ],
            segments,
        )
    }

    /// UV sphere centred on the origin: `segments` around the Z axis, `segments / 2` rings (minimums
    /// 3 and 2), smooth normals.
    pub fn sphere(radius: f32, segments: u32) -> Mesh {
        let rings = (segments / 2).max(2);
        let profile: Vec<ProfilePoint> = (0..=rings)
            .map(|i| {
                let phi = std::f32::consts::PI * (i as f32 / rings as f32 - 0.5);
                // Exact zero radius at the poles lets `lathe` drop the degenerate triangles there.
                let c = if i == 0 || i == rings { 0.0 } else { phi.cos() };
                [radius * c, radius * phi.sin(), c, phi.sin()]
            })
            .collect();
        lathe(&[&profile], segments)
    }
}

/// Surface of revolution around Z. Each strip is a polyline of profile points, smooth within the
/// strip and creased between strips (their vertices are not shared). Profiles must run
/// counter-clockwise around the solid's (r, z) cross-section for the triangles to face outwards.
fn lathe(strips: &[&[ProfilePoint]], segments: u32) -> Mesh {
    let segments = segments.max(3);
    let columns = segments + 1; // the seam column is duplicated so u can run to 2*pi*r
    let mut mesh = Mesh::default();
    for strip in strips {
        let base = mesh.positions.len() as u32;
        let mut v = 0.0;
        for (i, &[r, z, nr, nz]) in strip.iter().enumerate() {
            if i > 0 {
                let [pr, pz, ..] = strip[i - 1];
                v += (r - pr).hypot(z - pz);
            }
            for j in 0..columns {
                // `j % segments` gives the seam column bit-identical positions, so no crack.
                let theta = std::f32::consts::TAU * (j % segments) as f32 / segments as f32;
                let (s, c) = theta.sin_cos();
                mesh.positions.push([r * c, r * s, z]);
                mesh.normals.push([nr * c, nr * s, nz]);
                mesh.uvs.push([std::f32::consts::TAU * j as f32 / segments as f32 * r, v]);
            }
        }
        for i in 0..strip.len().saturating_sub(1) as u32 {
            for j in 0..segments {
                let a = base + i * columns + j;
                let (b, c, d) = (a + 1, a + columns, a + columns + 1);
                // +theta then +profile is outward (d/dtheta x d/dprofile); skip triangles collapsed
                // onto the axis.
                if strip[i as usize][0] > 0.0 {
                    mesh.indices.extend([a, b, c]);
                }
                if strip[i as usize + 1][0] > 0.0 {
                    mesh.indices.extend([b, d, c]);
                }
            }
        }
    }
    mesh
}

/// Handle to a mesh uploaded with [`Renderer::add_mesh`](crate::renderer::Renderer::add_mesh); valid only for that renderer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MeshId(pub(crate) usize);
