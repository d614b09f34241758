//! Configuration: typed sections (`types`), loading with line-numbered errors (daemon author).

mod types;
pub use types::*;
