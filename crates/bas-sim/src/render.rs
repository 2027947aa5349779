//! Headless wgpu renderer: one pass draws a list of meshes into RGB, an object-id mask and metric
//! depth, then reads all three back. Built for a CPU rasteriser (Vulkan lavapipe, or GL llvmpipe with
//! `WGPU_BACKEND=gl`): meshes are uploaded once, and every per-frame GPU resource (targets, uniform
//! slots, readback buffer) is kept and reused, so a frame costs one submit and one map.
//!
//! Conventions: right-handed world, usually Z-up, metres. Matrices are column-major `[[f32; 4]; 4]`
//! (`m[column][row]`). Colours are linear 0..1; the RGB output is sRGB-encoded 8-bit.

use std::sync::{Arc, mpsc};

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt;

/// Column-major 4x4 matrix, `m[column][row]`.
pub type Mat4 = [[f32; 4]; 4];

/// Per-draw uniforms live in one buffer at 256-byte slots, addressed by a dynamic offset. 256 is the
/// largest `min_uniform_buffer_offset_alignment` WebGPU allows, so it is valid on every adapter.
const DRAW_SLOT: u64 = 256;
/// Slots allocated up front; the buffer doubles when a frame has more draws.
const INITIAL_DRAW_SLOTS: usize = 16;
const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const ID_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
/// Metric depth is stored as f32 bits in an integer target: GL llvmpipe (Mesa 22, desktop GL 4.5)
/// does not offer R32Float as a render target through wgpu, while R32Uint is renderable everywhere.
const LINEAR_DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;

/// What went wrong, and at which step.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(
        "no graphics adapter found ({source}); install mesa-vulkan-drivers (Vulkan lavapipe, a CPU \
         renderer) or set WGPU_BACKEND=gl to use llvmpipe"
    )]
    NoAdapter { source: wgpu::RequestAdapterError },
    #[error("could not open a device on {adapter}: {source}")]
    Device { adapter: String, source: wgpu::RequestDeviceError },
    #[error("GPU error while {stage}: {source}")]
    Gpu { stage: &'static str, source: wgpu::Error },
    #[error("render size {width}x{height} is not within 1..={max} per side")]
    Size { width: u32, height: u32, max: u32 },
    #[error("mesh id {0} was not added to this renderer")]
    UnknownMesh(usize),
    #[error("waiting for the GPU failed: {0}")]
    Poll(#[from] wgpu::PollError),
    #[error("reading the frame back failed: {0}")]
    Readback(String),
}

// ---------------------------------------------------------------------------------------------
// Meshes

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
        let extent = |axis: [f32; 3]| dot(axis.map(f32::abs), half_extents);
        let mut mesh = Mesh::default();
        for (n, u, v) in FACES {
            let (dn, du, dv) = (extent(n), extent(u), extent(v));
            let base = mesh.positions.len() as u32;
            for (su, sv) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                mesh.positions.push(std::array::from_fn(|k| n[k] * dn + u[k] * su * du + v[k] * sv * dv));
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

/// Handle to a mesh uploaded with [`Renderer::add_mesh`]; valid only for that renderer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct MeshId(usize);

// ---------------------------------------------------------------------------------------------
// Scene description

/// Procedural surface pattern, evaluated per fragment. `scale` is cells (or stripes) per metre of
/// the mesh's uv surface coordinates; noise uses object-space position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pattern {
    Solid,
    /// Checkerboard of the material colour and `color`.
    Checker {
        color: [f32; 3],
        scale: f32,
    },
    /// Bands across the u direction alternating the material colour and `color`.
    Stripes {
        color: [f32; 3],
        scale: f32,
    },
    /// Smooth value noise modulating the material colour by up to +-`amount` (relative).
    Noise {
        amount: f32,
        scale: f32,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Linear 0..1 base colour.
    pub color: [f32; 3],
    pub pattern: Pattern,
    /// Weight of the white Blinn-Phong highlight (0 = matte).
    pub specular: f32,
    /// Blinn-Phong exponent; values below 1 are treated as 1.
    pub shininess: f32,
}

impl Material {
    /// A plain, slightly glossy material of one colour.
    pub fn solid(color: [f32; 3]) -> Material {
        Material { color, pattern: Pattern::Solid, specular: 0.2, shininess: 32.0 }
    }
}

impl Default for Material {
    fn default() -> Material {
        Material::solid([0.6, 0.6, 0.6])
    }
}

/// One mesh instance in a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Draw {
    pub mesh: MeshId,
    /// World-from-object transform, column-major. Rigid or positively scaled (a mirroring transform
    /// flips the winding and the faces get culled).
    pub model: Mat4,
    pub material: Material,
    /// Written to the mask; 0 means background.
    pub object_id: u32,
}

/// Pinhole camera looking from `eye` at `target`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub eye: [f32; 3],
    pub target: [f32; 3],
    pub up: [f32; 3],
    pub fov_y_deg: f32,
    pub near: f32,
    pub far: f32,
}

impl Camera {
    /// Unit (right, up, forward) axes. If `up` is parallel to the view direction (a top-down view
    /// with Z-up), world Y, then X, stands in for it so the basis stays defined.
    fn basis(&self) -> ([f32; 3], [f32; 3], [f32; 3]) {
        let f = normalize(sub(self.target, self.eye));
        let right = [self.up, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
            .into_iter()
            .map(|up| cross(f, up))
            .find(|s| dot(*s, *s) > 1e-12)
            .map_or([1.0, 0.0, 0.0], normalize);
        (right, cross(right, f), f)
    }

    /// View matrix (world to camera; the camera looks down its -Z).
    pub fn view(&self) -> Mat4 {
        let (s, u, f) = self.basis();
        let e = self.eye;
        [
            [s[0], u[0], -f[0], 0.0],
            [s[1], u[1], -f[1], 0.0],
            [s[2], u[2], -f[2], 0.0],
            [-dot(s, e), -dot(u, e), dot(f, e), 1.0],
        ]
    }

    /// Projection times view for the given width/height aspect, with wgpu's clip space (z in 0..1).
    pub fn view_proj(&self, aspect: f32) -> Mat4 {
        let t = 1.0 / (0.5 * self.fov_y_deg.to_radians()).tan();
        let (n, f) = (self.near, self.far);
        let proj = [
            [t / aspect, 0.0, 0.0, 0.0],
            [0.0, t, 0.0, 0.0],
            [0.0, 0.0, f / (n - f), -1.0],
            [0.0, 0.0, n * f / (n - f), 0.0],
        ];
        mat_mul(&proj, &self.view())
    }

    /// Where a world point lands in a `width` x `height` image: `(x, y, depth)` with x right, y down,
    /// row 0 at the top, in continuous pixel units (pixel `(i, j)` covers `[i, i+1) x [j, j+1)`), and
    /// depth in metres along the camera axis, the quantity [`Frame::depth`] holds. `None` if the point
    /// is outside the view frustum (off-image, nearer than `near` or farther than `far`).
    pub fn project(&self, world: [f32; 3], width: u32, height: u32) -> Option<(f32, f32, f32)> {
        let clip =
            mat_vec(&self.view_proj(width as f32 / height as f32), [world[0], world[1], world[2], 1.0]);
        let depth = clip[3];
        if !(self.near..=self.far).contains(&depth) {
            return None;
        }
        let (nx, ny) = (clip[0] / depth, clip[1] / depth);
        if nx.abs() > 1.0 || ny.abs() > 1.0 {
            return None;
        }
        Some((0.5 * (nx + 1.0) * width as f32, 0.5 * (1.0 - ny) * height as f32, depth))
    }
}

/// One directional light plus ambient, shaded Blinn-Phong.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lighting {
    /// Linear ambient colour, multiplied by the surface colour.
    pub ambient: [f32; 3],
    /// Direction the light travels (from the light into the scene); need not be unit length.
    pub direction: [f32; 3],
    pub color: [f32; 3],
    pub intensity: f32,
}

impl Default for Lighting {
    /// White light from above, slightly front-left of a camera at -X or -Y looking at the table.
    fn default() -> Lighting {
        Lighting { ambient: [0.3; 3], direction: [0.35, 0.45, -0.82], color: [1.0; 3], intensity: 0.8 }
    }
}

/// One rendered frame. All images are row-major with row 0 at the top.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// `width * height * 3` bytes, sRGB-encoded.
    pub rgb: Vec<u8>,
    /// Object id per pixel, 0 for background.
    pub mask: Vec<u32>,
    /// Metres along the camera axis; `f32::INFINITY` where nothing was drawn.
    pub depth: Vec<f32>,
}

impl Frame {
    /// Buffer index (into `mask`, `depth`, or `rgb` / 3) of the pixel holding the continuous pixel
    /// coordinates that [`Camera::project`] returns; `None` outside the image.
    pub fn index_of(&self, x: f32, y: f32) -> Option<usize> {
        let inside = (0.0..self.width as f32).contains(&x) && (0.0..self.height as f32).contains(&y);
        inside.then(|| y as usize * self.width as usize + x as usize)
    }
}

// ---------------------------------------------------------------------------------------------
// GPU side

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Vertex {
    position: [f32; 3],
    normal: [f32; 3],
    uv: [f32; 2],
}

/// Matches `FrameUniform` in the shader.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct FrameUniform {
    view_proj: Mat4,
    eye: [f32; 4],
    forward: [f32; 4],
    /// Unit vector towards the light.
    to_light: [f32; 4],
    /// Colour times intensity.
    light: [f32; 4],
    ambient: [f32; 4],
}

/// Matches `DrawUniform` in the shader (WGSL size 176: mat3x3 columns are padded to vec4).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct DrawUniform {
    model: Mat4,
    normal: [[f32; 4]; 3],
    color: [f32; 4],
    pattern_color: [f32; 4],
    /// x: scale, y: noise amount, z: specular, w: shininess.
    params: [f32; 4],
    kind: u32,
    object_id: u32,
    _pad: [u32; 2],
}

impl DrawUniform {
    fn new(d: &Draw) -> DrawUniform {
        let m = &d.material;
        let (kind, pattern_color, scale, amount) = match m.pattern {
            Pattern::Solid => (0, m.color, 0.0, 0.0),
            Pattern::Checker { color, scale } => (1, color, scale, 0.0),
            Pattern::Stripes { color, scale } => (2, color, scale, 0.0),
            Pattern::Noise { amount, scale } => (3, m.color, scale, amount),
        };
        DrawUniform {
            model: d.model,
            normal: normal_matrix(&d.model).map(|c| [c[0], c[1], c[2], 0.0]),
            color: [m.color[0], m.color[1], m.color[2], 1.0],
            pattern_color: [pattern_color[0], pattern_color[1], pattern_color[2], 1.0],
            params: [scale, amount, m.specular, m.shininess.max(1.0)],
            kind,
            object_id: d.object_id,
            _pad: [0; 2],
        }
    }
}

const SHADER: &str = r#"
struct FrameUniform {
    view_proj: mat4x4<f32>,
    eye: vec4<f32>,
    forward: vec4<f32>,
    to_light: vec4<f32>,
    light: vec4<f32>,
    ambient: vec4<f32>,
};
struct DrawUniform {
    model: mat4x4<f32>,
    normal: mat3x3<f32>,
    color: vec4<f32>,
    pattern_color: vec4<f32>,
    params: vec4<f32>,
    kind: u32,
    object_id: u32,
};
@group(0) @binding(0) var<uniform> frame: FrameUniform;
@group(0) @binding(1) var<uniform> draw: DrawUniform;

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) object: vec3<f32>,
    @location(4) @interpolate(flat) id: u32,
};

@vertex
fn vs_main(@location(0) position: vec3<f32>, @location(1) normal: vec3<f32>, @location(2) uv: vec2<f32>) -> VsOut {
    let world = draw.model * vec4<f32>(position, 1.0);
    var out: VsOut;
    out.clip = frame.view_proj * world;
    out.world = world.xyz;
    out.normal = draw.normal * normal;
    out.uv = uv;
    out.object = position;
    out.id = draw.object_id;
    return out;
}

// Integer hash of a lattice point to [0, 1]; wrapping u32 arithmetic is exact on every backend.
fn hash3(p: vec3<i32>) -> f32 {
    let q = bitcast<vec3<u32>>(p);
    var h = (q.x * 0x8da6b343u) ^ (q.y * 0xd8163841u) ^ (q.z * 0xcb1ab31fu);
    h = (h ^ (h >> 16u)) * 0x7feb352du;
    h = (h ^ (h >> 15u)) * 0x846ca68bu;
    h = h ^ (h >> 16u);
    return f32(h >> 8u) / 16777215.0;
}

fn value_noise(p: vec3<f32>) -> f32 {
    let i = vec3<i32>(floor(p));
    let f = fract(p);
    let s = f * f * (3.0 - 2.0 * f);
    let x00 = mix(hash3(i), hash3(i + vec3<i32>(1, 0, 0)), s.x);
    let x10 = mix(hash3(i + vec3<i32>(0, 1, 0)), hash3(i + vec3<i32>(1, 1, 0)), s.x);
    let x01 = mix(hash3(i + vec3<i32>(0, 0, 1)), hash3(i + vec3<i32>(1, 0, 1)), s.x);
    let x11 = mix(hash3(i + vec3<i32>(0, 1, 1)), hash3(i + vec3<i32>(1, 1, 1)), s.x);
    return mix(mix(x00, x10, s.y), mix(x01, x11, s.y), s.z);
}

fn albedo(uv: vec2<f32>, object: vec3<f32>) -> vec3<f32> {
    let base = draw.color.rgb;
    let scale = draw.params.x;
    switch draw.kind {
        case 1u: {
            let cell = vec2<i32>(floor(uv * scale));
            return select(base, draw.pattern_color.rgb, ((cell.x + cell.y) & 1) == 1);
        }
        case 2u: {
            return select(base, draw.pattern_color.rgb, (i32(floor(uv.x * scale)) & 1) == 1);
        }
        case 3u: {
            let n = value_noise(object * scale);
            return base * max(1.0 + draw.params.y * (2.0 * n - 1.0), 0.0);
        }
        default: {
            return base;
        }
    }
}

struct FsOut {
    @location(0) color: vec4<f32>,
    @location(1) id: u32,
    @location(2) depth_bits: u32,
};

@fragment
fn fs_main(in: VsOut) -> FsOut {
    let n = normalize(in.normal);
    let l = frame.to_light.xyz;
    let v = normalize(frame.eye.xyz - in.world);
    let h = normalize(l + v);
    let diffuse = max(dot(n, l), 0.0);
    let spec = select(0.0, pow(max(dot(n, h), 0.0), draw.params.w), diffuse > 0.0) * draw.params.z;
    let rgb = albedo(in.uv, in.object) * (frame.ambient.rgb + frame.light.rgb * diffuse) + frame.light.rgb * spec;
    var out: FsOut;
    out.color = vec4<f32>(rgb, 1.0);
    out.id = in.id;
    out.depth_bits = bitcast<u32>(dot(in.world - frame.eye.xyz, frame.forward.xyz));
    return out;
}
"#;

struct GpuMesh {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    index_count: u32,
}

/// Size-dependent resources: the render targets and the readback buffer that holds all three
/// colour targets, one after another, at 256-byte-aligned rows.
struct Targets {
    width: u32,
    height: u32,
    padded_row: u32,
    color: wgpu::Texture,
    ids: wgpu::Texture,
    linear_depth: wgpu::Texture,
    views: [wgpu::TextureView; 3],
    depth_view: wgpu::TextureView,
    readback: wgpu::Buffer,
}

impl Targets {
    fn new(device: &wgpu::Device, width: u32, height: u32) -> Targets {
        let texture = |label, format, usage| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: wgpu::Extent3d { width, height, depth_or_array_layers: 1 },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                view_formats: &[],
            })
        };
        let usage = wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC;
        let color = texture("bas-sim color", COLOR_FORMAT, usage);
        let ids = texture("bas-sim ids", ID_FORMAT, usage);
        let linear_depth = texture("bas-sim linear depth", LINEAR_DEPTH_FORMAT, usage);
        let depth = texture(
            "bas-sim depth",
            wgpu::TextureFormat::Depth32Float,
            wgpu::TextureUsages::RENDER_ATTACHMENT,
        );
        let views = [&color, &ids, &linear_depth].map(|t| t.create_view(&Default::default()));
        // All three colour formats are 4 bytes per pixel.
        let padded_row = (width * 4).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT);
        let readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("bas-sim readback"),
            size: 3 * u64::from(padded_row) * u64::from(height),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Targets {
            width,
            height,
            padded_row,
            color,
            ids,
            linear_depth,
            views,
            depth_view: depth.create_view(&Default::default()),
            readback,
        }
    }

    fn plane_size(&self) -> u64 {
        u64::from(self.padded_row) * u64::from(self.height)
    }
}

/// Offscreen renderer; see the module docs.
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter_info: wgpu::AdapterInfo,
    pipeline: wgpu::RenderPipeline,
    bind_group_layout: wgpu::BindGroupLayout,
    frame_uniform: wgpu::Buffer,
    draw_uniforms: wgpu::Buffer,
    draw_capacity: usize,
    bind_group: wgpu::BindGroup,
    /// CPU staging for the per-draw slots, kept so frames do not allocate.
    draw_bytes: Vec<u8>,
    targets: Targets,
    meshes: Vec<GpuMesh>,
}

impl Renderer {
    /// Opens a device and builds the pipeline and `width` x `height` targets. The backend follows
    /// `WGPU_BACKEND` (e.g. `vulkan` or `gl`); a CPU (fallback) adapter is preferred, then any.
    pub fn new(width: u32, height: u32) -> Result<Renderer, RenderError> {
        let adapter = request_adapter()?;
        let adapter_info = adapter.get_info();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("bas-sim"),
            required_limits: wgpu::Limits::downlevel_defaults().using_resolution(adapter.limits()),
            ..Default::default()
        }))
        .map_err(|source| RenderError::Device { adapter: describe(&adapter_info), source })?;
        // wgpu panics on errors no scope catches; log them instead. Frames run inside error scopes,
        // so a broken resource still surfaces as a RenderError from `render`.
        device.on_uncaptured_error(Arc::new(|e| tracing::error!("wgpu: {e}")));
        tracing::info!("bas-sim renderer on {}", describe(&adapter_info));
        check_size(&device, width, height)?;

        let scope_device = device.clone(); // the closure takes `device` into the renderer
        scoped(&scope_device, "creating the pipeline", move || {
            let bind_group_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("bas-sim uniforms"),
                entries: &[
                    uniform_entry(0, false, size_of::<FrameUniform>()),
                    uniform_entry(1, true, size_of::<DrawUniform>()),
                ],
            });
            let frame_uniform = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("bas-sim frame uniform"),
                size: size_of::<FrameUniform>() as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            let draw_uniforms = create_draw_buffer(&device, INITIAL_DRAW_SLOTS);
            Renderer {
                pipeline: create_pipeline(&device, &bind_group_layout),
                bind_group: create_bind_group(&device, &bind_group_layout, &frame_uniform, &draw_uniforms),
                targets: Targets::new(&device, width, height),
                bind_group_layout,
                frame_uniform,
                draw_uniforms,
                draw_capacity: INITIAL_DRAW_SLOTS,
                draw_bytes: Vec::new(),
                meshes: Vec::new(),
                device,
                queue,
                adapter_info,
            }
        })
    }

    /// Adapter name, backend and type, e.g. "llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan, Cpu)".
    pub fn adapter_info(&self) -> String {
        describe(&self.adapter_info)
    }

    /// Current output `(width, height)`.
    pub fn size(&self) -> (u32, u32) {
        (self.targets.width, self.targets.height)
    }

    /// Changes the output size; a no-op if it is unchanged. Meshes stay uploaded.
    pub fn resize(&mut self, width: u32, height: u32) -> Result<(), RenderError> {
        if (width, height) == self.size() {
            return Ok(());
        }
        check_size(&self.device, width, height)?;
        self.targets =
            scoped(&self.device, "resizing the targets", || Targets::new(&self.device, width, height))?;
        Ok(())
    }

    /// Uploads a mesh once; draws refer to it by the returned id.
    ///
    /// # Panics
    /// If `normals` or `uvs` do not match `positions` in length, or the indices are not whole
    /// triangles of valid vertices.
    pub fn add_mesh(&mut self, mesh: &Mesh) -> MeshId {
        let n = mesh.positions.len();
        assert!(
            mesh.normals.len() == n && mesh.uvs.len() == n,
            "mesh: positions, normals and uvs differ in length"
        );
        assert!(mesh.indices.len().is_multiple_of(3), "mesh: index count is not a multiple of 3");
        assert!(mesh.indices.iter().all(|&i| (i as usize) < n), "mesh: index out of range");
        let vertices: Vec<Vertex> = (0..n)
            .map(|i| Vertex { position: mesh.positions[i], normal: mesh.normals[i], uv: mesh.uvs[i] })
            .collect();
        let buffer = |label, contents, usage| {
            self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents,
                usage,
            })
        };
        self.meshes.push(GpuMesh {
            vertices: buffer("bas-sim vertices", bytemuck::cast_slice(&vertices), wgpu::BufferUsages::VERTEX),
            indices: buffer(
                "bas-sim indices",
                bytemuck::cast_slice(&mesh.indices),
                wgpu::BufferUsages::INDEX,
            ),
            index_count: mesh.indices.len() as u32,
        });
        MeshId(self.meshes.len() - 1)
    }

    /// Renders `draws` over a `background` (linear RGB) colour and reads the frame back.
    pub fn render(
        &mut self,
        camera: &Camera,
        lighting: &Lighting,
        draws: &[Draw],
        background: [f32; 3],
    ) -> Result<Frame, RenderError> {
        let mut frame = Frame::default();
        self.render_into(camera, lighting, draws, background, &mut frame)?;
        Ok(frame)
    }

    /// As [`Renderer::render`], but refills `frame`, reusing its allocations.
    pub fn render_into(
        &mut self,
        camera: &Camera,
        lighting: &Lighting,
        draws: &[Draw],
        background: [f32; 3],
        frame: &mut Frame,
    ) -> Result<(), RenderError> {
        if let Some(d) = draws.iter().find(|d| d.mesh.0 >= self.meshes.len()) {
            return Err(RenderError::UnknownMesh(d.mesh.0));
        }
        // The scope needs its own handle: the closure borrows `self` mutably.
        let device = self.device.clone();
        scoped(&device, "rendering a frame", || {
            self.upload_uniforms(camera, lighting, draws)?;
            self.draw_and_read(draws, background, frame)
        })?
    }

    fn upload_uniforms(
        &mut self,
        camera: &Camera,
        lighting: &Lighting,
        draws: &[Draw],
    ) -> Result<(), RenderError> {
        let (w, h) = self.size();
        let (_, _, forward) = camera.basis();
        let light = lighting.color.map(|c| c * lighting.intensity);
        let to_light = normalize(lighting.direction).map(|c| -c);
        let uniform = FrameUniform {
            view_proj: camera.view_proj(w as f32 / h as f32),
            eye: extend(camera.eye, 1.0),
            forward: extend(forward, 0.0),
            to_light: extend(to_light, 0.0),
            light: extend(light, 0.0),
            ambient: extend(lighting.ambient, 0.0),
        };
        self.queue.write_buffer(&self.frame_uniform, 0, bytemuck::bytes_of(&uniform));
        if draws.is_empty() {
            return Ok(());
        }
        if draws.len() > self.draw_capacity {
            let capacity = draws.len().next_power_of_two();
            let device = &self.device;
            let (buffer, group) = scoped(device, "growing the draw uniforms", || {
                let buffer = create_draw_buffer(device, capacity);
                let group = create_bind_group(device, &self.bind_group_layout, &self.frame_uniform, &buffer);
                (buffer, group)
            })?;
            (self.draw_uniforms, self.bind_group, self.draw_capacity) = (buffer, group, capacity);
        }
        self.draw_bytes.clear();
        self.draw_bytes.resize(draws.len() * DRAW_SLOT as usize, 0);
        for (slot, d) in self.draw_bytes.chunks_exact_mut(DRAW_SLOT as usize).zip(draws) {
            slot[..size_of::<DrawUniform>()].copy_from_slice(bytemuck::bytes_of(&DrawUniform::new(d)));
        }
        self.queue.write_buffer(&self.draw_uniforms, 0, &self.draw_bytes);
        Ok(())
    }

    fn draw_and_read(
        &self,
        draws: &[Draw],
        background: [f32; 3],
        frame: &mut Frame,
    ) -> Result<(), RenderError> {
        let t = &self.targets;
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("bas-sim frame") });
        {
            let [r, g, b] = background.map(f64::from);
            let clears = [
                wgpu::Color { r, g, b, a: 1.0 },
                wgpu::Color::TRANSPARENT,
                // Background depth: the bits of f32::INFINITY.
                wgpu::Color { r: f64::from(f32::INFINITY.to_bits()), g: 0.0, b: 0.0, a: 0.0 },
            ];
            let attachments: Vec<_> = t
                .views
                .iter()
                .zip(clears)
                .map(|(view, clear)| {
                    Some(wgpu::RenderPassColorAttachment {
                        view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(clear),
                            store: wgpu::StoreOp::Store,
                        },
                    })
                })
                .collect();
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("bas-sim pass"),
                color_attachments: &attachments,
                // Only used for the depth test: metric depth goes to its own colour target, which
                // also works on GL, where depth textures cannot be copied to buffers.
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &t.depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                ..Default::default()
            });
            pass.set_pipeline(&self.pipeline);
            let mut bound = None;
            for (i, d) in draws.iter().enumerate() {
                let mesh = &self.meshes[d.mesh.0];
                if mesh.index_count == 0 {
                    continue;
                }
                if bound != Some(d.mesh) {
                    pass.set_vertex_buffer(0, mesh.vertices.slice(..));
                    pass.set_index_buffer(mesh.indices.slice(..), wgpu::IndexFormat::Uint32);
                    bound = Some(d.mesh);
                }
                pass.set_bind_group(0, &self.bind_group, &[(i as u64 * DRAW_SLOT) as u32]);
                pass.draw_indexed(0..mesh.index_count, 0, 0..1);
            }
        }
        for (k, texture) in [&t.color, &t.ids, &t.linear_depth].into_iter().enumerate() {
            encoder.copy_texture_to_buffer(
                texture.as_image_copy(),
                wgpu::TexelCopyBufferInfo {
                    buffer: &t.readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: k as u64 * t.plane_size(),
                        bytes_per_row: Some(t.padded_row),
                        rows_per_image: Some(t.height),
                    },
                },
                wgpu::Extent3d { width: t.width, height: t.height, depth_or_array_layers: 1 },
            );
        }
        let submission = self.queue.submit([encoder.finish()]);

        let (tx, rx) = mpsc::sync_channel(1);
        t.readback.map_async(wgpu::MapMode::Read, .., move |result| {
            // The receiver outlives the wait below; a send error cannot happen.
            let _ = tx.send(result);
        });
        self.device.poll(wgpu::PollType::Wait { submission_index: Some(submission), timeout: None })?;
        rx.try_recv()
            .map_err(|_| RenderError::Readback("the map callback did not run".into()))?
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let read = {
            let view = t.readback.get_mapped_range(..).map_err(|e| RenderError::Readback(e.to_string()))?;
            unpack(t, &view, frame);
            Ok(())
        };
        t.readback.unmap();
        read
    }
}

/// Copies the three padded planes of a mapped readback buffer into `frame`.
fn unpack(t: &Targets, data: &[u8], frame: &mut Frame) {
    let (w, h) = (t.width as usize, t.height as usize);
    let plane = t.plane_size() as usize;
    let rows = |k: usize| {
        data[k * plane..(k + 1) * plane]
            .chunks_exact(t.padded_row as usize)
            .take(h)
            .map(move |row| &row[..w * 4])
    };
    frame.width = t.width;
    frame.height = t.height;
    frame.rgb.clear();
    frame.mask.clear();
    frame.depth.clear();
    frame.rgb.reserve(w * h * 3);
    frame.mask.reserve(w * h);
    frame.depth.reserve(w * h);
    for row in rows(0) {
        frame.rgb.extend(row.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]));
    }
    let word = |p: &[u8]| [p[0], p[1], p[2], p[3]];
    for row in rows(1) {
        frame.mask.extend(row.chunks_exact(4).map(|p| u32::from_ne_bytes(word(p))));
    }
    for row in rows(2) {
        frame.depth.extend(row.chunks_exact(4).map(|p| f32::from_ne_bytes(word(p))));
    }
}

/// Picks the adapter on the backends `WGPU_BACKEND` names (all by default): a CPU (fallback)
/// adapter if there is one, else any.
fn request_adapter() -> Result<wgpu::Adapter, RenderError> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let request = |force_fallback_adapter| {
        let options = wgpu::RequestAdapterOptions { force_fallback_adapter, ..Default::default() };
        pollster::block_on(instance.request_adapter(&options))
    };
    request(true).or_else(|_| request(false)).map_err(|source| RenderError::NoAdapter { source })
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

fn check_size(device: &wgpu::Device, width: u32, height: u32) -> Result<(), RenderError> {
    let max = device.limits().max_texture_dimension_2d;
    if (1..=max).contains(&width) && (1..=max).contains(&height) {
        Ok(())
    } else {
        Err(RenderError::Size { width, height, max })
    }
}

/// Runs `f` inside validation and out-of-memory error scopes and turns a caught error into
/// [`RenderError::Gpu`] (wgpu reports these asynchronously rather than from the call itself).
fn scoped<T>(device: &wgpu::Device, stage: &'static str, f: impl FnOnce() -> T) -> Result<T, RenderError> {
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let out = f();
    // Scopes nest: pop the inner one first.
    let error = pollster::block_on(validation.pop()).or(pollster::block_on(oom.pop()));
    match error {
        Some(source) => Err(RenderError::Gpu { stage, source }),
        None => Ok(out),
    }
}

fn uniform_entry(binding: u32, dynamic: bool, size: usize) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: dynamic,
            min_binding_size: wgpu::BufferSize::new(size as u64),
        },
        count: None,
    }
}

fn create_draw_buffer(device: &wgpu::Device, capacity: usize) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("bas-sim draw uniforms"),
        size: capacity as u64 * DRAW_SLOT,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

fn create_bind_group(
    device: &wgpu::Device,
    layout: &wgpu::BindGroupLayout,
    frame_uniform: &wgpu::Buffer,
    draw_uniforms: &wgpu::Buffer,
) -> wgpu::BindGroup {
    device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("bas-sim uniforms"),
        layout,
        entries: &[
            wgpu::BindGroupEntry { binding: 0, resource: frame_uniform.as_entire_binding() },
            // A one-slot window; the dynamic offset picks the draw.
            wgpu::BindGroupEntry {
                binding: 1,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: draw_uniforms,
                    offset: 0,
                    size: wgpu::BufferSize::new(size_of::<DrawUniform>() as u64),
                }),
            },
        ],
    })
}

fn create_pipeline(device: &wgpu::Device, layout: &wgpu::BindGroupLayout) -> wgpu::RenderPipeline {
    let shader = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("bas-sim shader"),
        source: wgpu::ShaderSource::Wgsl(SHADER.into()),
    });
    let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
        label: Some("bas-sim layout"),
        bind_group_layouts: &[Some(layout)],
        immediate_size: 0,
    });
    let attributes = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x2];
    device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
        label: Some("bas-sim pipeline"),
        layout: Some(&pipeline_layout),
        vertex: wgpu::VertexState {
            module: &shader,
            entry_point: Some("vs_main"),
            compilation_options: Default::default(),
            buffers: &[Some(wgpu::VertexBufferLayout {
                array_stride: size_of::<Vertex>() as u64,
                step_mode: wgpu::VertexStepMode::Vertex,
                attributes: &attributes,
            })],
        },
        primitive: wgpu::PrimitiveState { cull_mode: Some(wgpu::Face::Back), ..Default::default() },
        depth_stencil: Some(wgpu::DepthStencilState {
            format: wgpu::TextureFormat::Depth32Float,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::Less),
            stencil: Default::default(),
            bias: Default::default(),
        }),
        multisample: wgpu::MultisampleState::default(),
        fragment: Some(wgpu::FragmentState {
            module: &shader,
            entry_point: Some("fs_main"),
            compilation_options: Default::default(),
            targets: &[
                Some(wgpu::ColorTargetState {
                    format: COLOR_FORMAT,
                    blend: Some(wgpu::BlendState::REPLACE),
                    write_mask: wgpu::ColorWrites::ALL,
                }),
                Some(ID_FORMAT.into()),
                Some(LINEAR_DEPTH_FORMAT.into()),
            ],
        }),
        multiview_mask: None,
        cache: None,
    })
}

// ---------------------------------------------------------------------------------------------
// Small vector math (the renderer needs only this, so no math crate)

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn normalize(a: [f32; 3]) -> [f32; 3] {
    let len = dot(a, a).sqrt();
    a.map(|c| c / len)
}

fn extend(a: [f32; 3], w: f32) -> [f32; 4] {
    [a[0], a[1], a[2], w]
}

fn mat_mul(a: &Mat4, b: &Mat4) -> Mat4 {
    std::array::from_fn(|c| mat_vec(a, b[c]))
}

fn mat_vec(m: &Mat4, v: [f32; 4]) -> [f32; 4] {
    std::array::from_fn(|r| (0..4).map(|c| m[c][r] * v[c]).sum())
}

/// Columns of the inverse transpose of the model's upper 3x3, up to a positive factor (the shader
/// normalises): for columns a, b, c it is [b x c, c x a, a x b] / det. Keeps normals perpendicular
/// under non-uniform scale.
fn normal_matrix(model: &Mat4) -> [[f32; 3]; 3] {
    let [a, b, c] = [0, 1, 2].map(|i| [model[i][0], model[i][1], model[i][2]]);
    let sign = dot(a, cross(b, c)).signum();
    [cross(b, c), cross(c, a), cross(a, b)].map(|col| col.map(|x| x * sign))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A renderer or a clear panic: tests must fail, not skip, without an adapter.
    fn renderer(width: u32, height: u32) -> Renderer {
        Renderer::new(width, height).unwrap_or_else(|e| panic!("{e}"))
    }

    fn translation(t: [f32; 3]) -> Mat4 {
        [[1., 0., 0., 0.], [0., 1., 0., 0.], [0., 0., 1., 0.], [t[0], t[1], t[2], 1.]]
    }

    fn rotation_z(angle: f32, t: [f32; 3]) -> Mat4 {
        let (s, c) = angle.sin_cos();
        [[c, s, 0., 0.], [-s, c, 0., 0.], [0., 0., 1., 0.], [t[0], t[1], t[2], 1.]]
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
                let [p0, p1, p2] = [0, 1, 2].map(|k| m.positions[tri[k] as usize]);
                let face = cross(sub(p1, p0), sub(p2, p0));
                assert!(dot(face, face) > 0.0, "{name}: degenerate triangle {tri:?}");
                // CCW-from-outside winding: the geometric normal agrees with the vertex normals.
                for &i in tri {
                    assert!(dot(face, m.normals[i as usize]) > 0.0, "{name}: triangle {tri:?} faces inwards");
                }
            }
        }
        let extent = |m: &Mesh, k: usize| m.positions.iter().map(|p| p[k].abs()).fold(0.0f32, f32::max);
        let cuboid = &meshes[0].1;
        assert_eq!((cuboid.positions.len(), cuboid.indices.len()), (24, 36));
        assert_eq!([0, 1, 2].map(|k| extent(cuboid, k)), [0.1, 0.2, 0.3]);
        assert!(
            (extent(&meshes[1].1, 0) - 0.05).abs() < 1e-6 && (extent(&meshes[1].1, 2) - 0.1).abs() < 1e-6
        );
        assert!(
            (extent(&meshes[2].1, 0) - 0.08).abs() < 1e-6 && (extent(&meshes[2].1, 2) - 0.025).abs() < 1e-6
        );
        let sphere = &meshes[3].1;
        assert!(sphere.positions.iter().all(|p| (dot(*p, *p).sqrt() - 0.04).abs() < 1e-6));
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
        assert!(top.view_proj(1.0).iter().flatten().all(|v| v.is_finite()));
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
            assert!((f.depth[i] - depth).abs() < 0.01, "id {id}: depth {} expected {depth}", f.depth[i]);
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
        let ids: std::collections::BTreeSet<u32> = frame.mask.iter().copied().filter(|&id| id != 0).collect();
        assert_eq!(ids.len(), 40);
        let bad = Draw { mesh: MeshId(99), ..draws[0] };
        assert!(matches!(
            r.render(&cam, &Lighting::default(), &[bad], [0.0; 3]),
            Err(RenderError::UnknownMesh(99))
        ));
    }
}
