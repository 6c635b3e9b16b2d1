//! stub
use super::agents::Snapshot;
use super::town::Town;
use crate::geometry::Rig;
use serde::{Deserialize, Serialize};
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Weather {
    Clear,
}
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Environment {
    pub weather: Weather,
}
pub struct CameraFrame {}
pub fn render(
    _t: &Town,
    _r: &Rig,
    _s: &Snapshot,
    _p: Option<&Snapshot>,
    _e: &Environment,
    _th: usize,
) -> Vec<CameraFrame> {
    vec![]
}
