//! Evaluation as the ArthroCut paper reports it: per-plane surface deviation (bidirectional
//! Chamfer distance between the executed and the planned cut-surface patches within the
//! resection window), episode success at a tolerance δ, SPL, and the per-method tables.
//!
//! This is the library layer over plain geometry: plans ([`PlannedPlane`]), blade poses in the
//! plan's CT frame and end-effector positions. Reading recorded episodes (`arthrocut eval`)
//! is not built yet; `docs/evaluation.md` gives every definition and what remains.
//!
//! ```
//! use arthrocut::eval::{chamfer, Sampling, PlaneFrame};
//! use arthrocut::ingest::case::{Bone, PlannedPlane};
//!
//! let plane = PlannedPlane {
//!     id: "tibial".into(),
//!     bone: Bone::Tibia,
//!     normal: [0.0, 0.0, 1.0],
//!     offset_mm: 0.0,
//!     resection_mm: 9.0,
//!     cut_depth_mm: 40.0,
//!     entry_mm: [0.0, 0.0, 0.0],
//!     cut_direction: [1.0, 0.0, 0.0],
//!     window: None,
//! };
//! let frame = PlaneFrame::of_plane(&plane).unwrap();
//! let planned = frame.planned_patch(&plane, &Sampling::default()).unwrap();
//! // The same patch 0.8 mm toward the resected side.
//! let lifted: Vec<_> = planned.iter().map(|p| p + frame.normal * 0.8).collect();
//! let d = chamfer(&planned, &lifted).unwrap();
//! assert!((d.mean_mm - 0.8).abs() < 1e-9);
//! ```
//!
//! [`PlannedPlane`]: crate::ingest::case::PlannedPlane

mod blade;
mod chamfer;
mod frame;
mod score;
mod table;

pub use blade::{BladeGeometry, CutFace, ExecutedSurface, executed_surface};
pub use chamfer::{Chamfer, KdTree, chamfer};
pub use frame::{
    DEFAULT_WINDOW_WIDTH_MM, PlaneFrame, Sampling, default_window, grid_in_polygon,
    point_in_polygon,
};
pub use score::{
    EpisodeScore, EvalConfig, PlaneExecution, PlaneScore, StandOff, SuccessCriterion,
    plane_reference_path, polyline_length_mm, score_episode, spl_term,
};
pub use table::{EpisodeRecord, MethodRow, PlaneCell, Table, mean_sd};

/// What can make an evaluation impossible (the inputs, not the cut, are at fault).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// A plane's normal or cut direction cannot span a frame.
    #[error("plane {plane}: {message}")]
    DegeneratePlane {
        /// Plane id.
        plane: String,
        /// What is wrong.
        message: String,
    },
    /// A plane's resection window is unusable.
    #[error("plane {plane}: {message}")]
    Window {
        /// Plane id.
        plane: String,
        /// What is wrong.
        message: String,
    },
    /// A configuration value (density, blade size, δ) is out of range.
    #[error("{0}")]
    Config(String),
}
