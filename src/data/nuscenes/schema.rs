//! The nuScenes v1.0 schema as serde structs: the 13 tables of `ROOT/v1.0-*/NAME.json` (each
//! file a JSON list of records) and the map expansion (`ROOT/maps/expansion/LOCATION.json`:
//! geometric layers node/line/polygon, semantic layers referring to them by token, and the
//! `arcline_path_3` lane centre lines). Field names and types follow the published schema
//! (`docs/schema_nuscenes.md` of the devkit): translations [x, y, z] in metres, rotations as
//! quaternions [w, x, y, z], timestamps in integer microseconds, "" for a missing prev/next.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The 13 table names, in the order the devkit loads them.
pub const TABLES: [&str; 13] = [
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
];

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Attribute {
    pub token: String,
    pub name: String,
    pub description: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibratedSensor {
    pub token: String,
    pub sensor_token: String,
    /// Sensor origin in the ego frame (m).
    pub translation: [f64; 3],
    /// Sensor-to-ego rotation [w, x, y, z].
    pub rotation: [f64; 4],
    /// 3x3 pinhole matrix for cameras (pixel centres at integers), empty for other sensors.
    pub camera_intrinsic: Vec<Vec<f64>>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Category {
    pub token: String,
    pub name: String,
    pub description: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EgoPose {
    pub token: String,
    /// Ego (rear axle centre) in the global frame (m): x east, y north, z up.
    pub translation: [f64; 3],
    /// Ego-to-global rotation [w, x, y, z].
    pub rotation: [f64; 4],
    pub timestamp: i64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    pub token: String,
    pub category_token: String,
    pub nbr_annotations: u32,
    pub first_annotation_token: String,
    pub last_annotation_token: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Log {
    pub token: String,
    pub logfile: String,
    pub vehicle: String,
    pub date_captured: String,
    pub location: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Map {
    pub token: String,
    pub log_tokens: Vec<String>,
    pub category: String,
    pub filename: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub token: String,
    pub timestamp: i64,
    pub prev: String,
    pub next: String,
    pub scene_token: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleAnnotation {
    pub token: String,
    pub sample_token: String,
    pub instance_token: String,
    pub visibility_token: String,
    pub attribute_tokens: Vec<String>,
    /// Box centre in the global frame (m).
    pub translation: [f64; 3],
    /// [width, length, height] (m).
    pub size: [f64; 3],
    /// Box-to-global rotation [w, x, y, z]; the box's length runs along its x axis.
    pub rotation: [f64; 4],
    pub prev: String,
    pub next: String,
    pub num_lidar_pts: i64,
    pub num_radar_pts: i64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleData {
    pub token: String,
    pub sample_token: String,
    pub ego_pose_token: String,
    pub calibrated_sensor_token: String,
    pub timestamp: i64,
    pub fileformat: String,
    pub is_key_frame: bool,
    pub height: u32,
    pub width: u32,
    /// Relative to the data root.
    pub filename: String,
    pub prev: String,
    pub next: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub token: String,
    pub log_token: String,
    pub nbr_samples: u32,
    pub first_sample_token: String,
    pub last_sample_token: String,
    pub name: String,
    pub description: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sensor {
    pub token: String,
    pub channel: String,
    pub modality: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Visibility {
    pub token: String,
    pub level: String,
    pub description: String,
}

/// All 13 tables of one version folder.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Tables {
    pub attribute: Vec<Attribute>,
    pub calibrated_sensor: Vec<CalibratedSensor>,
    pub category: Vec<Category>,
    pub ego_pose: Vec<EgoPose>,
    pub instance: Vec<Instance>,
    pub log: Vec<Log>,
    pub map: Vec<Map>,
    pub sample: Vec<Sample>,
    pub sample_annotation: Vec<SampleAnnotation>,
    pub sample_data: Vec<SampleData>,
    pub scene: Vec<Scene>,
    pub sensor: Vec<Sensor>,
    pub visibility: Vec<Visibility>,
}

// ---- map expansion (v1.3 layout) ----

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapNode {
    pub token: String,
    pub x: f64,
    pub y: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapLine {
    pub token: String,
    pub node_tokens: Vec<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapHole {
    pub node_tokens: Vec<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapPolygon {
    pub token: String,
    pub exterior_node_tokens: Vec<String>,
    #[serde(default)]
    pub holes: Vec<MapHole>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DrivableArea {
    pub token: String,
    pub polygon_tokens: Vec<String>,
}

/// road_divider and lane_divider records (road_divider also names its road segment).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Divider {
    pub token: String,
    pub line_token: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub road_segment_token: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lane_divider_segments: Option<Vec<DividerSegment>>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DividerSegment {
    pub node_token: String,
    pub segment_type: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lane {
    pub token: String,
    pub polygon_token: String,
    pub lane_type: String,
    pub from_edge_line_token: String,
    pub to_edge_line_token: String,
    pub left_lane_divider_segments: Vec<DividerSegment>,
    pub right_lane_divider_segments: Vec<DividerSegment>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LaneConnector {
    pub token: String,
    pub polygon_token: String,
}

/// One piece of a lane centre line: start and end poses [x, y, yaw (rad)], a three-letter
/// shape of L(eft)/S(traight)/R(ight) arcs, their common radius and the three lengths.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArclinePath {
    pub start_pose: [f64; 3],
    pub end_pose: [f64; 3],
    pub shape: String,
    pub radius: f64,
    pub segment_length: [f64; 3],
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Connectivity {
    pub incoming: Vec<String>,
    pub outgoing: Vec<String>,
}

/// The map expansion file. Layers this project does not produce are written as empty lists so
/// that the devkit's `NuScenesMap` finds every key; on import they may be absent.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MapExpansion {
    #[serde(default)]
    pub version: String,
    /// [width, height] of the map (m) measured from the global origin.
    #[serde(default)]
    pub canvas_edge: [f64; 2],
    #[serde(default)]
    pub node: Vec<MapNode>,
    #[serde(default)]
    pub line: Vec<MapLine>,
    #[serde(default)]
    pub polygon: Vec<MapPolygon>,
    #[serde(default)]
    pub drivable_area: Vec<DrivableArea>,
    #[serde(default)]
    pub road_segment: Vec<serde_json::Value>,
    #[serde(default)]
    pub road_block: Vec<serde_json::Value>,
    #[serde(default)]
    pub lane: Vec<Lane>,
    #[serde(default)]
    pub ped_crossing: Vec<serde_json::Value>,
    #[serde(default)]
    pub walkway: Vec<serde_json::Value>,
    #[serde(default)]
    pub stop_line: Vec<serde_json::Value>,
    #[serde(default)]
    pub carpark_area: Vec<serde_json::Value>,
    #[serde(default)]
    pub road_divider: Vec<Divider>,
    #[serde(default)]
    pub lane_divider: Vec<Divider>,
    #[serde(default)]
    pub traffic_light: Vec<serde_json::Value>,
    #[serde(default)]
    pub lane_connector: Vec<LaneConnector>,
    #[serde(default)]
    pub arcline_path_3: BTreeMap<String, Vec<ArclinePath>>,
    #[serde(default)]
    pub connectivity: BTreeMap<String, Connectivity>,
}
