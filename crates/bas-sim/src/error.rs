//! The error of bas-sim's composite operations (starting, stepping, rendering, recording and
//! scoring episodes). Each variant carries the lower layer's error or message unchanged, so what
//! it prints, and the causes under it, read exactly as that layer's own.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(transparent)]
    Task(#[from] crate::task::TaskError),
    /// A condition string that does not parse (the message of `Condition`'s `FromStr`).
    #[error("{0}")]
    Condition(String),
    /// The task lacks what the condition asks for (a break of that family, rewordings).
    #[error("task {task} has {missing}")]
    Missing { task: String, missing: String },
    /// A step's action has a NaN or infinite value (nothing moved).
    #[error("action[{index}] is {value}, expected a finite number")]
    NonFiniteAction { index: usize, value: f32 },
    #[error(transparent)]
    Render(#[from] bas_render::RenderError),
    #[error(transparent)]
    Image(#[from] bas_render::image::ImageError),
    #[error(transparent)]
    Record(#[from] bas_record::RecordError),
    #[error("creating {}", path.display())]
    CreateDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Io(#[from] std::io::Error),
}
