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
