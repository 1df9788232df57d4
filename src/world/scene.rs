//! What the camera sees at one instant: the interface between the simulator (which fills it)
//! and the rasterizer (which draws it). Everything is in the world frame of the simulation,
//! metres, z up from the road surface.

use crate::data::AgentClass;
use crate::geometry::{DrivableArea, OrientedBox, Pose2};

/// A painted line on the road (lane divider, road edge line, stop line, crosswalk stripe).
#[derive(Debug, Clone, PartialEq)]
pub struct Marking {
    pub points: Vec<(f64, f64)>,
    /// Painted width (m).
    pub width: f64,
    /// Dashed lines alternate 3 m painted / 6 m gap (US convention).
    pub dashed: bool,
    pub color: [u8; 3],
}

/// A box-shaped object standing on the road: vehicle, pedestrian, cyclist, parked car, cone.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneObject {
    pub footprint: OrientedBox,
    pub height: f64,
    pub color: [u8; 3],
    pub class: AgentClass,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LightState {
    Red,
    Yellow,
    Green,
}

/// A traffic-light head on a pole: drawn as a dark housing with its lit lamp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrafficLight {
    pub x: f64,
    pub y: f64,
    /// Height of the lamp above the road (m).
    pub z: f64,
    /// Direction the lamp faces (the approach it controls looks along yaw + π).
    pub facing_yaw: f64,
    pub state: LightState,
}

/// A full snapshot for rendering one frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Scene {
    /// Drivable surface (asphalt); everything else is ground (grass/kerb).
    pub road: DrivableArea,
    pub markings: Vec<Marking>,
    pub objects: Vec<SceneObject>,
    pub lights: Vec<TrafficLight>,
}

/// Which of the two front cameras.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraKind {
    /// 120° horizontal FOV (`camera_front_wide_120fov`).
    Wide,
    /// 30° horizontal FOV (`camera_front_tele_30fov`).
    Tele,
}

impl CameraKind {
    pub const ALL: [CameraKind; 2] = [CameraKind::Wide, CameraKind::Tele];

    pub fn name(self) -> &'static str {
        match self {
            CameraKind::Wide => "camera_front_wide_120fov",
            CameraKind::Tele => "camera_front_tele_30fov",
        }
    }
}

/// A forward-looking pinhole camera mounted on the ego (rear-axle pose `ego`), level with the
/// road, `mount_forward` ahead of the rear axle and `mount_height` above the road.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    pub ego: Pose2,
    pub hfov_rad: f64,
    pub width: usize,
    pub height: usize,
    pub mount_forward: f64,
    pub mount_height: f64,
}
