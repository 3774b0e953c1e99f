//! The ntr-specific JSON messages (ego state, plans, scene geometry, exact extrinsics) and
//! their conversions to and from the `Sample` types. Foxglove messages are used as they are.
use crate::data::sample::*;
use serde::{Deserialize, Serialize};

/// `[x, y, heading]`.
pub type PoseArr = [f32; 3];

fn pose_arr(p: &Pose2) -> PoseArr {
    [p.x, p.y, p.heading]
}
fn arr_pose(a: &PoseArr) -> Pose2 {
    Pose2 {
        x: a[0],
        y: a[1],
        heading: a[2],
    }
}

#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct PoseMsg {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
}

/// `/ego/state` (`ntr.EgoState`).
#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct EgoStateMsg {
    pub scene: String,
    /// Camera names of the rig, in sample order: the topics `/cam/<name>/*` this sample has.
    pub cameras: Vec<String>,
    pub pose: PoseMsg,
    pub velocity: [f32; 2],
    pub acceleration: [f32; 2],
    pub command: String,
}

/// `/plan/expert` (`ntr.Trajectory`).
#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct TrajectoryMsg {
    pub dt: f32,
    pub poses: Vec<PoseArr>,
}

#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct RaterMsg {
    pub score: f32,
    pub dt: f32,
    pub poses: Vec<PoseArr>,
}

/// `/plan/raters` (`ntr.RaterTrajectories`).
#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct RatersMsg {
    pub raters: Vec<RaterMsg>,
}

#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct AgentMsg {
    pub kind: String,
    pub length: f32,
    pub width: f32,
    pub poses: Vec<PoseArr>,
}

#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct TrafficLightMsg {
    pub stop_line: [[f32; 2]; 2],
    pub states: Vec<String>,
}

/// `/scene/geometry` (`ntr.SceneGeometry`).
#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct GeometryMsg {
    pub dt: f32,
    pub agents: Vec<AgentMsg>,
    pub drivable_area: Vec<Vec<[f32; 2]>>,
    pub route: Vec<[f32; 2]>,
    pub traffic_lights: Vec<TrafficLightMsg>,
    pub ego_size: [f32; 2],
}

/// `/cam/<name>/extrinsics` (`ntr.CameraExtrinsics`): the exact camera-to-ego transform.
#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct ExtrinsicsMsg {
    pub parent_frame_id: String,
    pub child_frame_id: String,
    /// Row-major 3x4 [R | t], camera (optical axes) to ego.
    pub matrix: [f32; 12],
}

pub fn command_name(c: DrivingCommand) -> &'static str {
    match c {
        DrivingCommand::Left => "left",
        DrivingCommand::Straight => "straight",
        DrivingCommand::Right => "right",
        DrivingCommand::Unknown => "unknown",
    }
}

pub fn parse_command(s: &str) -> Option<DrivingCommand> {
    Some(match s {
        "left" => DrivingCommand::Left,
        "straight" => DrivingCommand::Straight,
        "right" => DrivingCommand::Right,
        "unknown" => DrivingCommand::Unknown,
        _ => return None,
    })
}

fn kind_name(k: AgentKind) -> &'static str {
    match k {
        AgentKind::Vehicle => "vehicle",
        AgentKind::Pedestrian => "pedestrian",
        AgentKind::Cyclist => "cyclist",
        AgentKind::StaticObstacle => "static_obstacle",
    }
}

fn parse_kind(s: &str) -> Result<AgentKind, String> {
    Ok(match s {
        "vehicle" => AgentKind::Vehicle,
        "pedestrian" => AgentKind::Pedestrian,
        "cyclist" => AgentKind::Cyclist,
        "static_obstacle" => AgentKind::StaticObstacle,
        _ => return Err(format!("unknown agent kind '{s}'")),
    })
}

fn light_name(l: LightState) -> &'static str {
    match l {
        LightState::Green => "green",
        LightState::Yellow => "yellow",
        LightState::Red => "red",
        LightState::Unknown => "unknown",
    }
}

fn parse_light(s: &str) -> Result<LightState, String> {
    Ok(match s {
        "green" => LightState::Green,
        "yellow" => LightState::Yellow,
        "red" => LightState::Red,
        "unknown" => LightState::Unknown,
        _ => return Err(format!("unknown traffic light state '{s}'")),
    })
}

impl EgoStateMsg {
    pub fn from_sample(s: &Sample) -> Self {
        EgoStateMsg {
            scene: s.scene.clone(),
            cameras: s.cameras.iter().map(|c| c.calib.name.clone()).collect(),
            pose: PoseMsg {
                x: s.ego.pose.x,
                y: s.ego.pose.y,
                heading: s.ego.pose.heading,
            },
            velocity: s.ego.velocity,
            acceleration: s.ego.acceleration,
            command: command_name(s.ego.command).into(),
        }
    }
    pub fn to_ego(&self) -> Result<EgoState, String> {
        let command = parse_command(&self.command)
            .ok_or_else(|| format!("unknown driving command '{}'", self.command))?;
        Ok(EgoState {
            pose: Pose2 {
                x: self.pose.x,
                y: self.pose.y,
                heading: self.pose.heading,
            },
            velocity: self.velocity,
            acceleration: self.acceleration,
            command,
        })
    }
}

impl TrajectoryMsg {
    pub fn from_traj(t: &Trajectory) -> Self {
        TrajectoryMsg {
            dt: t.dt,
            poses: t.poses.iter().map(pose_arr).collect(),
        }
    }
    pub fn to_traj(&self) -> Trajectory {
        Trajectory {
            dt: self.dt,
            poses: self.poses.iter().map(arr_pose).collect(),
        }
    }
}

impl RatersMsg {
    pub fn from_raters(r: &[RaterTrajectory]) -> Self {
        RatersMsg {
            raters: r
                .iter()
                .map(|r| RaterMsg {
                    score: r.score,
                    dt: r.trajectory.dt,
                    poses: r.trajectory.poses.iter().map(pose_arr).collect(),
                })
                .collect(),
        }
    }
    pub fn to_raters(&self) -> Vec<RaterTrajectory> {
        self.raters
            .iter()
            .map(|r| RaterTrajectory {
                score: r.score,
                trajectory: Trajectory {
                    dt: r.dt,
                    poses: r.poses.iter().map(arr_pose).collect(),
                },
            })
            .collect()
    }
}

fn v2(a: &[f32; 2]) -> glam::Vec2 {
    glam::Vec2::new(a[0], a[1])
}

impl GeometryMsg {
    pub fn from_geometry(g: &SceneGeometry) -> Self {
        GeometryMsg {
            dt: g.dt,
            agents: g
                .agents
                .iter()
                .map(|a| AgentMsg {
                    kind: kind_name(a.kind).into(),
                    length: a.length,
                    width: a.width,
                    poses: a.poses.iter().map(pose_arr).collect(),
                })
                .collect(),
            drivable_area: g
                .drivable_area
                .iter()
                .map(|p| p.iter().map(|v| v.to_array()).collect())
                .collect(),
            route: g.route.iter().map(|v| v.to_array()).collect(),
            traffic_lights: g
                .traffic_lights
                .iter()
                .map(|l| TrafficLightMsg {
                    stop_line: [l.stop_line[0].to_array(), l.stop_line[1].to_array()],
                    states: l.states.iter().map(|s| light_name(*s).into()).collect(),
                })
                .collect(),
            ego_size: g.ego_size,
        }
    }
    pub fn to_geometry(&self) -> Result<SceneGeometry, String> {
        let mut agents = Vec::with_capacity(self.agents.len());
        for a in &self.agents {
            agents.push(AgentTrack {
                kind: parse_kind(&a.kind)?,
                length: a.length,
                width: a.width,
                poses: a.poses.iter().map(arr_pose).collect(),
            });
        }
        let mut traffic_lights = Vec::with_capacity(self.traffic_lights.len());
        for l in &self.traffic_lights {
            traffic_lights.push(TrafficLight {
                stop_line: [v2(&l.stop_line[0]), v2(&l.stop_line[1])],
                states: l
                    .states
                    .iter()
                    .map(|s| parse_light(s))
                    .collect::<Result<_, _>>()?,
            });
        }
        Ok(SceneGeometry {
            dt: self.dt,
            agents,
            drivable_area: self
                .drivable_area
                .iter()
                .map(|p| p.iter().map(v2).collect())
                .collect(),
            route: self.route.iter().map(v2).collect(),
            traffic_lights,
            ego_size: self.ego_size,
        })
    }
}

impl ExtrinsicsMsg {
    pub fn from_affine(name: &str, a: &glam::Affine3A) -> Self {
        let m = a.matrix3;
        let t = a.translation;
        ExtrinsicsMsg {
            parent_frame_id: "ego".into(),
            child_frame_id: format!("cam_{name}"),
            matrix: [
                m.x_axis.x, m.y_axis.x, m.z_axis.x, t.x, //
                m.x_axis.y, m.y_axis.y, m.z_axis.y, t.y, //
                m.x_axis.z, m.y_axis.z, m.z_axis.z, t.z,
            ],
        }
    }
    pub fn to_affine(&self) -> glam::Affine3A {
        let m = &self.matrix;
        glam::Affine3A::from_cols(
            glam::Vec3A::new(m[0], m[4], m[8]),
            glam::Vec3A::new(m[1], m[5], m[9]),
            glam::Vec3A::new(m[2], m[6], m[10]),
            glam::Vec3A::new(m[3], m[7], m[11]),
        )
    }
}

/// JSON schemas (`jsonschema` encoding) of the messages above, as written into the files.
pub mod schema {
    const POSE3: &str = r#"{"type":"array","items":{"type":"number"},"minItems":3,"maxItems":3}"#;

    pub fn ego_state() -> String {
        r#"{"title":"ntr.EgoState","type":"object","properties":{
"scene":{"type":"string"},
"cameras":{"type":"array","items":{"type":"string"}},
"pose":{"type":"object","properties":{"x":{"type":"number"},"y":{"type":"number"},"heading":{"type":"number"}}},
"velocity":{"type":"array","items":{"type":"number"}},
"acceleration":{"type":"array","items":{"type":"number"}},
"command":{"type":"string","enum":["left","straight","right","unknown"]}}}"#
            .into()
    }
    pub fn trajectory() -> String {
        format!(
            r#"{{"title":"ntr.Trajectory","type":"object","properties":{{"dt":{{"type":"number"}},"poses":{{"type":"array","items":{POSE3}}}}}}}"#
        )
    }
    pub fn raters() -> String {
        format!(
            r#"{{"title":"ntr.RaterTrajectories","type":"object","properties":{{"raters":{{"type":"array","items":{{"type":"object","properties":{{"score":{{"type":"number"}},"dt":{{"type":"number"}},"poses":{{"type":"array","items":{POSE3}}}}}}}}}}}}}"#
        )
    }
    pub fn geometry() -> String {
        format!(
            r#"{{"title":"ntr.SceneGeometry","type":"object","properties":{{
"dt":{{"type":"number"}},
"agents":{{"type":"array","items":{{"type":"object","properties":{{"kind":{{"type":"string","enum":["vehicle","pedestrian","cyclist","static_obstacle"]}},"length":{{"type":"number"}},"width":{{"type":"number"}},"poses":{{"type":"array","items":{POSE3}}}}}}}}},
"drivable_area":{{"type":"array","items":{{"type":"array","items":{{"type":"array","items":{{"type":"number"}}}}}}}},
"route":{{"type":"array","items":{{"type":"array","items":{{"type":"number"}}}}}},
"traffic_lights":{{"type":"array","items":{{"type":"object","properties":{{"stop_line":{{"type":"array"}},"states":{{"type":"array","items":{{"type":"string","enum":["green","yellow","red","unknown"]}}}}}}}}}},
"ego_size":{{"type":"array","items":{{"type":"number"}}}}}}}}"#
        )
    }
    pub fn extrinsics() -> String {
        r#"{"title":"ntr.CameraExtrinsics","type":"object","properties":{"parent_frame_id":{"type":"string"},"child_frame_id":{"type":"string"},"matrix":{"type":"array","items":{"type":"number"},"minItems":12,"maxItems":12}}}"#.into()
    }
}
