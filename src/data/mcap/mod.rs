//! Driving samples in MCAP: the topic layout (docs/data.md#mcap-layout), a chunked zstd
//! writer with summary and indexes, and a streaming reader that also reads other tools'
//! foxglove layouts (nuScenes-to-MCAP style camera topics with poses from `/tf` or `/pose`).
mod assemble;
mod codec;
mod file;
mod msgs;
mod options;
mod poses;
mod reader;
mod source;
mod viz;
mod writer;

pub use codec::ImageFormat;
pub use file::camera_name;
pub use msgs::{
    EgoStateMsg, ExtrinsicsMsg, GeometryMsg, PoseMsg, RaterMsg, RatersMsg, TrajectoryMsg,
};
pub use options::{PoseFrame, ReadOptions, ReadReport, TopicStats};
pub use reader::{mcap_files, open_samples, SampleStream};
pub use viz::{agent_height, colorize_mask, MASK_PALETTE};
pub(crate) use viz::{pose3, poses_in_frame, proposals_update};
pub(crate) use writer::{mcap_options, proto_schema, timestamp};
pub use writer::{Compression, SampleWriter, WriterOptions};

/// Topic names of the ntr layout.
pub mod topic {
    /// `ntr.EgoState` (JSON): scene, rig camera names, world pose, velocity, acceleration, command.
    pub const EGO_STATE: &str = "/ego/state";
    /// `foxglove.PoseInFrame`: world pose of the ego (for Foxglove and other tools).
    pub const EGO_POSE: &str = "/ego/pose";
    /// `foxglove.FrameTransforms`: world -> ego and ego -> cam_<name>.
    pub const TF: &str = "/tf";
    /// `ntr.Trajectory` (JSON).
    pub const EXPERT: &str = "/plan/expert";
    /// `ntr.RaterTrajectories` (JSON).
    pub const RATERS: &str = "/plan/raters";
    /// `ntr.SceneGeometry` (JSON).
    pub const GEOMETRY: &str = "/scene/geometry";
    /// `foxglove.PosesInFrame` (frame `ego`): the expert trajectory, for Foxglove.
    pub const EXPERT_POSES: &str = "/plan/expert/poses";
    /// `foxglove.SceneUpdate` (frame `ego`): the scene geometry, for Foxglove's 3D panel.
    pub const SCENE: &str = "/scene/update";
    /// `foxglove.PosesInFrame` (frame `ego`) of rater `k` (the order of `/plan/raters`).
    pub fn rater_poses(k: usize) -> String {
        format!("/plan/raters/{k}/poses")
    }
    /// Per-camera topic suffixes, see [`camera`].
    pub const IMAGE: &str = "/image";
    pub const CALIBRATION: &str = "/calibration";
    pub const EXTRINSICS: &str = "/extrinsics";
    pub const MASK: &str = "/mask";
    /// `foxglove.CompressedImage` PNG RGB: the mask in `MASK_PALETTE` colours (for viewing).
    pub const MASK_COLOR: &str = "/mask_color";

    /// `/cam/<name><suffix>`, e.g. `camera("front", IMAGE)` = `/cam/front/image`.
    pub fn camera(name: &str, suffix: &str) -> String {
        format!("/cam/{name}{suffix}")
    }
}

pub(crate) fn data_err(msg: impl Into<String>) -> crate::Error {
    crate::Error::Data(msg.into())
}
