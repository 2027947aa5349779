//! Still images of episodes: one state written as PNGs with a JSON description of the episode,
//! and the contact sheet of every intervention family.

use crate::SimError;
use crate::episode::Episode;
use crate::intervention::{Condition, Preserving};
use crate::task::{BreakFamily, Task, find};
use crate::view::{CameraName, View};
use bas_render::image::{colourise_mask, contact_sheet, write_frame_pngs, write_png_rgb};
use serde_json::{Value, json};
use std::path::Path;

/// Depth shown in `depth.png`: white at this distance and nearer, m.
pub const DEPTH_NEAR: f32 = 0.2;
/// Dark grey at this distance and farther, m.
pub const DEPTH_FAR: f32 = 2.0;

/// Renders `ep` from `camera` and writes `rgb.png`, `mask.png` (colourised object ids) and
/// `depth.png` into `dir`, creating it. Returns the episode's description (info.json): task,
/// seed, what the condition applied, the placements, the objects' mask ids, the step and the
/// graphics adapter.
pub fn write(
    ep: &Episode,
    view: &mut View,
    camera: CameraName,
    dir: &Path,
) -> Result<Value, SimError> {
    let f = view.render(ep, camera)?;
    std::fs::create_dir_all(dir)
        .map_err(|source| SimError::CreateDir { path: dir.into(), source })?;
    write_frame_pngs(dir, &f, DEPTH_NEAR, DEPTH_FAR)?;
    let objects: Vec<_> = ep
        .scene
        .objects
        .iter()
        .map(|o| json!({"id": o.id, "name": o.name, "kind": o.spec.kind}))
        .collect();
    Ok(json!({"task": ep.task.name, "seed": ep.seed, "applied": ep.applied, "placed": ep.placed,
        "objects": objects, "step": ep.steps, "adapter": view.adapter_info()}))
}

/// The sheet's scenes: a LIBERO-Object and a LIBERO-Spatial one (clean, every visual preserving
/// family, their breaks) and the drawer scene (clean and its executability break only).
pub const SHEET_TASKS: [&str; 3] =
    ["object_milk", "spatial_bowl_next_to_ramekin_on_plate", "family_executability_drawer"];
/// Tiles per row of the sheet.
pub const SHEET_COLUMNS: usize = 8;
/// White pixels around and between tiles.
pub const SHEET_PAD: u32 = 4;

/// A contact sheet of intervention tiles and its legend, one entry per tile in order.
pub struct Sheet {
    pub rgb: Vec<u8>,
    pub width: u32,
    pub height: u32,
    /// `{task, condition, instruction, changes}` per tile (a break is shown with its instruction
    /// here, not in pixels).
    pub legend: Vec<Value>,
}

impl Sheet {
    /// Every intervention family on the [`SHEET_TASKS`] scenes, seed `seed`, tiles of
    /// `size` x `size` from the agent camera. The executability break's tile is followed by its
    /// object-id mask.
    pub fn interventions(all: &[Task], size: u32, seed: u64) -> Result<Sheet, SimError> {
        let mut view = View::new(size, size)?;
        let mut tiles: Vec<Vec<u8>> = Vec::new();
        let mut legend = Vec::new();
        for name in SHEET_TASKS {
            let t = find(all, name)?;
            let mut conditions = vec![Condition::Clean];
            if name != "family_executability_drawer" {
                let visual = Preserving::ALL.iter().filter(|p| p.is_visual());
                conditions.extend(visual.map(|&p| Condition::Preserve(p)));
            }
            conditions.extend(t.breaks.iter().map(|b| Condition::Break(Some(b.family))));
            for c in conditions {
                let (ep, _) = Episode::reset(t, c, seed)?;
                let f = view.render(&ep, CameraName::Agent)?;
                legend.push(json!({"task": name, "condition": c.to_string(),
                    "instruction": ep.instruction(), "changes": ep.applied.changes}));
                tiles.push(f.rgb);
                if matches!(c, Condition::Break(Some(BreakFamily::Executability))) {
                    legend.push(json!({"task": name, "condition": "mask", "instruction": "",
                        "changes": ["object-id mask of the tile before"]}));
                    tiles.push(colourise_mask(&f.mask));
                }
            }
        }
        let refs: Vec<(&[u8], u32, u32)> =
            tiles.iter().map(|t| (t.as_slice(), size, size)).collect();
        let (rgb, width, height) = contact_sheet(&refs, SHEET_COLUMNS, SHEET_PAD);
        Ok(Sheet { rgb, width, height, legend })
    }

    /// Number of tiles.
    pub fn tiles(&self) -> usize {
        self.legend.len()
    }

    /// Writes the sheet as an RGB PNG, creating the folder it goes in.
    pub fn write_png(&self, path: &Path) -> Result<(), SimError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        Ok(write_png_rgb(path, self.width, self.height, &self.rgb)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::load_dir;

    #[test]
    fn the_sheet_has_a_tile_per_family_and_a_legend_per_tile() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/tasks");
        let all = load_dir(&dir).unwrap();
        let size = 16;
        let sheet = Sheet::interventions(&all, size, 7).unwrap();
        let visual = Preserving::ALL.iter().filter(|p| p.is_visual()).count();
        let breaks = |n: &str| find(&all, n).unwrap().breaks.len();
        let n = 2 * (1 + visual)
            + breaks("object_milk")
            + breaks("spatial_bowl_next_to_ramekin_on_plate")
            + 1
            + breaks("family_executability_drawer")
            + 1;
        assert_eq!(sheet.tiles(), n);
        let cond = |i: usize| sheet.legend[i]["condition"].as_str().unwrap().to_string();
        assert_eq!(
            (cond(0), sheet.legend[0]["task"].as_str()),
            ("clean".into(), Some("object_milk"))
        );
        assert_eq!(cond(n - 2), "break:executability");
        assert_eq!(cond(n - 1), "mask", "the mask follows the executability break");
        let rows = n.div_ceil(SHEET_COLUMNS) as u32;
        let cols = SHEET_COLUMNS as u32;
        assert_eq!(sheet.width, cols * size + (cols + 1) * SHEET_PAD);
        assert_eq!(sheet.height, rows * size + (rows + 1) * SHEET_PAD);
        assert_eq!(sheet.rgb.len(), (sheet.width * sheet.height * 3) as usize);
        // The first tile is the clean render, pixel for pixel.
        let (ep, _) =
            Episode::reset(find(&all, "object_milk").unwrap(), Condition::Clean, 7).unwrap();
        let clean = View::new(size, size).unwrap().render(&ep, CameraName::Agent).unwrap().rgb;
        let p = SHEET_PAD as usize;
        for y in 0..size as usize {
            let start = ((p + y) * sheet.width as usize + p) * 3;
            let row = &clean[y * size as usize * 3..(y + 1) * size as usize * 3];
            assert_eq!(&sheet.rgb[start..start + row.len()], row, "row {y}");
        }
    }
}
