//! PNG output and small CPU image helpers for the renderer's frames: mask colouring, depth to grey,
//! contact sheets. Images are 8-bit, row-major, row 0 at the top; RGB is 3 bytes per pixel.

use crate::Frame;
use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::{Path, PathBuf};

/// An image file could not be written or read; every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: PNG encoding failed: {source}")]
    Encode { path: PathBuf, source: png::EncodingError },
    #[error("{path}: PNG decoding failed: {source}")]
    Decode { path: PathBuf, source: png::DecodingError },
    #[error(
        "{path}: {len} bytes of pixel data for a {width}x{height} image with {channels} channel(s)"
    )]
    Size { path: PathBuf, len: usize, width: u32, height: u32, channels: usize },
    #[error("{path}: unsupported PNG colour type {color:?}")]
    Unsupported { path: PathBuf, color: png::ColorType },
}

/// Writes an 8-bit RGB PNG (`data.len() == w * h * 3`).
pub fn write_png_rgb(
    path: impl AsRef<Path>,
    w: u32,
    h: u32,
    data: &[u8],
) -> Result<(), ImageError> {
    write_png(path.as_ref(), w, h, data, png::ColorType::Rgb, 3)
}

/// Writes an 8-bit greyscale PNG (`data.len() == w * h`).
pub fn write_png_gray(
    path: impl AsRef<Path>,
    w: u32,
    h: u32,
    data: &[u8],
) -> Result<(), ImageError> {
    write_png(path.as_ref(), w, h, data, png::ColorType::Grayscale, 1)
}

fn write_png(
    path: &Path,
    w: u32,
    h: u32,
    data: &[u8],
    color: png::ColorType,
    channels: usize,
) -> Result<(), ImageError> {
    let file = File::create(path).map_err(|source| ImageError::Io { path: path.into(), source })?;
    encode(path, BufWriter::new(file), w, h, data, color, channels)
}

/// An 8-bit RGB PNG in memory (for recordings).
pub fn encode_png_rgb(w: u32, h: u32, data: &[u8]) -> Result<Vec<u8>, ImageError> {
    let mut out = Vec::new();
    encode(Path::new("<in-memory PNG>"), &mut out, w, h, data, png::ColorType::Rgb, 3)?;
    Ok(out)
}

fn encode(
    path: &Path,
    sink: impl std::io::Write,
    w: u32,
    h: u32,
    data: &[u8],
    color: png::ColorType,
    channels: usize,
) -> Result<(), ImageError> {
    if data.len() != w as usize * h as usize * channels {
        return Err(ImageError::Size {
            path: path.into(),
            len: data.len(),
            width: w,
            height: h,
            channels,
        });
    }
    let encode = |source| ImageError::Encode { path: path.into(), source };
    let mut encoder = png::Encoder::new(sink, w, h);
    encoder.set_color(color);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header().map_err(encode)?;
    writer.write_image_data(data).map_err(encode)?;
    // `finish` flushes the last chunk and reports its I/O error instead of losing it on drop.
    writer.finish().map_err(encode)
}

/// Writes a frame as three PNGs in `dir` (which must exist): `rgb.png`, `mask.png` (the ids
/// coloured by [`colourise_mask`]) and `depth.png` ([`depth_to_gray`] from `near` to `far`).
pub fn write_frame_pngs(dir: &Path, f: &Frame, near: f32, far: f32) -> Result<(), ImageError> {
    write_png_rgb(dir.join("rgb.png"), f.width, f.height, &f.rgb)?;
    write_png_rgb(dir.join("mask.png"), f.width, f.height, &colourise_mask(&f.mask))?;
    let depth = depth_to_gray(&f.depth, near, far);
    write_png_gray(dir.join("depth.png"), f.width, f.height, &depth)
}

/// Reads a PNG as 8-bit RGB: palettes and 16-bit samples are expanded or stripped, grey is
/// replicated to three channels, alpha is dropped. Returns `(rgb, width, height)`.
pub fn read_png_rgb(path: impl AsRef<Path>) -> Result<(Vec<u8>, u32, u32), ImageError> {
    let path = path.as_ref();
    let decode = |source| ImageError::Decode { path: path.into(), source };
    let file = File::open(path).map_err(|source| ImageError::Io { path: path.into(), source })?;
    let mut decoder = png::Decoder::new(BufReader::new(file));
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info().map_err(decode)?;
    let (w, h) = (reader.info().width, reader.info().height);
    let (color, _) = reader.output_color_type();
    let mut buf = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let info = reader.next_frame(&mut buf).map_err(decode)?;
    buf.truncate(info.buffer_size());
    let rgb = match color {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => {
            buf.chunks_exact(2).flat_map(|p| [p[0], p[0], p[0]]).collect()
        }
        // EXPAND turns palettes into RGB(A), so Indexed cannot reach here from a valid file.
        png::ColorType::Indexed => {
            return Err(ImageError::Unsupported { path: path.into(), color });
        }
    };
    Ok((rgb, w, h))
}

/// Colours an object-id mask for viewing: black for 0 (background), and for every other id a fixed,
/// saturated colour (golden-ratio hue steps, so consecutive ids differ strongly). RGB, 3 bytes per pixel.
pub fn colourise_mask(mask: &[u32]) -> Vec<u8> {
    mask.iter().flat_map(|&id| id_colour(id)).collect()
}

fn id_colour(id: u32) -> [u8; 3] {
    if id == 0 {
        return [0, 0, 0];
    }
    // Hue walks by the golden ratio; saturation and value cycle on slower periods so ids whose hues
    // nearly coincide still differ in brightness. Value stays >= 0.55, never near black.
    let hue = (id as f64 * 0.618_033_988_749_895).fract() * 6.0;
    let sat = [0.9, 0.6, 0.75][(id / 7 % 3) as usize];
    let val = [1.0, 0.7, 0.85, 0.55][(id / 3 % 4) as usize];
    let c = val * sat;
    let x = c * (1.0 - (hue % 2.0 - 1.0).abs());
    let m = val - c;
    let (r, g, b) = match hue as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    [r, g, b].map(|v| ((v + m) * 255.0).round() as u8)
}

/// Greyscale view of a metric depth image: `near` (and nearer) is white, `far` (and farther) dark
/// grey (32), non-finite values (the renderer's background) black, linear in between.
pub fn depth_to_gray(depth: &[f32], near: f32, far: f32) -> Vec<u8> {
    let span = (far - near).max(f32::EPSILON);
    depth
        .iter()
        .map(|&d| {
            if !d.is_finite() {
                return 0;
            }
            let t = ((d - near) / span).clamp(0.0, 1.0);
            (255.0 - t * (255.0 - 32.0)).round() as u8
        })
        .collect()
}

/// Lays RGB tiles `(rgb, width, height)` out row by row on a grid of `columns` columns (at least 1)
/// with `pad` white pixels around and between them. Every cell is as large as the largest tile; a
/// smaller tile sits in its cell's top-left corner on white. Returns `(rgb, width, height)`; no tiles
/// gives an empty image.
///
/// # Panics
/// If a tile's data is not `width * height * 3` bytes.
pub fn contact_sheet(tiles: &[(&[u8], u32, u32)], columns: usize, pad: u32) -> (Vec<u8>, u32, u32) {
    if tiles.is_empty() {
        return (Vec::new(), 0, 0);
    }
    let cols = columns.clamp(1, tiles.len());
    let rows = tiles.len().div_ceil(cols);
    let cell_w = tiles.iter().map(|t| t.1).max().unwrap_or(0) as usize;
    let cell_h = tiles.iter().map(|t| t.2).max().unwrap_or(0) as usize;
    let pad = pad as usize;
    let width = cols * cell_w + (cols + 1) * pad;
    let height = rows * cell_h + (rows + 1) * pad;
    let mut out = vec![255u8; width * height * 3];
    for (i, &(rgb, w, h)) in tiles.iter().enumerate() {
        let (w, h) = (w as usize, h as usize);
        assert_eq!(rgb.len(), w * h * 3, "contact_sheet: tile {i} is not {w}x{h} RGB");
        let x0 = pad + (i % cols) * (cell_w + pad);
        let y0 = pad + (i / cols) * (cell_h + pad);
        for (y, row) in rgb.chunks_exact(w * 3).enumerate() {
            let start = ((y0 + y) * width + x0) * 3;
            out[start..start + w * 3].copy_from_slice(row);
        }
    }
    (out, width as u32, height as u32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    fn temp_path(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("bas-sim-image-{}-{name}", std::process::id()))
    }

    #[test]
    fn rgb_png_round_trips() {
        let (w, h) = (5u32, 3u32);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 17 % 256) as u8).collect();
        let path = temp_path("rgb.png");
        write_png_rgb(&path, w, h, &rgb).unwrap();
        let back = read_png_rgb(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!(back, (rgb, w, h));
    }

    #[test]
    fn gray_png_reads_back_as_replicated_rgb() {
        let gray = [0u8, 64, 128, 255];
        let path = temp_path("gray.png");
        write_png_gray(&path, 2, 2, &gray).unwrap();
        let (rgb, w, h) = read_png_rgb(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        assert_eq!((w, h), (2, 2));
        let expected: Vec<u8> = gray.iter().flat_map(|&g| [g, g, g]).collect();
        assert_eq!(rgb, expected);
    }

    #[test]
    fn errors_name_the_path() {
        let path = temp_path("short.png");
        let err = write_png_rgb(&path, 4, 4, &[0; 5]).unwrap_err();
        assert!(matches!(err, ImageError::Size { .. }));
        assert!(err.to_string().contains("short.png"), "{err}");
        let missing = temp_path("missing-dir").join("x.png");
        let err = read_png_rgb(&missing).unwrap_err();
        assert!(matches!(err, ImageError::Io { .. }));
        assert!(err.to_string().contains("x.png"), "{err}");
    }

    #[test]
    fn a_frame_is_written_as_rgb_mask_and_depth_pngs() {
        let dir = temp_path("frame");
        std::fs::create_dir_all(&dir).unwrap();
        let f = Frame {
            width: 3,
            height: 1,
            rgb: vec![10, 20, 30, 40, 50, 60, 70, 80, 90],
            mask: vec![0, 7, 2],
            depth: vec![f32::INFINITY, 0.5, 3.0],
        };
        write_frame_pngs(&dir, &f, 0.5, 3.0).unwrap();
        let read = |name: &str| read_png_rgb(dir.join(name)).unwrap();
        assert_eq!(read("rgb.png"), (f.rgb.clone(), 3, 1));
        assert_eq!(read("mask.png"), (colourise_mask(&f.mask), 3, 1));
        let grey: Vec<u8> = [0u8, 255, 32].iter().flat_map(|&g| [g, g, g]).collect();
        assert_eq!(read("depth.png"), (grey, 3, 1), "near white, far dark, background black");
        std::fs::remove_dir_all(&dir).unwrap();
        let err = write_frame_pngs(&dir, &f, 0.5, 3.0).unwrap_err();
        assert!(err.to_string().contains("rgb.png"), "{err}");
    }

    #[test]
    fn mask_colours_are_fixed_distinct_and_black_only_for_background() {
        let ids: Vec<u32> = (0..=256).collect();
        let rgb = colourise_mask(&ids);
        assert_eq!(rgb.len(), ids.len() * 3);
        assert_eq!(&rgb[..3], &[0, 0, 0]);
        let colours: Vec<&[u8]> = rgb.chunks_exact(3).skip(1).collect();
        assert!(colours.iter().all(|c| c.iter().any(|&v| v >= 100)), "an id colour is too dark");
        let distinct: HashSet<&[u8]> = colours.iter().copied().collect();
        assert_eq!(distinct.len(), colours.len(), "two ids share a colour");
        assert_eq!(colourise_mask(&ids), rgb, "not deterministic");
    }

    #[test]
    fn depth_maps_near_white_far_dark_background_black() {
        let g = depth_to_gray(&[0.5, 1.0, 2.0, 3.0, 9.0, f32::INFINITY, f32::NAN], 1.0, 3.0);
        assert_eq!(g[0], 255);
        assert_eq!(g[1], 255);
        assert!(g[2] < 255 && g[2] > 32);
        assert_eq!(g[3], 32);
        assert_eq!(g[4], 32);
        assert_eq!(&g[5..], &[0, 0]);
    }

    #[test]
    fn contact_sheet_places_tiles_on_a_padded_grid() {
        let red = [255u8, 0, 0].repeat(4 * 2); // 4x2
        let blue = [0u8, 0, 255].repeat(2 * 3); // 2x3
        let green = [0u8, 255, 0];
        let tiles: [(&[u8], u32, u32); 3] = [(&red, 4, 2), (&blue, 2, 3), (&green, 1, 1)];
        let (img, w, h) = contact_sheet(&tiles, 2, 1);
        // Cells are 4x3; 2 columns, 2 rows, 1 px padding around and between.
        assert_eq!((w, h), (2 * 4 + 3, 2 * 3 + 3));
        assert_eq!(img.len(), (w * h * 3) as usize);
        let px = |x: u32, y: u32| {
            let i = ((y * w + x) * 3) as usize;
            [img[i], img[i + 1], img[i + 2]]
        };
        assert_eq!(px(0, 0), [255, 255, 255]);
        assert_eq!(px(1, 1), [255, 0, 0]);
        assert_eq!(px(4, 2), [255, 0, 0]);
        assert_eq!(px(1, 3), [255, 255, 255]); // below the shorter red tile, inside its cell
        assert_eq!(px(6, 1), [0, 0, 255]);
        assert_eq!(px(7, 3), [0, 0, 255]);
        assert_eq!(px(8, 1), [255, 255, 255]); // right of the narrower blue tile
        assert_eq!(px(1, 5), [0, 255, 0]);
        assert_eq!(px(6, 5), [255, 255, 255]); // empty fourth cell
        assert_eq!(contact_sheet(&[], 3, 2), (Vec::new(), 0, 0));
        // More columns than tiles: the sheet is only as wide as the tiles.
        assert_eq!(contact_sheet(&tiles[..1], 5, 0).1, 4);
    }
}
