//! The vision part's error type: every variant names the file, field or value at fault, so the
//! CLI and the daemon can print it as is.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("detector model not found: looked at {}", .looked.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))]
    ModelNotFound { looked: Vec<PathBuf> },
    #[error("detector model {}: {message}", .path.display())]
    Model { path: PathBuf, message: String },
    #[error("anchors file {}: {message}", .path.display())]
    Anchors { path: PathBuf, message: String },
    #[error("image {}: {message}", .path.display())]
    Image { path: PathBuf, message: String },
    #[error("input image {width}x{height}: {message}")]
    InputSize {
        width: usize,
        height: usize,
        message: String,
    },
    #[error("preds tensor: {0}")]
    Preds(String),
    #[error("{0}")]
    Config(String),
    #[error("detector worker: {0}")]
    Worker(String),
}
