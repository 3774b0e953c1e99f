//! Foxglove-standard views of a sample for Foxglove Studio's 3D and image panels: the scene
//! geometry as a `foxglove.SceneUpdate`, trajectories as `foxglove.PosesInFrame`, and a
//! palette for the colourised semantic masks. All in the `ego` frame (/tf places it in the
//! world at each sample time). The reader ignores these topics; the ntr JSON topics stay the
//! source of truth.
use crate::data::sample::*;
use foxglove::messages as fm;

/// RGB per category (bit order of `CATEGORIES`), Cityscapes-like colours.
pub const MASK_PALETTE: [[u8; 3]; 8] = [
    [0, 0, 142],     // vehicle
    [220, 20, 60],   // pedestrian
    [119, 11, 32],   // cyclist
    [128, 64, 128],  // drivable_area
    [255, 255, 255], // lane_marking
    [250, 170, 30],  // traffic_light
    [220, 220, 0],   // traffic_sign
    [190, 153, 153], // static_obstacle
];

/// Which category's colour a pixel with several bits shows: the one drawn on top.
const MASK_PRIORITY: [usize; 8] = [1, 2, 0, 7, 5, 6, 4, 3];

/// RGB8 of a bit mask: each pixel in the colour of its top category, black where none.
pub fn colorize_mask(bits: &[u8]) -> Vec<u8> {
    let mut rgb = Vec::with_capacity(bits.len() * 3);
    for &b in bits {
        let c = MASK_PRIORITY
            .iter()
            .find(|&&k| b & (1 << k) != 0)
            .map_or([0, 0, 0], |&k| MASK_PALETTE[k]);
        rgb.extend(c);
    }
    rgb
}

/// Box heights for the 3D view (the geometry is planar).
pub fn agent_height(kind: AgentKind) -> f64 {
    match kind {
        AgentKind::Vehicle => 1.5,
        AgentKind::Pedestrian => 1.75,
        AgentKind::Cyclist => 1.7,
        AgentKind::StaticObstacle => 1.0,
    }
}

pub fn kind_name(kind: AgentKind) -> &'static str {
    match kind {
        AgentKind::Vehicle => "vehicle",
        AgentKind::Pedestrian => "pedestrian",
        AgentKind::Cyclist => "cyclist",
        AgentKind::StaticObstacle => "static_obstacle",
    }
}

fn light_name(s: LightState) -> &'static str {
    match s {
        LightState::Green => "green",
        LightState::Yellow => "yellow",
        LightState::Red => "red",
        LightState::Unknown => "unknown",
    }
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Option<fm::Color> {
    Some(fm::Color { r, g, b, a })
}

fn kind_color(kind: AgentKind) -> Option<fm::Color> {
    let [r, g, b] = MASK_PALETTE[match kind {
        AgentKind::Vehicle => 0,
        AgentKind::Pedestrian => 1,
        AgentKind::Cyclist => 2,
        AgentKind::StaticObstacle => 7,
    }];
    rgba(r as f64 / 255.0, g as f64 / 255.0, b as f64 / 255.0, 0.9)
}

fn light_color(s: LightState) -> Option<fm::Color> {
    match s {
        LightState::Green => rgba(0.1, 0.9, 0.2, 1.0),
        LightState::Yellow => rgba(1.0, 0.85, 0.0, 1.0),
        LightState::Red => rgba(1.0, 0.1, 0.1, 1.0),
        LightState::Unknown => rgba(0.5, 0.5, 0.5, 1.0),
    }
}

pub fn yaw_quat(h: f32) -> fm::Quaternion {
    let h = h as f64 * 0.5;
    fm::Quaternion {
        x: 0.0,
        y: 0.0,
        z: h.sin(),
        w: h.cos(),
    }
}

pub(crate) fn pose3(x: f64, y: f64, z: f64, heading: f32) -> fm::Pose {
    fm::Pose {
        position: Some(fm::Vector3 { x, y, z }),
        orientation: Some(yaw_quat(heading)),
    }
}

fn point(p: glam::Vec2, z: f64) -> fm::Point3 {
    fm::Point3 {
        x: p.x as f64,
        y: p.y as f64,
        z,
    }
}

fn line(
    kind: fm::line_primitive::Type,
    points: Vec<fm::Point3>,
    thickness: f64,
    color: Option<fm::Color>,
) -> fm::LinePrimitive {
    fm::LinePrimitive {
        r#type: kind as i32,
        pose: Some(pose3(0.0, 0.0, 0.0, 0.0)),
        thickness,
        scale_invariant: false,
        points,
        color,
        colors: Vec::new(),
        indices: Vec::new(),
    }
}

fn meta(pairs: &[(&str, String)]) -> Vec<fm::KeyValuePair> {
    pairs
        .iter()
        .map(|(k, v)| fm::KeyValuePair {
            key: k.to_string(),
            value: v.clone(),
        })
        .collect()
}

/// The scene at the sample time, in the ego frame: the drivable area's outlines, the route,
/// every agent as a box (entity `agent/<index>`, with its kind), each traffic light's stop line
/// in its current colour (`traffic_light/<index>`) and the ego box. It first deletes every
/// entity of the previous update.
pub fn scene_update(g: &SceneGeometry, ts: fm::Timestamp) -> fm::SceneUpdate {
    use fm::line_primitive::Type;
    let entity = |id: String, metadata| fm::SceneEntity {
        timestamp: Some(ts),
        frame_id: "ego".into(),
        id,
        metadata,
        ..Default::default()
    };
    let mut entities = Vec::new();
    let mut area = entity("drivable_area".into(), Vec::new());
    area.lines = g
        .drivable_area
        .iter()
        .map(|poly| {
            line(
                Type::LineLoop,
                poly.iter().map(|&p| point(p, 0.0)).collect(),
                0.15,
                rgba(0.6, 0.6, 0.6, 1.0),
            )
        })
        .collect();
    entities.push(area);
    let mut route = entity("route".into(), Vec::new());
    route.lines.push(line(
        Type::LineStrip,
        g.route.iter().map(|&p| point(p, 0.02)).collect(),
        0.3,
        rgba(0.2, 0.6, 1.0, 0.8),
    ));
    entities.push(route);
    for (i, a) in g.agents.iter().enumerate() {
        let Some(p) = a.poses.first() else { continue };
        let h = agent_height(a.kind);
        let mut e = entity(
            format!("agent/{i}"),
            meta(&[("kind", kind_name(a.kind).into())]),
        );
        e.cubes.push(fm::CubePrimitive {
            pose: Some(pose3(p.x as f64, p.y as f64, h / 2.0, p.heading)),
            size: Some(fm::Vector3 {
                x: a.length as f64,
                y: a.width as f64,
                z: h,
            }),
            color: kind_color(a.kind),
        });
        e.texts.push(fm::TextPrimitive {
            pose: Some(pose3(p.x as f64, p.y as f64, h + 0.5, 0.0)),
            billboard: true,
            font_size: 12.0,
            scale_invariant: true,
            color: rgba(1.0, 1.0, 1.0, 1.0),
            text: format!("{} {i}", kind_name(a.kind)),
        });
        entities.push(e);
    }
    for (i, l) in g.traffic_lights.iter().enumerate() {
        let state = l.states.first().copied().unwrap_or(LightState::Unknown);
        let mut e = entity(
            format!("traffic_light/{i}"),
            meta(&[("state", light_name(state).into())]),
        );
        e.lines.push(line(
            Type::LineStrip,
            l.stop_line.iter().map(|&p| point(p, 0.05)).collect(),
            0.5,
            light_color(state),
        ));
        entities.push(e);
    }
    let mut ego = entity("ego".into(), Vec::new());
    ego.cubes.push(fm::CubePrimitive {
        pose: Some(pose3(0.0, 0.0, 0.75, 0.0)),
        size: Some(fm::Vector3 {
            x: g.ego_size[0] as f64,
            y: g.ego_size[1] as f64,
            z: 1.5,
        }),
        color: rgba(0.95, 0.95, 0.95, 0.6),
    });
    entities.push(ego);
    replace_all(entities, ts)
}

/// A trajectory's poses (at `dt, 2dt, ...`, as stored) in the ego frame.
pub fn poses_in_frame(tr: &Trajectory, ts: fm::Timestamp) -> fm::PosesInFrame {
    fm::PosesInFrame {
        timestamp: Some(ts),
        frame_id: "ego".into(),
        poses: tr
            .poses
            .iter()
            .map(|p| pose3(p.x as f64, p.y as f64, 0.0, p.heading))
            .collect(),
    }
}

/// Trajectory proposals in the ego frame, one line strip per proposal (entity `proposal/<i>`,
/// metadata `score` and `selected`): the others in orange with opacity `0.15 + 0.85 *
/// brightness[i]` (brightness in [0, 1], 1 for the best), the selected one in green, thicker
/// and opaque. It first deletes every entity of the previous update.
pub fn proposals_update(
    proposals: &[Trajectory],
    scores: &[f32],
    brightness: &[f64],
    selected: usize,
    ts: fm::Timestamp,
) -> fm::SceneUpdate {
    use fm::line_primitive::Type;
    let entities = proposals
        .iter()
        .zip(scores.iter().zip(brightness))
        .enumerate()
        .map(|(i, (tr, (score, b)))| {
            let chosen = i == selected;
            let (thickness, color) = if chosen {
                (0.4, rgba(0.1, 1.0, 0.3, 1.0))
            } else {
                (0.15, rgba(1.0, 0.6, 0.1, 0.15 + 0.85 * b.clamp(0.0, 1.0)))
            };
            // from the ego origin, the trajectory's start
            let points = std::iter::once(glam::Vec2::ZERO)
                .chain(tr.poses.iter().map(|p| glam::Vec2::new(p.x, p.y)))
                .map(|p| point(p, if chosen { 0.12 } else { 0.1 }))
                .collect();
            fm::SceneEntity {
                timestamp: Some(ts),
                frame_id: "ego".into(),
                id: format!("proposal/{i}"),
                metadata: meta(&[
                    ("score", score.to_string()),
                    ("selected", chosen.to_string()),
                ]),
                lines: vec![line(Type::LineStrip, points, thickness, color)],
                ..Default::default()
            }
        })
        .collect();
    replace_all(entities, ts)
}

/// A scene update that deletes every earlier entity at `ts` and shows `entities`.
fn replace_all(entities: Vec<fm::SceneEntity>, ts: fm::Timestamp) -> fm::SceneUpdate {
    fm::SceneUpdate {
        deletions: vec![fm::SceneEntityDeletion {
            timestamp: Some(ts),
            r#type: fm::scene_entity_deletion::Type::All as i32,
            id: String::new(),
        }],
        entities,
    }
}
