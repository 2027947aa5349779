//! The offscreen renderer: device, pipeline, reusable targets and uniform slots, one pass per
//! frame and one readback.

use crate::uniforms::{DrawUniform, FrameUniform, Vertex};
use crate::{Camera, Draw, Frame, Lighting, Mesh, MeshId, RenderError};
use glam::Vec3;
use std::sync::{Arc, mpsc};
use wgpu::util::DeviceExt;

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
            let bind_group_layout =
                device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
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
                bind_group: create_bind_group(
                    &device,
                    &bind_group_layout,
                    &frame_uniform,
                    &draw_uniforms,
                ),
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
        self.targets = scoped(&self.device, "resizing the targets", || {
            Targets::new(&self.device, width, height)
        })?;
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
            .map(|i| Vertex {
                position: mesh.positions[i],
                normal: mesh.normals[i],
                uv: mesh.uvs[i],
            })
            .collect();
        let buffer = |label, contents, usage| {
            self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents,
                usage,
            })
        };
        self.meshes.push(GpuMesh {
            vertices: buffer(
                "bas-sim vertices",
                bytemuck::cast_slice(&vertices),
                wgpu::BufferUsages::VERTEX,
            ),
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
        let direction = Vec3::from(lighting.direction);
        let to_light = -(direction / direction.length());
        let uniform = FrameUniform {
            view_proj: camera.view_proj(w as f32 / h as f32).to_cols_array_2d(),
            eye: Vec3::from(camera.eye).extend(1.0).to_array(),
            forward: forward.extend(0.0).to_array(),
            to_light: to_light.extend(0.0).to_array(),
            light: Vec3::from(light).extend(0.0).to_array(),
            ambient: Vec3::from(lighting.ambient).extend(0.0).to_array(),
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
                let group = create_bind_group(
                    device,
                    &self.bind_group_layout,
                    &self.frame_uniform,
                    &buffer,
                );
                (buffer, group)
            })?;
            (self.draw_uniforms, self.bind_group, self.draw_capacity) = (buffer, group, capacity);
        }
        self.draw_bytes.clear();
        self.draw_bytes.resize(draws.len() * DRAW_SLOT as usize, 0);
        for (slot, d) in self.draw_bytes.chunks_exact_mut(DRAW_SLOT as usize).zip(draws) {
            slot[..size_of::<DrawUniform>()]
                .copy_from_slice(bytemuck::bytes_of(&DrawUniform::new(d)));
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
        let mut encoder = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("bas-sim frame"),
        });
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
        self.device
            .poll(wgpu::PollType::Wait { submission_index: Some(submission), timeout: None })?;
        rx.try_recv()
            .map_err(|_| RenderError::Readback("the map callback did not run".into()))?
            .map_err(|e| RenderError::Readback(e.to_string()))?;
        let read = {
            let view = t
                .readback
                .get_mapped_range(..)
                .map_err(|e| RenderError::Readback(e.to_string()))?;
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
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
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
fn scoped<T>(
    device: &wgpu::Device,
    stage: &'static str,
    f: impl FnOnce() -> T,
) -> Result<T, RenderError> {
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
        source: wgpu::ShaderSource::Wgsl(include_str!("shader.wgsl").into()),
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
