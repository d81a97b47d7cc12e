//! The calibration `T_wd` of a grounded device: its text form, read and written.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

/// Why a calibration text was refused (see [`parse_calibration`]).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// Not seven values.
    #[error(
        "expected 7 numbers `X,Y,Z,QW,QX,QY,QZ` (the device frame's origin in the world, m, then \
         the unit quaternion of its rotation, scalar first), got {0}"
    )]
    Count(usize),
    /// A value does not parse as a number.
    #[error("value {index} ({name}) `{text}` is not a number")]
    NotANumber {
        /// 1-based position of the value.
        index: usize,
        /// Its name, `X` ... `QZ`.
        name: &'static str,
        /// The text that did not parse.
        text: String,
    },
    /// A value is NaN or infinite.
    #[error("value {index} ({name}) is {value}: every value must be finite")]
    NonFinite {
        /// 1-based position of the value.
        index: usize,
        /// Its name, `X` ... `QZ`.
        name: &'static str,
        /// The value read (NaN or infinite).
        value: f64,
    },
    /// The quaternion is not of unit norm.
    #[error(
        "the quaternion (QW,QX,QY,QZ) has norm {norm}, not 1: give a unit quaternion (within {tol:e})"
    )]
    NotUnit {
        /// The quaternion's norm.
        norm: f64,
        /// The tolerance, [`CALIBRATION_UNIT_TOLERANCE`].
        tol: f64,
    },
}

/// How far from 1 a calibration quaternion's norm may be (printing it with 7 significant digits
/// is enough); it is then normalised.
pub const CALIBRATION_UNIT_TOLERANCE: f64 = 1e-6;

/// Parses the calibration `T_wd` (device frame to world) from `X,Y,Z,QW,QX,QY,QZ`: the device
/// frame's origin in the world (m), then the unit quaternion of its rotation, scalar first.
/// Commas and/or white space separate the values. A quaternion whose norm is off by more than
/// [`CALIBRATION_UNIT_TOLERANCE`] is refused rather than silently normalised: it is a typo, not a
/// rounding error.
pub fn parse_calibration(text: &str) -> Result<Isometry3<f64>, CalibrationError> {
    const NAMES: [&str; 7] = ["X", "Y", "Z", "QW", "QX", "QY", "QZ"];
    let parts: Vec<&str> = text
        .split(|c: char| c == ',' || c.is_whitespace())
        .filter(|p| !p.is_empty())
        .collect();
    if parts.len() != 7 {
        return Err(CalibrationError::Count(parts.len()));
    }
    let mut v = [0.0; 7];
    for (i, (p, slot)) in parts.iter().zip(v.iter_mut()).enumerate() {
        let x: f64 = p.parse().map_err(|_| CalibrationError::NotANumber {
            index: i + 1,
            name: NAMES[i],
            text: p.to_string(),
        })?;
        if !x.is_finite() {
            return Err(CalibrationError::NonFinite {
                index: i + 1,
                name: NAMES[i],
                value: x,
            });
        }
        *slot = x;
    }
    let q = Quaternion::new(v[3], v[4], v[5], v[6]);
    let norm = q.norm();
    if (norm - 1.0).abs() > CALIBRATION_UNIT_TOLERANCE {
        return Err(CalibrationError::NotUnit {
            norm,
            tol: CALIBRATION_UNIT_TOLERANCE,
        });
    }
    Ok(Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::new_normalize(q),
    ))
}

/// `T_wd` as `X,Y,Z,QW,QX,QY,QZ`, the text [`parse_calibration`] reads back.
pub fn format_calibration(t: &Isometry3<f64>) -> String {
    let p = t.translation.vector;
    let q = t.rotation.quaternion();
    format!("{},{},{},{},{},{},{}", p.x, p.y, p.z, q.w, q.i, q.j, q.k)
}
