//! nuScenes v1.0 import and export. `import` reads the 13 tables of `ROOT/v1.0-*/`, the six
//! CAM_* key-frame images of each sample and the map expansion of each log's location, and
//! writes the project's data set (docs/dataset.md); `export` writes a world-generated data set
//! in the same schema and folder layout. Shared here: loading + validating the tables (every
//! table present, every foreign key resolving), deterministic tokens, frame conventions, and
//! the write-to-a-temporary-directory-then-rename discipline. Conventions in docs/nuscenes.md.

pub mod export;
pub mod import;
pub mod schema;

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
pub use export::{ExportOptions, ExportSummary, export};
pub use import::{ImportOptions, ImportSummary, import};
pub use schema::{TABLES, Tables};

/// nuScenes' ego frame has its origin at the centre of the rear axle; the project's at the
/// centre of the ego box. The offset (m, along ego x) of the box centre ahead of the rear
/// axle of nuScenes' Renault Zoe (4.084 m long, 0.657 m rear overhang): 4.084 / 2 - 0.657.
pub const REAR_AXLE_TO_CENTER: f64 = 1.385;

/// The project's camera channels (rig order) and the lidar whose ego pose is the sample's.
pub const LIDAR: &str = "LIDAR_TOP";

/// A deterministic 32-hex-digit token from a name (two FNV-1a 64-bit hashes with different
/// offset bases): the same world gives the same tokens, run after run.
pub fn token(name: &str) -> String {
    let fnv = |basis: u64| {
        let mut h = basis;
        for b in name.bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01B3);
        }
        // Final avalanche so that names differing only in their last byte differ everywhere.
        h ^= h >> 33;
        h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
        h ^= h >> 33;
        h
    };
    format!(
        "{:016x}{:016x}",
        fnv(0xCBF2_9CE4_8422_2325),
        fnv(0x6C62_272E_07BB_0142)
    )
}

/// Quaternion [w, x, y, z] of a rotation by `yaw` about z.
pub fn yaw_quat(yaw: f64) -> [f64; 4] {
    let h = 0.5 * yaw;
    [h.cos(), 0.0, 0.0, h.sin()]
}

/// Yaw (rad, about z, x towards y) of a quaternion [w, x, y, z]: the heading of its x axis.
pub fn quat_yaw(q: [f64; 4]) -> f64 {
    let [w, x, y, z] = q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}

use crate::data::{file_err, io};

fn nusc(reason: impl Into<String>) -> Error {
    Error::Nuscenes {
        reason: reason.into(),
    }
}

fn read_table<T: for<'de> serde::Deserialize<'de>>(dir: &Path, name: &str) -> Result<Vec<T>> {
    let path = dir.join(format!("{name}.json"));
    if !path.is_file() {
        return Err(Error::NuscenesMissingTable { path });
    }
    let s = std::fs::read_to_string(&path).map_err(io(&path))?;
    serde_json::from_str(&s)
        .map_err(|e| file_err(&path, format!("not a list of {name} records: {e}")))
}

/// Reads all 13 tables of `root/version/` and checks every foreign key.
pub fn load_tables(root: &Path, version: &str) -> Result<Tables> {
    let dir = root.join(version);
    if !dir.is_dir() {
        return Err(file_err(&dir, "no such nuScenes version folder"));
    }
    // Report a missing table before parsing any, so the error names what is absent.
    for t in TABLES {
        let path = dir.join(format!("{t}.json"));
        if !path.is_file() {
            return Err(Error::NuscenesMissingTable { path });
        }
    }
    let t = Tables {
        attribute: read_table(&dir, "attribute")?,
        calibrated_sensor: read_table(&dir, "calibrated_sensor")?,
        category: read_table(&dir, "category")?,
        ego_pose: read_table(&dir, "ego_pose")?,
        instance: read_table(&dir, "instance")?,
        log: read_table(&dir, "log")?,
        map: read_table(&dir, "map")?,
        sample: read_table(&dir, "sample")?,
        sample_annotation: read_table(&dir, "sample_annotation")?,
        sample_data: read_table(&dir, "sample_data")?,
        scene: read_table(&dir, "scene")?,
        sensor: read_table(&dir, "sensor")?,
        visibility: read_table(&dir, "visibility")?,
    };
    check_foreign_keys(&t)?;
    Ok(t)
}

/// The 13 tables from one JSON object `{"attribute": [...], ..., "visibility": [...]}` (the
/// fuzz entry point of the table reader: the same record parsing and foreign-key check as
/// `load_tables`, without the file system).
pub fn parse_tables(bytes: &[u8]) -> Result<Tables> {
    let v: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(bytes)
        .map_err(|e| nusc(format!("not a JSON object of tables: {e}")))?;
    fn take<T: for<'de> serde::Deserialize<'de>>(
        v: &serde_json::Map<String, serde_json::Value>,
        name: &str,
    ) -> Result<Vec<T>> {
        let t = v.get(name).ok_or_else(|| Error::NuscenesMissingTable {
            path: format!("{name}.json").into(),
        })?;
        serde_json::from_value(t.clone())
            .map_err(|e| nusc(format!("not a list of {name} records: {e}")))
    }
    let t = Tables {
        attribute: take(&v, "attribute")?,
        calibrated_sensor: take(&v, "calibrated_sensor")?,
        category: take(&v, "category")?,
        ego_pose: take(&v, "ego_pose")?,
        instance: take(&v, "instance")?,
        log: take(&v, "log")?,
        map: take(&v, "map")?,
        sample: take(&v, "sample")?,
        sample_annotation: take(&v, "sample_annotation")?,
        sample_data: take(&v, "sample_data")?,
        scene: take(&v, "scene")?,
        sensor: take(&v, "sensor")?,
        visibility: take(&v, "visibility")?,
    };
    check_foreign_keys(&t)?;
    Ok(t)
}

/// Checks that every foreign key of every table resolves (prev/next may be ""); the error
/// names the table, the record, the field and the token.
pub fn check_foreign_keys(t: &Tables) -> Result<()> {
    fn set<'a, I: Iterator<Item = &'a String>>(it: I) -> HashSet<&'a str> {
        it.map(String::as_str).collect()
    }
    let sensor = set(t.sensor.iter().map(|r| &r.token));
    let calib = set(t.calibrated_sensor.iter().map(|r| &r.token));
    let category = set(t.category.iter().map(|r| &r.token));
    let attribute = set(t.attribute.iter().map(|r| &r.token));
    let visibility = set(t.visibility.iter().map(|r| &r.token));
    let ego = set(t.ego_pose.iter().map(|r| &r.token));
    let instance = set(t.instance.iter().map(|r| &r.token));
    let log = set(t.log.iter().map(|r| &r.token));
    let scene = set(t.scene.iter().map(|r| &r.token));
    let sample = set(t.sample.iter().map(|r| &r.token));
    let sd = set(t.sample_data.iter().map(|r| &r.token));
    let ann = set(t.sample_annotation.iter().map(|r| &r.token));
    // (table, record, field, token, target set, target name, may be empty)
    let check = |table: &str,
                 record: &str,
                 field: &str,
                 tok: &str,
                 target: &HashSet<&str>,
                 tname: &str,
                 optional: bool|
     -> Result<()> {
        if (optional && tok.is_empty()) || target.contains(tok) {
            Ok(())
        } else {
            Err(Error::NuscenesForeignKey {
                table: table.into(),
                record: record.into(),
                field: field.into(),
                token: tok.into(),
                target: tname.into(),
            })
        }
    };
    for r in &t.calibrated_sensor {
        check(
            "calibrated_sensor",
            &r.token,
            "sensor_token",
            &r.sensor_token,
            &sensor,
            "sensor",
            false,
        )?;
    }
    for r in &t.instance {
        let c = |f, v: &str, s, n| check("instance", &r.token, f, v, s, n, false);
        c("category_token", &r.category_token, &category, "category")?;
        c(
            "first_annotation_token",
            &r.first_annotation_token,
            &ann,
            "sample_annotation",
        )?;
        c(
            "last_annotation_token",
            &r.last_annotation_token,
            &ann,
            "sample_annotation",
        )?;
    }
    for r in &t.map {
        for l in &r.log_tokens {
            check("map", &r.token, "log_tokens", l, &log, "log", false)?;
        }
    }
    for r in &t.scene {
        let c = |f, v: &str, s, n| check("scene", &r.token, f, v, s, n, false);
        c("log_token", &r.log_token, &log, "log")?;
        c(
            "first_sample_token",
            &r.first_sample_token,
            &sample,
            "sample",
        )?;
        c("last_sample_token", &r.last_sample_token, &sample, "sample")?;
    }
    for r in &t.sample {
        check(
            "sample",
            &r.token,
            "scene_token",
            &r.scene_token,
            &scene,
            "scene",
            false,
        )?;
        check("sample", &r.token, "prev", &r.prev, &sample, "sample", true)?;
        check("sample", &r.token, "next", &r.next, &sample, "sample", true)?;
    }
    for r in &t.sample_data {
        let c = |f, v: &str, s, n, o| check("sample_data", &r.token, f, v, s, n, o);
        c("sample_token", &r.sample_token, &sample, "sample", false)?;
        c("ego_pose_token", &r.ego_pose_token, &ego, "ego_pose", false)?;
        c(
            "calibrated_sensor_token",
            &r.calibrated_sensor_token,
            &calib,
            "calibrated_sensor",
            false,
        )?;
        c("prev", &r.prev, &sd, "sample_data", true)?;
        c("next", &r.next, &sd, "sample_data", true)?;
    }
    for r in &t.sample_annotation {
        let c = |f, v: &str, s, n, o| check("sample_annotation", &r.token, f, v, s, n, o);
        c("sample_token", &r.sample_token, &sample, "sample", false)?;
        c(
            "instance_token",
            &r.instance_token,
            &instance,
            "instance",
            false,
        )?;
        c(
            "visibility_token",
            &r.visibility_token,
            &visibility,
            "visibility",
            true,
        )?;
        for a in &r.attribute_tokens {
            c("attribute_tokens", a, &attribute, "attribute", false)?;
        }
        c("prev", &r.prev, &ann, "sample_annotation", true)?;
        c("next", &r.next, &ann, "sample_annotation", true)?;
    }
    Ok(())
}

/// A directory being written: `path` is a hidden sibling of the destination that is renamed
/// into place by `commit` and removed if dropped before (so a failure leaves nothing behind).
pub(crate) struct Staging {
    pub path: PathBuf,
    dest: PathBuf,
    done: bool,
}

impl Staging {
    /// Fails if `dest` exists and is not an empty directory.
    pub fn new(dest: &Path) -> Result<Staging> {
        if dest.exists() {
            let empty = std::fs::read_dir(dest)
                .map(|mut d| d.next().is_none())
                .unwrap_or(false);
            if !empty {
                return Err(file_err(
                    dest,
                    "already exists and is not an empty directory; choose a new output path",
                ));
            }
        }
        let name = dest
            .file_name()
            .ok_or_else(|| file_err(dest, "output path has no file name"))?
            .to_string_lossy()
            .to_string();
        let parent = dest
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(io(parent))?;
        let path = parent.join(format!(".{name}.partial-{}", std::process::id()));
        if path.exists() {
            std::fs::remove_dir_all(&path).map_err(io(&path))?;
        }
        std::fs::create_dir_all(&path).map_err(io(&path))?;
        Ok(Staging {
            path,
            dest: dest.to_path_buf(),
            done: false,
        })
    }
    pub fn commit(mut self) -> Result<()> {
        if self.dest.exists() {
            // An empty directory (checked in `new`): rename cannot replace it everywhere.
            std::fs::remove_dir(&self.dest).map_err(io(&self.dest))?;
        }
        std::fs::rename(&self.path, &self.dest).map_err(io(&self.dest))?;
        self.done = true;
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// The nuScenes categories the export writes (the world's cars and vans are `vehicle.car`,
/// as nuScenes files vans), with the devkit's descriptions.
pub const CATEGORIES: [(&str, &str); 3] = [
    (
        "vehicle.car",
        "Vehicle designed primarily for personal use, e.g. sedans, hatch-backs, wagons, vans, mini-vans, SUVs and jeeps.",
    ),
    (
        "vehicle.truck",
        "Vehicles primarily designed to haul cargo including pick-ups, lorrys, trucks and semi-tractors.",
    ),
    ("human.pedestrian.adult", "Adult subcategory."),
];

/// The eight nuScenes attributes.
pub const ATTRIBUTES: [(&str, &str); 8] = [
    ("vehicle.moving", "Vehicle is moving."),
    (
        "vehicle.stopped",
        "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    ),
    (
        "vehicle.parked",
        "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    ),
    (
        "cycle.with_rider",
        "There is someone riding a bicycle or motorcycle.",
    ),
    (
        "cycle.without_rider",
        "There is NO rider on a bicycle or motorcycle.",
    ),
    (
        "pedestrian.sitting_lying_down",
        "The human is sitting or lying down.",
    ),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
];

/// The four visibility levels (tokens "1".."4" as in nuScenes).
pub const VISIBILITY: [(&str, &str, &str); 4] = [
    (
        "1",
        "v0-40",
        "visibility of whole object is between 0 and 40%",
    ),
    (
        "2",
        "v40-60",
        "visibility of whole object is between 40 and 60%",
    ),
    (
        "3",
        "v60-80",
        "visibility of whole object is between 60 and 80%",
    ),
    (
        "4",
        "v80-100",
        "visibility of whole object is between 80 and 100%",
    ),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_32_hex_and_distinct() {
        let a = token("sample/seq_00000/0");
        let b = token("sample/seq_00000/1");
        assert_eq!(a.len(), 32);
        assert!(a.chars().all(|c| c.is_ascii_hexdigit()));
        assert_ne!(a, b);
        assert_eq!(a, token("sample/seq_00000/0"));
    }

    #[test]
    fn yaw_quaternion_roundtrip() {
        for k in -12..=12 {
            let y = k as f64 * 0.26;
            let back = quat_yaw(yaw_quat(y));
            let d = (back - y + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            assert!(d.abs() < 1e-12, "{y} -> {back}");
        }
    }
}
