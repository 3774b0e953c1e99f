//! The model and training configuration: one TOML file with `[model]` and `[train]`
//! sections. Defaults are the spec's (docs/model.md#presets: DINOv2 ViT-S/14-reg4 + DrivoR);
//! presets live in `assets/configs/`. Unknown keys and impossible values are errors that
//! name the key.
use crate::data::sample::{Sample, CATEGORIES};
use crate::error::Error;
use crate::Result;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Where the published trajectory's headings come from (docs/model.md#deviations).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Headings {
    /// The trajectory head's third channel, as DrivoR publishes it.
    #[default]
    Predicted,
    /// The direction of motion through each pose (`model::targets::tangent_headings`); the
    /// head's heading channel is still trained by the trajectory loss.
    Tangent,
}

/// The five arms of the paper's ablation (Table 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Arm {
    /// Baseline: clean online input, no teacher, no reconstruction.
    None,
    FrozenRandom,
    FrozenSemantic,
    EmaRandom,
    /// NTR.
    EmaSemantic,
}

impl Arm {
    pub const ALL: [Arm; 5] = [
        Arm::None,
        Arm::FrozenRandom,
        Arm::FrozenSemantic,
        Arm::EmaRandom,
        Arm::EmaSemantic,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Arm::None => "none",
            Arm::FrozenRandom => "frozen-random",
            Arm::FrozenSemantic => "frozen-semantic",
            Arm::EmaRandom => "ema-random",
            Arm::EmaSemantic => "ema-semantic",
        }
    }
    pub fn parse(s: &str) -> Result<Arm> {
        Arm::ALL.into_iter().find(|a| a.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Arm::ALL.iter().map(|a| a.name()).collect();
            Error::Config(format!(
                "unknown arm {s:?}; expected one of {}",
                names.join(", ")
            ))
        })
    }
    /// Arms with a teacher and the reconstruction branch.
    pub fn reconstructs(self) -> bool {
        self != Arm::None
    }
    pub fn ema(self) -> bool {
        matches!(self, Arm::EmaRandom | Arm::EmaSemantic)
    }
    pub fn semantic(self) -> bool {
        matches!(self, Arm::FrozenSemantic | Arm::EmaSemantic)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Camera names in input order (the data must have them).
    pub cameras: Vec<String>,
    /// Model input size per camera (the loader resizes to it).
    pub image_width: usize,
    pub image_height: usize,
    // ---- backbone (ViT) ----
    pub patch: usize,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp_hidden: usize,
    pub registers: usize,
    pub scene_tokens: usize,
    pub lora_rank: usize,
    /// Train every backbone tensor (from scratch or fine-tuning), not only LoRA.
    pub train_base: bool,
    /// LayerScale init of a randomly initialised backbone (a pretrained one brings its own).
    pub layerscale_init: f32,
    /// A safetensors backbone with timm names (e.g. DINOv2 ViT-S/14-reg4), or none.
    pub backbone: Option<String>,
    // ---- planner ----
    pub planner_dim: usize,
    pub planner_heads: usize,
    pub planner_mlp: usize,
    /// Hidden width of the trajectory, score-embedding and score heads.
    pub head_hidden: usize,
    pub proposals: usize,
    pub poses: usize,
    /// Seconds between poses.
    pub pose_dt: f32,
    /// Headings of the trajectories that are scored, selected and published.
    pub headings: Headings,
    pub dec_layers: usize,
    pub scorer_layers: usize,
    pub dropout: f32,
    pub drop_path: f32,
    /// Selection weights w_nc, w_dac, w_ddc, w_ttc, w_ep, w_c.
    pub select_weights: [f32; 6],
    /// Weight w_im of the imitation score in the selection (docs/model.md#deviations); 0 (the
    /// default, DrivoR's model) builds no imitation head.
    pub imitation_weight: f32,
    /// Temperature (m) of the imitation target softmax(-ADE / scale) over the proposals, ADE
    /// a proposal's mean distance from the expert.
    pub imitation_scale: f32,
    // ---- reconstruction ----
    pub rec_layers: usize,
    pub rec_heads: usize,
    pub rec_mlp: usize,
    pub rho_rec: f32,
    pub lambda_rec: f32,
    /// Noise scale tau of the semantic prior.
    pub prior_noise: f32,
    /// alpha_k per mask category, in `data::sample::CATEGORIES` order.
    pub prior_alpha: Vec<f32>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            cameras: ["front", "left", "right", "back"]
                .map(String::from)
                .to_vec(),
            image_width: 1148,
            image_height: 672,
            patch: 14,
            dim: 384,
            depth: 12,
            heads: 6,
            mlp_hidden: 1536,
            registers: 4,
            scene_tokens: 16,
            lora_rank: 32,
            train_base: false,
            layerscale_init: 1e-5,
            backbone: None,
            planner_dim: 256,
            planner_heads: 1,
            planner_mlp: 1024,
            head_hidden: 1024,
            proposals: 64,
            poses: 8,
            pose_dt: 0.5,
            headings: Headings::Predicted,
            dec_layers: 4,
            scorer_layers: 4,
            dropout: 0.1,
            drop_path: 0.2,
            select_weights: [1.0, 1.0, 0.0, 5.0, 5.0, 2.0],
            imitation_weight: 0.0,
            imitation_scale: 1.0,
            rec_layers: 2,
            rec_heads: 6,
            rec_mlp: 1536,
            rho_rec: 0.3,
            lambda_rec: 0.5,
            prior_noise: 0.4,
            // vehicle, pedestrian, cyclist, drivable_area, lane_marking, traffic_light,
            // traffic_sign, static_obstacle
            prior_alpha: vec![1.0, 1.0, 1.0, 0.5, 0.5, 1.0, 1.0, 1.0],
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub arm: Arm,
    pub seed: u64,
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f32,
    pub weight_decay: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// Gradient-norm clip c (none when absent).
    pub grad_clip: Option<f32>,
    pub ema_momentum: f32,
    /// Data directory (the embedded dataset is generated when absent).
    pub data: Option<String>,
    pub log_every: usize,
    pub checkpoint_every: usize,
    pub keep_checkpoints: usize,
    /// Validate every this many steps (0: never).
    pub val_every: usize,
    /// Samples of the val split a validation evaluates (0: all).
    pub val_samples: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            arm: Arm::EmaSemantic,
            seed: 0,
            steps: 1000,
            batch_size: 16,
            lr: 2e-4,
            weight_decay: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            grad_clip: None,
            ema_momentum: 0.999,
            data: None,
            log_every: 1,
            checkpoint_every: 100,
            keep_checkpoints: 3,
            val_every: 100,
            val_samples: 0,
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub model: ModelConfig,
    pub train: TrainConfig,
}

fn bad<T>(key: &str, why: impl std::fmt::Display) -> Result<T> {
    Err(Error::Config(format!("{key}: {why}")))
}

impl Config {
    pub fn from_toml(text: &str, origin: &str) -> Result<Config> {
        let cfg: Config =
            toml::from_str(text).map_err(|e| Error::Config(format!("{origin}: {e}")))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// A preset name from `assets/configs/` (e.g. `small`) or a path to a TOML file.
    pub fn load(name_or_path: &str) -> Result<Config> {
        if let Some(text) = preset(name_or_path) {
            return Config::from_toml(text, name_or_path);
        }
        let path = Path::new(name_or_path);
        let text = std::fs::read_to_string(path).map_err(|e| {
            Error::Config(format!(
                "{}: {e} (presets: {})",
                path.display(),
                PRESETS.map(|p| p.0).join(", ")
            ))
        })?;
        Config::from_toml(&text, &path.display().to_string())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("config serialises")
    }

    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        let t = &self.train;
        if t.batch_size == 0 {
            return bad("train.batch_size", "must be at least 1");
        }
        if !(t.lr.is_finite() && t.lr >= 0.0) {
            return bad("train.lr", format!("{} is not a learning rate", t.lr));
        }
        if !(0.0..1.0).contains(&t.beta1) || !(0.0..1.0).contains(&t.beta2) {
            return bad("train.beta1/beta2", "must lie in [0, 1)");
        }
        if !(0.0..=1.0).contains(&t.ema_momentum) {
            return bad("train.ema_momentum", "must lie in [0, 1]");
        }
        if let Some(c) = t.grad_clip {
            if c.is_nan() || c <= 0.0 {
                return bad("train.grad_clip", format!("{c} must be positive"));
            }
        }
        Ok(())
    }
}

impl ModelConfig {
    /// A sample this model cannot take, named (`origin`, scene, log time) with what differs
    /// from the config: its cameras (names, in order) or its expert horizon (poses, spacing).
    pub fn check_fits(&self, s: &Sample, origin: &str) -> Result<()> {
        let cams: Vec<&str> = s.cameras.iter().map(|c| c.calib.name.as_str()).collect();
        let differs = |what: String| {
            Err(Error::Data(format!(
                "{origin}: sample {} at {} ns does not fit the model's config: {what}",
                s.scene, s.timestamp_ns
            )))
        };
        if cams != self.cameras.iter().map(String::as_str).collect::<Vec<_>>() {
            return differs(format!(
                "cameras {cams:?}, model.cameras {:?}",
                self.cameras
            ));
        }
        if s.expert.poses.len() != self.poses || (s.expert.dt - self.pose_dt).abs() > 1e-4 {
            return differs(format!(
                "expert horizon {} poses at {} s, model.poses {} at model.pose_dt {} s",
                s.expert.poses.len(),
                s.expert.dt,
                self.poses,
                self.pose_dt
            ));
        }
        Ok(())
    }

    /// A model with the imitation head (`imitation_weight` > 0).
    pub fn imitates(&self) -> bool {
        self.imitation_weight > 0.0
    }
    pub fn views(&self) -> usize {
        self.cameras.len()
    }
    /// Patch grid (rows, columns); pixels past the last whole patch are dropped.
    pub fn grid(&self) -> (usize, usize) {
        (
            self.image_height / self.patch,
            self.image_width / self.patch,
        )
    }
    pub fn patches(&self) -> usize {
        let (r, c) = self.grid();
        r * c
    }
    /// m = floor(rho_rec * Np) masked patches per view.
    pub fn masked_patches(&self) -> usize {
        (self.rho_rec as f64 * self.patches() as f64).floor() as usize
    }
    /// Tokens of one camera sequence: [scene, CLS, registers, patches].
    pub fn tokens(&self) -> usize {
        self.scene_tokens + 1 + self.registers + self.patches()
    }

    /// (config key, heads, width) of each attention of the model: the ViT's, the planner's
    /// and the reconstruction decoder's.
    fn attention_widths(&self) -> [(&'static str, usize, usize); 3] {
        [
            ("model.heads", self.heads, self.dim),
            ("model.planner_heads", self.planner_heads, self.planner_dim),
            ("model.rec_heads", self.rec_heads, self.dim),
        ]
    }

    /// The attention head dims the model uses (each compiles its own fused-attention
    /// shaders), ascending, without duplicates.
    pub fn head_dims(&self) -> Vec<usize> {
        let mut d: Vec<usize> = self
            .attention_widths()
            .iter()
            .filter(|(_, h, _)| *h > 0)
            .map(|(_, h, w)| w / h)
            .collect();
        d.sort_unstable();
        d.dedup();
        d
    }

    pub fn validate(&self) -> Result<()> {
        let pos = |key: &str, v: usize| {
            if v == 0 {
                bad(key, "must be at least 1")
            } else {
                Ok(())
            }
        };
        for (k, v) in [
            ("model.patch", self.patch),
            ("model.dim", self.dim),
            ("model.depth", self.depth),
            ("model.heads", self.heads),
            ("model.mlp_hidden", self.mlp_hidden),
            ("model.scene_tokens", self.scene_tokens),
            ("model.planner_dim", self.planner_dim),
            ("model.planner_heads", self.planner_heads),
            ("model.planner_mlp", self.planner_mlp),
            ("model.head_hidden", self.head_hidden),
            ("model.proposals", self.proposals),
            ("model.poses", self.poses),
            ("model.rec_layers", self.rec_layers),
            ("model.rec_heads", self.rec_heads),
            ("model.rec_mlp", self.rec_mlp),
        ] {
            pos(k, v)?;
        }
        if self.cameras.is_empty() {
            return bad("model.cameras", "needs at least one camera");
        }
        for (i, c) in self.cameras.iter().enumerate() {
            if self.cameras[..i].contains(c) {
                return bad("model.cameras", format!("camera {c:?} appears twice"));
            }
        }
        if self.image_width < self.patch || self.image_height < self.patch {
            return bad(
                "model.image_width/image_height",
                format!(
                    "image {}x{} is smaller than one {}-pixel patch",
                    self.image_width, self.image_height, self.patch
                ),
            );
        }
        let divides = |key: &str, heads: usize, width: usize| {
            if !width.is_multiple_of(heads) {
                bad(key, format!("{heads} heads do not divide width {width}"))
            } else if width / heads > crate::kernels::attention::MAX_HEAD_DIM {
                bad(
                    key,
                    format!(
                        "head width {} exceeds {}",
                        width / heads,
                        crate::kernels::attention::MAX_HEAD_DIM
                    ),
                )
            } else {
                Ok(())
            }
        };
        for (key, heads, width) in self.attention_widths() {
            divides(key, heads, width)?;
        }
        if self.lora_rank > self.dim {
            return bad(
                "model.lora_rank",
                format!("{} exceeds dim {}", self.lora_rank, self.dim),
            );
        }
        if self.pose_dt.is_nan() || self.pose_dt <= 0.0 {
            return bad("model.pose_dt", "must be positive");
        }
        for (k, p) in [
            ("model.dropout", self.dropout),
            ("model.drop_path", self.drop_path),
        ] {
            if !(0.0..1.0).contains(&p) {
                return bad(k, format!("{p} is not a probability in [0, 1)"));
            }
        }
        if !(self.rho_rec > 0.0 && self.rho_rec < 1.0) || self.masked_patches() == 0 {
            return bad(
                "model.rho_rec",
                format!(
                    "{} masks {} of {} patches; need 0 < rho_rec < 1 and at least one patch",
                    self.rho_rec,
                    self.masked_patches(),
                    self.patches()
                ),
            );
        }
        if self.lambda_rec.is_nan() || self.lambda_rec < 0.0 {
            return bad("model.lambda_rec", "must be >= 0");
        }
        if self.prior_alpha.len() != CATEGORIES.len() {
            return bad(
                "model.prior_alpha",
                format!(
                    "{} weights for {} mask categories ({})",
                    self.prior_alpha.len(),
                    CATEGORIES.len(),
                    CATEGORIES.join(", ")
                ),
            );
        }
        if self
            .select_weights
            .iter()
            .any(|w| !(w.is_finite() && *w >= 0.0))
        {
            return bad("model.select_weights", "weights must be finite and >= 0");
        }
        if !(self.imitation_weight.is_finite() && self.imitation_weight >= 0.0) {
            return bad("model.imitation_weight", "must be finite and >= 0");
        }
        if !(self.imitation_scale.is_finite() && self.imitation_scale > 0.0) {
            return bad("model.imitation_scale", "must be finite and > 0 (metres)");
        }
        Ok(())
    }
}

/// Presets embedded in the binary (also on disk under `assets/configs/`).
pub const PRESETS: [(&str, &str); 2] = [
    ("small", include_str!("../../assets/configs/small.toml")),
    ("vit-s14", include_str!("../../assets/configs/vit-s14.toml")),
];

fn preset(name: &str) -> Option<&'static str> {
    let stem = name.strip_suffix(".toml").unwrap_or(name);
    let stem = stem.rsplit('/').next().unwrap_or(stem);
    // a path that exists on disk wins over a preset name
    if Path::new(name).exists() {
        return None;
    }
    PRESETS.iter().find(|p| p.0 == stem).map(|p| p.1)
}
