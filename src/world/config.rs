//! What the world generates: cameras and image size, the expert's horizon and spacing,
//! samples per scene; checked before a scene is drawn.
use crate::{Error, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct WorldConfig {
    /// Number of cameras: up to 4 use the front/left/right/back rig, more are spread evenly.
    pub cameras: usize,
    pub width: u32,
    pub height: u32,
    /// Expert/rater poses per trajectory and their spacing (s).
    pub horizon: usize,
    pub dt: f32,
    /// Samples per scene and their spacing (s, rounded to the planning grid).
    pub samples_per_scene: usize,
    pub sample_interval: f32,
    /// Horizontal field of view of each camera (degrees).
    pub hfov_deg: f32,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            cameras: 4,
            width: 224,
            height: 128,
            horizon: 10,
            dt: 0.5,
            samples_per_scene: 4,
            sample_interval: 1.0,
            hfov_deg: 90.0,
        }
    }
}

impl WorldConfig {
    /// Waymo-style rater-feedback setting: 20 poses at 4 Hz.
    pub fn rfs() -> Self {
        WorldConfig {
            horizon: 20,
            dt: 0.25,
            ..Default::default()
        }
    }

    pub(super) fn validate(&self) -> Result<()> {
        let bad = |what: String| Err(Error::Data(format!("world config: {what}")));
        if self.cameras == 0 || self.cameras > 16 {
            return bad(format!("cameras must be 1..=16, got {}", self.cameras));
        }
        if self.width < 8 || self.height < 8 || self.width > 4096 || self.height > 4096 {
            return bad(format!(
                "image size {}x{} outside 8..=4096",
                self.width, self.height
            ));
        }
        if self.horizon == 0 || !(self.dt > 0.0 && self.dt <= 2.0) {
            return bad(format!(
                "horizon {} / dt {} (need horizon >= 1, 0 < dt <= 2)",
                self.horizon, self.dt
            ));
        }
        if self.horizon as f32 * self.dt > 12.0 {
            return bad(format!(
                "horizon {} x dt {} exceeds 12 s",
                self.horizon, self.dt
            ));
        }
        if self.samples_per_scene == 0
            || self.sample_interval.is_nan()
            || self.sample_interval <= 0.0
        {
            return bad(format!(
                "samples_per_scene {} / sample_interval {}",
                self.samples_per_scene, self.sample_interval
            ));
        }
        if !(self.hfov_deg > 10.0 && self.hfov_deg < 170.0) {
            return bad(format!("hfov_deg {} outside (10, 170)", self.hfov_deg));
        }
        Ok(())
    }

    /// Fine planning steps per trajectory step (planning grid <= 0.1 s).
    pub(super) fn substeps(&self) -> usize {
        ((self.dt / 0.1) - 1e-4).ceil().max(1.0) as usize
    }
}
