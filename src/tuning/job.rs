//! Tuning jobs. For now: a recording (ultrasound run plus camera benchmark).

use crate::data::{CameraSample, DataError, UltrasoundRun, parse_camera};

/// A recording: ultrasound run and camera benchmark.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// A label for reports (e.g. the file stem).
    pub name: String,
    /// Ultrasound frames, inputs and header.
    pub run: UltrasoundRun,
    /// Camera samples.
    pub camera: Vec<CameraSample>,
}

impl Recording {
    /// Parses the two CSV texts of `shared/data`.
    pub fn parse(name: &str, ultrasound: &str, camera: &str) -> Result<Self, DataError> {
        Ok(Recording {
            name: name.to_string(),
            run: UltrasoundRun::parse(ultrasound)?,
            camera: parse_camera(camera)?,
        })
    }
}
