//! Which manikin to load (`--urdf`, `--stature`, ...), where it starts, and the grounded device's
//! calibration (`--calibration`): shared by `serve`, `device-sim` and the other commands.

use super::*;

/// Which manikin to load: a URDF file, or the embedded anthropometric one.
#[derive(clap::Args, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(default)]
pub struct ManikinArgs {
    /// URDF file of the manikin; without it, the embedded anthropometric manikin.
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<PathBuf>,
    /// Multiply every length of the URDF by S on load (deepmimic_humanoid.urdf needs 0.25).
    #[arg(long, value_name = "S", default_value_t = 1.0)]
    pub urdf_scale: f64,
    /// Give the URDF's root link a floating joint `root` (the embedded manikin always has one).
    #[arg(long)]
    pub floating: bool,
    /// Stature of the embedded manikin, in metres.
    #[arg(long, value_name = "M", default_value_t = 1.75)]
    pub stature: f64,
    /// Body mass of the embedded manikin, in kg.
    #[arg(long, value_name = "KG", default_value_t = 75.0)]
    pub mass: f64,
}

impl Default for ManikinArgs {
    fn default() -> Self {
        ManikinArgs::embedded()
    }
}

impl ManikinArgs {
    /// The embedded manikin at the flags' defaults (1.75 m, 75 kg), as the processes load it
    /// when given no manikin flags.
    pub fn embedded() -> ManikinArgs {
        ManikinArgs {
            urdf: None,
            urdf_scale: 1.0,
            floating: false,
            stature: 1.75,
            mass: 75.0,
        }
    }

    /// Loads the manikin; a bad file or number is refused naming its key.
    pub fn load(&self) -> Result<Model, ConfigError> {
        match &self.urdf {
            Some(path) => {
                if !(self.urdf_scale.is_finite() && self.urdf_scale > 0.0) {
                    return Err(refuse(
                        "urdf_scale",
                        format!("{} must be a finite positive number", self.urdf_scale),
                    ));
                }
                let options = LoadOptions {
                    scale: self.urdf_scale,
                    floating_root: self.floating,
                };
                load_urdf_file_with(path, options).map_err(|e| refuse("urdf", e.to_string()))
            }
            None => anthropometry::default_manikin(self.stature, self.mass)
                .map_err(|e| refuse("stature", format!("building the embedded manikin: {e}"))),
        }
    }

    /// The configuration the manikin starts in: standing on z = 0 for the embedded one, neutral for
    /// a URDF.
    pub fn initial_q(&self, model: &Model) -> Vec<f64> {
        match &self.urdf {
            Some(_) => model.neutral(),
            None => anthropometry::standing_configuration(model, self.stature),
        }
    }

    /// The controller of this manikin at its initial configuration, with the default control
    /// points and the engine's default step (no constraints).
    pub fn controller(&self) -> Result<Controller, ConfigError> {
        StepSettings::default().controller(self, None)
    }

    /// Names and initial world poses of the control points (where scripted inputs start).
    pub fn initial_points(&self) -> Result<Vec<(String, Isometry3<f64>)>, ConfigError> {
        let c = self.controller()?;
        Ok(c.point_names()
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), c.point_pose(i)))
            .collect())
    }
}

/// `--calibration` of `serve` and `device-sim` (give both the same text).
#[derive(clap::Args, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(default)]
pub struct CalibrationArgs {
    /// The calibration `T_wd`, device frame to world: the device frame's origin in the world (m)
    /// and the unit quaternion of its rotation, scalar first. The service maps the device's pose
    /// and twist into the world by it and rotates the wrench it sends back into the device frame;
    /// device-sim starts the device at the manikin's right hand expressed in the device frame.
    #[arg(
        long,
        value_name = "X,Y,Z,QW,QX,QY,QZ",
        default_value = "0,0,0,1,0,0,0",
        allow_hyphen_values = true
    )]
    pub calibration: String,
}

impl Default for CalibrationArgs {
    fn default() -> Self {
        CalibrationArgs {
            calibration: "0,0,0,1,0,0,0".to_string(),
        }
    }
}

impl CalibrationArgs {
    /// `T_wd`; bad text is refused saying which value is wrong and why.
    pub fn pose(&self) -> Result<Isometry3<f64>, ConfigError> {
        engine::haptic::parse_calibration(&self.calibration)
            .map_err(|e| refuse("calibration", format!("{:?}: {e}", self.calibration)))
    }
}
