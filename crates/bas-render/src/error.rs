//! What went wrong while rendering, and at which step.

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
