//! The probe view phi_sty(o) = M * o + (1 - M) * psi_bg(o)   (Eq. 5): a deterministic,
//! geometry-preserving appearance canonicalisation of an RGB u8 image. Pixels inside the task mask
//! M (arm, gripper, target, receptacle) come out bit for bit unchanged; the background is
//! canonicalised so that lighting, colour cast and texture stop driving the carrier.

use crate::error::{GateError, Result};
use serde::{Deserialize, Serialize};

/// The canonicaliser psi_bg. Defaults are documented with each field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Canonicalize {
    /// Gray-world white balance: per-channel gains that equalise the background's channel means
    /// (removes colour cast). Gains clamped to [0.5, 2].
    pub white_balance: bool,
    /// Target mean luminance of the background in [0, 1] (removes illumination bias); the gain is
    /// clamped to [0.5, 2]. 0.45 is a mid grey, darker than most tabletop renders.
    pub target_luma: f32,
    /// Guided filter (He et al. 2010), self-guided on luminance: window radius in pixels and
    /// regulariser eps (in `[0, 1]^2` units). Flattens texture, keeps edges of contrast
    /// >> sqrt(eps) (about 0.1 of full scale here).
    pub guided_radius: usize,
    pub guided_eps: f32,
    /// Fraction of chroma kept (desaturation toward the grey axis); 0 = fully grey.
    pub keep_color: f32,
}

impl Default for Canonicalize {
    fn default() -> Self {
        Self {
            white_balance: true,
            target_luma: 0.45,
            guided_radius: 4,
            guided_eps: 0.01,
            keep_color: 0.2,
        }
    }
}

/// psi_bg: how the background is attenuated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BackgroundAttenuation {
    /// The canonicaliser above (the project's default).
    Canonical(Canonicalize),
    /// The reference's attenuation: blend with ITU-R 601 luma at `keep_color` (0.20), then
    /// multiply by `darken` (0.72), truncating to u8 as Pillow and NumPy do.
    Reference { keep_color: f32, darken: f32 },
}

impl BackgroundAttenuation {
    pub fn reference() -> Self {
        BackgroundAttenuation::Reference { keep_color: 0.20, darken: 0.72 }
    }
}

impl Default for BackgroundAttenuation {
    fn default() -> Self {
        BackgroundAttenuation::Canonical(Canonicalize::default())
    }
}

/// Which pixels are the task (kept as they are).
#[derive(Clone, Copy, Debug)]
pub enum ProbeMask<'a> {
    /// Mask-free: the whole image is canonicalised.
    None,
    /// One byte per pixel, non-zero = keep.
    Binary(&'a [u8]),
    /// An object-id image (one id per pixel) and the ids to keep.
    Ids { ids: &'a [u32], keep: &'a [u32] },
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Probe {
    pub attenuation: BackgroundAttenuation,
}

impl Probe {
    pub fn new(attenuation: BackgroundAttenuation) -> Self {
        Self { attenuation }
    }

    pub fn apply(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        mask: ProbeMask<'_>,
    ) -> Result<Vec<u8>> {
        let mut out = vec![0u8; rgb.len()];
        self.apply_into(rgb, width, height, mask, &mut out)?;
        Ok(out)
    }

    /// Writes the probe view into `out` (e.g. a shared-memory loan); same size as `rgb`.
    pub fn apply_into(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        mask: ProbeMask<'_>,
        out: &mut [u8],
    ) -> Result<()> {
        let n = pixels(width, height)?;
        // n * 3 fits (pixels checks it), so the comparison cannot wrap into a small number.
        if rgb.len() != n * 3 {
            return Err(GateError::Shape {
                what: "RGB image".into(),
                expected: format!("{width} x {height} x 3 = {} bytes", n * 3),
                got: format!("{} bytes", rgb.len()),
            });
        }
        if out.len() != rgb.len() {
            return Err(GateError::Shape {
                what: "probe output buffer".into(),
                expected: format!("{} bytes", rgb.len()),
                got: format!("{} bytes", out.len()),
            });
        }
        let keep = mask_bits(mask, n)?;
        match &self.attenuation {
            BackgroundAttenuation::Reference { keep_color, darken } => {
                reference_attenuation(rgb, *keep_color, *darken, out)
            }
            BackgroundAttenuation::Canonical(c) => {
                canonicalize(rgb, width, height, keep.as_deref(), c, out)
            }
        }
        if let Some(keep) = keep {
            for (i, _) in keep.iter().enumerate().filter(|(_, k)| **k) {
                out[3 * i..3 * i + 3].copy_from_slice(&rgb[3 * i..3 * i + 3]);
            }
        }
        Ok(())
    }
}

/// Pixels of a `width` x `height` image, refusing sizes whose RGB buffer (x 3 bytes) or f32
/// working planes (x 4 bytes each) would overflow `usize`, and empty sizes. Every buffer the
/// probe allocates is a multiple of this, so callers compare the caller's buffer against it first.
pub fn pixels(width: usize, height: usize) -> Result<usize> {
    if width == 0 || height == 0 {
        return Err(GateError::Image(format!("size {width} x {height}: both sides must be >= 1")));
    }
    width
        .checked_mul(height)
        .filter(|n| n.checked_mul(3 * std::mem::size_of::<f32>()).is_some())
        .ok_or_else(|| {
            GateError::Image(format!(
                "size {width} x {height}: too many pixels (width x height x 12 bytes overflows)"
            ))
        })
}

fn mask_bits(mask: ProbeMask<'_>, n: usize) -> Result<Option<Vec<bool>>> {
    Ok(match mask {
        ProbeMask::None => None,
        ProbeMask::Binary(m) => {
            if m.len() != n {
                return Err(GateError::Shape {
                    what: "mask".into(),
                    expected: format!("{n} bytes (one per pixel)"),
                    got: format!("{} bytes", m.len()),
                });
            }
            Some(m.iter().map(|&v| v != 0).collect())
        }
        ProbeMask::Ids { ids, keep } => {
            if ids.len() != n {
                return Err(GateError::Shape {
                    what: "id image".into(),
                    expected: format!("{n} ids (one per pixel)"),
                    got: format!("{} ids", ids.len()),
                });
            }
            let mut sorted = keep.to_vec();
            sorted.sort_unstable();
            Some(ids.iter().map(|id| sorted.binary_search(id).is_ok()).collect())
        }
    })
}

/// Pillow's L conversion: (R*19595 + G*38470 + B*7471 + 0x8000) >> 16.
fn luma601(p: &[u8]) -> u8 {
    ((u32::from(p[0]) * 19595 + u32::from(p[1]) * 38470 + u32::from(p[2]) * 7471 + 0x8000) >> 16)
        as u8
}

/// out = T[L * 256 + c]: Image.blend(gray, colour, keep_color) truncated to u8, then
/// float32 * darken, clipped, truncated, for every (luma, channel value) pair.
fn reference_table(keep_color: f32, darken: f32) -> Vec<u8> {
    let mut t = vec![0u8; 256 * 256];
    for l in 0..256usize {
        for c in 0..256usize {
            let blended = (l as f32 + keep_color * (c as f32 - l as f32)) as u8;
            t[l * 256 + c] = (f32::from(blended) * darken).clamp(0.0, 255.0) as u8;
        }
    }
    t
}

fn reference_attenuation(rgb: &[u8], keep_color: f32, darken: f32, out: &mut [u8]) {
    static PRESET: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    let owned;
    let table: &[u8] = if (keep_color, darken) == (0.20, 0.72) {
        PRESET.get_or_init(|| reference_table(0.20, 0.72))
    } else {
        owned = reference_table(keep_color, darken);
        &owned
    };
    for (o, p) in out.chunks_exact_mut(3).zip(rgb.chunks_exact(3)) {
        let row = &table[usize::from(luma601(p)) * 256..][..256];
        o[0] = row[usize::from(p[0])];
        o[1] = row[usize::from(p[1])];
        o[2] = row[usize::from(p[2])];
    }
}

fn canonicalize(
    rgb: &[u8],
    width: usize,
    height: usize,
    keep: Option<&[bool]>,
    c: &Canonicalize,
    out: &mut [u8],
) {
    // Statistics of the background only: the task pixels are not what we canonicalise.
    let mut sum = [0u64; 3];
    let mut count = 0u64;
    for (i, p) in rgb.chunks_exact(3).enumerate() {
        if keep.is_none_or(|k| !k[i]) {
            sum[0] += u64::from(p[0]);
            sum[1] += u64::from(p[1]);
            sum[2] += u64::from(p[2]);
            count += 1;
        }
    }
    if count == 0 {
        out.copy_from_slice(rgb);
        return;
    }
    let mean = sum.map(|s| s as f64 / count as f64 / 255.0);
    let grey = (mean[0] + mean[1] + mean[2]) / 3.0;
    let wb: [f64; 3] = if c.white_balance {
        mean.map(|m| if m > 1e-6 { (grey / m).clamp(0.5, 2.0) } else { 1.0 })
    } else {
        [1.0; 3]
    };
    let luma_mean = 0.299 * mean[0] * wb[0] + 0.587 * mean[1] * wb[1] + 0.114 * mean[2] * wb[2];
    let gain =
        if luma_mean > 1e-6 { (f64::from(c.target_luma) / luma_mean).clamp(0.5, 2.0) } else { 1.0 };
    // Per-channel scale from u8 to the balanced, exposure-normalised [0, 1] range.
    let g = [0, 1, 2].map(|ch| (wb[ch] * gain / 255.0) as f32);
    let ly = [0.299 * g[0], 0.587 * g[1], 0.114 * g[2]];

    let luma: Vec<f32> = rgb
        .chunks_exact(3)
        .map(|p| ly[0] * f32::from(p[0]) + ly[1] * f32::from(p[1]) + ly[2] * f32::from(p[2]))
        .collect();
    let smooth = guided_filter_self(&luma, width, height, c.guided_radius, c.guided_eps);
    let k = c.keep_color;
    for ((o, p), (&y, &q)) in
        out.chunks_exact_mut(3).zip(rgb.chunks_exact(3)).zip(luma.iter().zip(&smooth))
    {
        for ch in 0..3 {
            // Smoothed luminance plus the kept fraction of chroma; `as u8` saturates.
            let v = q + k * (g[ch] * f32::from(p[ch]) - y);
            o[ch] = (v * 255.0 + 0.5) as u8;
        }
    }
}

/// Self-guided filter q = mean(a) I + mean(b), a = var / (var + eps), b = (1 - a) mean(I)
/// (He, Sun, Tang 2010, Alg. 1 with p = I).
fn guided_filter_self(img: &[f32], w: usize, h: usize, r: usize, eps: f32) -> Vec<f32> {
    if r == 0 {
        return img.to_vec();
    }
    let mut a: Vec<f32> = img.to_vec();
    let mut b: Vec<f32> = img.iter().map(|v| v * v).collect();
    box_mean_pair(&mut a, &mut b, w, h, r); // a = mean(I), b = mean(I^2)
    for (m, m2) in a.iter_mut().zip(b.iter_mut()) {
        let var = (*m2 - *m * *m).max(0.0);
        let ak = var / (var + eps);
        *m2 = (1.0 - ak) * *m;
        *m = ak;
    }
    box_mean_pair(&mut a, &mut b, w, h, r); // mean(a), mean(b)
    a.iter().zip(&b).zip(img).map(|((ma, mb), i)| ma * i + mb).collect()
}

/// In place: both images replaced by their mean over the (2r+1)^2 window clipped to the image.
/// Running sums, columns first (vectorises across the row), then rows (eight rows at a time, so
/// eight independent sums overlap instead of one long dependency chain). f32 is enough: values
/// are O(1), windows small, and the result is quantised to 1/255.
fn box_mean_pair(p: &mut [f32], q: &mut [f32], w: usize, h: usize, r: usize) {
    let inv_cols: Vec<f32> =
        (0..w).map(|x| 1.0 / ((x + r + 1).min(w) - x.saturating_sub(r)) as f32).collect();
    let mut acc = vec![0f32; w];
    for img in [p, q] {
        vertical_box(img, w, h, r, &mut acc);
        horizontal_box(img, w, r, &inv_cols);
    }
}

fn vertical_box(img: &mut [f32], w: usize, h: usize, r: usize, acc: &mut [f32]) {
    let src = img.to_vec();
    acc.iter_mut().for_each(|a| *a = 0.0);
    for row in src.chunks_exact(w).take(r.min(h - 1) + 1) {
        acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
    }
    for y in 0..h {
        let inv = 1.0 / ((y + r + 1).min(h) - y.saturating_sub(r)) as f32;
        img[y * w..(y + 1) * w].iter_mut().zip(acc.iter()).for_each(|(o, a)| *o = a * inv);
        if y + r + 1 < h {
            acc.iter_mut().zip(&src[(y + r + 1) * w..(y + r + 2) * w]).for_each(|(a, v)| *a += v);
        }
        if y >= r {
            acc.iter_mut().zip(&src[(y - r) * w..(y - r + 1) * w]).for_each(|(a, v)| *a -= v);
        }
    }
}

const LANES: usize = 8;

fn horizontal_box(img: &mut [f32], w: usize, r: usize, inv_cols: &[f32]) {
    let src = img.to_vec();
    let rows = img.len() / w;
    let mut y0 = 0;
    while y0 < rows {
        let n = LANES.min(rows - y0);
        let mut acc = [0f32; LANES];
        for (k, a) in acc.iter_mut().enumerate().take(n) {
            *a = src[(y0 + k) * w..(y0 + k) * w + (r + 1).min(w)].iter().sum();
        }
        for x in 0..w {
            for k in 0..n {
                let row = (y0 + k) * w;
                img[row + x] = acc[k] * inv_cols[x];
                if x + r + 1 < w {
                    acc[k] += src[row + x + r + 1];
                }
                if x >= r {
                    acc[k] -= src[row + x - r];
                }
            }
        }
        y0 += n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(w: usize, h: usize, f: impl Fn(usize, usize) -> [u8; 3]) -> Vec<u8> {
        let mut v = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                v.extend_from_slice(&f(x, y));
            }
        }
        v
    }

    #[test]
    fn sizes_whose_byte_count_wraps_are_refused_not_allocated() {
        // An adversarial request: width x height fits in 64 bits, x 3 wraps to 26,
        // the length of the image that came with it.
        let (w, h) = (2_007_567_422usize, 3_062_868_337usize);
        assert_eq!(w.wrapping_mul(h).wrapping_mul(3), 26);
        let img = [7u8; 26];
        for att in [BackgroundAttenuation::default(), BackgroundAttenuation::reference()] {
            let e = Probe::new(att).apply(&img, w, h, ProbeMask::None).unwrap_err().to_string();
            assert!(e.contains("too many pixels"), "{e}");
        }
        assert!(pixels(usize::MAX, 1).is_err());
        assert!(pixels(0, 5).is_err());
        assert_eq!(pixels(224, 224).unwrap(), 224 * 224);
    }

    #[test]
    fn masked_pixels_are_bit_exact_and_size_is_kept() {
        let (w, h) = (32, 24);
        let img = image(w, h, |x, y| [(x * 7) as u8, (y * 9) as u8, ((x + y) * 3) as u8]);
        let mask: Vec<u8> = (0..w * h).map(|i| u8::from(i % 5 == 0)).collect();
        for att in [BackgroundAttenuation::default(), BackgroundAttenuation::reference()] {
            let out = Probe::new(att).apply(&img, w, h, ProbeMask::Binary(&mask)).unwrap();
            assert_eq!(out.len(), img.len());
            for i in (0..w * h).filter(|i| i % 5 == 0) {
                assert_eq!(&out[3 * i..3 * i + 3], &img[3 * i..3 * i + 3]);
            }
            assert_ne!(out, img, "the background must change");
        }
    }

    #[test]
    fn id_mask_keeps_listed_ids() {
        let (w, h) = (8, 8);
        let img = image(w, h, |x, _| [200, (x * 20) as u8, 10]);
        let ids: Vec<u32> = (0..64).map(|i| (i % 4) as u32).collect();
        let out = Probe::default()
            .apply(&img, w, h, ProbeMask::Ids { ids: &ids, keep: &[3, 1] })
            .unwrap();
        for i in 0..64 {
            let kept = out[3 * i..3 * i + 3] == img[3 * i..3 * i + 3];
            if ids[i] == 1 || ids[i] == 3 {
                assert!(kept);
            }
        }
        assert!(
            (0..64)
                .filter(|i| ids[*i] == 0)
                .any(|i| out[3 * i..3 * i + 3] != img[3 * i..3 * i + 3])
        );
    }

    #[test]
    fn reference_attenuation_matches_pillow_arithmetic() {
        // (R, G, B) = (200, 100, 50): L = (200*19595 + 100*38470 + 50*7471 + 32768) >> 16 = 124.
        // Blend 0.2: R = trunc(124 + 0.2*76) = 139, G = trunc(124 - 4.8) = 119, B = trunc(124 - 14.8) = 109.
        // x0.72 truncated: 100, 85, 78.
        let out = Probe::new(BackgroundAttenuation::reference())
            .apply(&[200, 100, 50], 1, 1, ProbeMask::None)
            .unwrap();
        assert_eq!(out, [100, 85, 78]);
    }

    #[test]
    fn canonicalizer_removes_colour_cast_and_illumination() {
        let (w, h) = (48, 48);
        let scene = |x: usize, y: usize| -> [f32; 3] {
            let v = if (x / 12 + y / 12).is_multiple_of(2) { 0.7 } else { 0.3 };
            [v, v * 0.9, v * 0.8]
        };
        let render = |tint: [f32; 3], light: f32| {
            image(w, h, |x, y| {
                let s = scene(x, y);
                [0, 1, 2].map(|c| (s[c] * tint[c] * light * 255.0).clamp(0.0, 255.0) as u8)
            })
        };
        let a = render([1.0, 1.0, 1.0], 1.0);
        let b = render([1.2, 0.9, 0.7], 0.6); // warm, dim light
        let p = Probe::default();
        let pa = p.apply(&a, w, h, ProbeMask::None).unwrap();
        let pb = p.apply(&b, w, h, ProbeMask::None).unwrap();
        let dist = |u: &[u8], v: &[u8]| {
            u.iter().zip(v).map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs()).sum::<f64>()
                / u.len() as f64
        };
        assert!(
            dist(&pa, &pb) < 0.25 * dist(&a, &b),
            "probe gap {} vs raw gap {}",
            dist(&pa, &pb),
            dist(&a, &b)
        );
        // Deterministic.
        assert_eq!(pa, p.apply(&a, w, h, ProbeMask::None).unwrap());
    }

    #[test]
    fn guided_filter_flattens_texture_keeps_edges() {
        let (w, h) = (40, 20);
        // Left half dark, right half bright, plus fine +-0.02 texture.
        let img: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                (if x < w / 2 { 0.2 } else { 0.8 }) + if (x + y) % 2 == 0 { 0.02 } else { -0.02 }
            })
            .collect();
        let q = guided_filter_self(&img, w, h, 3, 0.01);
        let row = &q[10 * w..11 * w];
        assert!((row[5] - row[6]).abs() < 0.01, "texture flattened: {} vs {}", row[5], row[6]);
        assert!(row[w / 2 + 1] - row[w / 2 - 2] > 0.5, "edge kept");
    }

    #[test]
    fn box_mean_matches_brute_force() {
        let (w, h, r) = (13, 9, 2);
        let img: Vec<f32> = (0..w * h).map(|i| ((i * 37) % 11) as f32 / 11.0).collect();
        let mut got = img.clone();
        let mut other = img.clone();
        box_mean_pair(&mut got, &mut other, w, h, r);
        assert_eq!(got, other);
        for y in 0..h {
            for x in 0..w {
                let (mut s, mut n) = (0f32, 0);
                for yy in y.saturating_sub(r)..(y + r + 1).min(h) {
                    for xx in x.saturating_sub(r)..(x + r + 1).min(w) {
                        s += img[yy * w + xx];
                        n += 1;
                    }
                }
                assert!((got[y * w + x] - s / n as f32).abs() < 1e-5, "({x}, {y})");
            }
        }
    }

    #[test]
    fn bad_inputs_are_named() {
        let p = Probe::default();
        assert!(
            p.apply(&[0; 10], 2, 2, ProbeMask::None)
                .unwrap_err()
                .to_string()
                .contains("2 x 2 x 3 = 12 bytes")
        );
        assert!(
            p.apply(&[0; 12], 2, 2, ProbeMask::Binary(&[1; 3]))
                .unwrap_err()
                .to_string()
                .contains("mask")
        );
        assert!(
            p.apply(&[0; 12], 2, 2, ProbeMask::Ids { ids: &[1; 5], keep: &[1] })
                .unwrap_err()
                .to_string()
                .contains("id image")
        );
        assert!(p.apply(&[], 0, 2, ProbeMask::None).is_err());
    }
}
