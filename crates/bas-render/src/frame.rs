//! A rendered frame: RGB, object-id mask and metric depth, row 0 at the top.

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
    /// coordinates that [`Camera::project`](crate::camera::Camera::project) returns; `None` outside the image.
    pub fn index_of(&self, x: f32, y: f32) -> Option<usize> {
        let inside =
            (0.0..self.width as f32).contains(&x) && (0.0..self.height as f32).contains(&y);
        inside.then(|| y as usize * self.width as usize + x as usize)
    }
}
