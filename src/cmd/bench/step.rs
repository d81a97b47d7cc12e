//! Step cost of the default manikin against contacts, and of synthetic trees against degrees of
//! freedom; instruction counts from callgrind.

use std::path::Path;
use std::process::{Command, Stdio};

use anyhow::{anyhow, Context};
use client::clock::monotonic_ns;
use engine::control::ControlPointSpec;
use engine::math::Vec6;
use engine::model::anthropometry::{default_manikin, standing_configuration};
use engine::model::Model;
use engine::step::{ConstraintConfig, Controller, StepConfig, Target};
use hdrhistogram::Histogram;
use nalgebra::{Isometry3, Translation3, Vector3};

use super::report::{Percentiles, StepCost};
use super::{hist, progress};

/// Which constraint stage a step-cost row runs: issue 19's (sparse rows from the tree factor, the
/// LCP's active-set shortcut, capsules by their segments, box bounds), or the former one (dense
/// rows, every warm start pivoted in, GJK for every pair, bounding spheres only), in the same run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum StagePath {
    Current,
    Former,
}

impl StagePath {
    pub(super) fn name(self) -> &'static str {
        match self {
            StagePath::Current => "current",
            StagePath::Former => "former",
        }
    }

    fn apply(self, cc: &mut ConstraintConfig) {
        let on = self == StagePath::Current;
        cc.sparse_rows = on;
        cc.lcp.active_set_shortcut = on;
        cc.collision.analytic_pairs = on;
        cc.collision.box_bounds = on;
    }
}

/// The case a step-cost row measures.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum StepCase {
    /// No constraint stage.
    Free,
    /// The stage on with nothing within its gap margin: the manikin 0.5 m above the floor, a 1 cm
    /// margin (at 2 cm the pelvis and a thigh come within it as the targets sway), joint limits off:
    /// no row at all, the stage's fixed cost (broad phase over every pair included).
    Clear,
    /// This many contacts (the capacity; the gap margin is widened until that many are found).
    Contacts(usize),
    /// No constraint stage, eq. 3 with three levels (the left foot, then the pelvis and the head,
    /// then the hands) and its energy tank.
    Priority,
    /// The demo's live service, built as `serve --contacts` builds it on its defaults: the
    /// workshop scene (floor, table, wall), joint limits, self-collision, six control points, the
    /// haptic joint damping.
    Live,
}

impl StepCase {
    /// The `--contacts` value of the callgrind role: 0 free, `usize::MAX` clear, `usize::MAX - 1`
    /// the priority levels.
    pub(super) fn code(self) -> usize {
        match self {
            StepCase::Free => 0,
            StepCase::Clear => usize::MAX,
            StepCase::Priority => usize::MAX - 1,
            StepCase::Live => usize::MAX - 2,
            StepCase::Contacts(n) => n,
        }
    }

    pub(super) fn from_code(code: usize) -> StepCase {
        match code {
            0 => StepCase::Free,
            usize::MAX => StepCase::Clear,
            c if c == usize::MAX - 1 => StepCase::Priority,
            c if c == usize::MAX - 2 => StepCase::Live,
            n => StepCase::Contacts(n),
        }
    }

    pub(super) fn label(self) -> String {
        match self {
            StepCase::Free => "free step (no stage)".into(),
            StepCase::Clear => "stage on, nothing near".into(),
            StepCase::Contacts(n) => format!("{n} contacts"),
            StepCase::Priority => "three priority levels, tank (no stage)".into(),
            StepCase::Live => "the demo's live set-up (`serve --contacts`)".into(),
        }
    }
}

/// The default manikin standing, 5 control points, and `contacts` contacts (0: constraints off),
/// with issue 19's constraint stage. The contact capacity is `contacts`; the gap margin is widened
/// until at least that many pairs are found, so the LCP has `contacts` contact rows (plus
/// joint-limit rows).
pub(super) fn default_controller(contacts: usize) -> anyhow::Result<(Controller, f64)> {
    case_controller(StepCase::from_code(contacts), StagePath::Current)
}

/// The gap margin of [`StepCase::Clear`] (m).
const CLEAR_MARGIN: f64 = 0.01;

/// The benchmark controller of `case` with the constraint stage of `path`, and its gap margin.
pub(super) fn case_controller(
    case: StepCase,
    path: StagePath,
) -> anyhow::Result<(Controller, f64)> {
    if case == StepCase::Live {
        if path == StagePath::Former {
            anyhow::bail!("the live set-up is timed with the current stage only");
        }
        let config = service::config::ServiceConfig {
            contacts: true,
            ..Default::default()
        };
        let c = config
            .build()
            .map_err(|e| anyhow!("the live set-up: {e}"))?
            .controller;
        return Ok((c, 0.0));
    }
    let build = |margin: f64| -> anyhow::Result<Controller> {
        let model = default_manikin(1.75, 75.0).map_err(|e| anyhow!("default manikin: {e}"))?;
        let mut cfg = StepConfig::default_for(&model);
        cfg.control_points.truncate(5);
        let mut q0 = standing_configuration(&model, 1.75);
        match case {
            StepCase::Free | StepCase::Live => {}
            StepCase::Priority => {
                cfg.priority = Some(engine::control::TaskPriority {
                    levels: vec![
                        vec!["left_foot".into()],
                        vec!["pelvis".into(), "head".into()],
                    ],
                    projection: engine::control::NullSpaceProjection::Weighted,
                    tank: Some(engine::control::EnergyTank::default()),
                });
            }
            StepCase::Clear => {
                // The root's z (q is [x, y, z, quaternion, ...]).
                q0[2] += 0.5;
                let mut cc = ConstraintConfig::default_workshop();
                cc.joint_limits = false;
                cc.collision.margin = margin;
                path.apply(&mut cc);
                cfg.constraints = Some(cc);
            }
            StepCase::Contacts(n) => {
                let mut cc = ConstraintConfig::default_workshop();
                cc.collision.capacity = n;
                cc.collision.margin = margin;
                path.apply(&mut cc);
                cfg.constraints = Some(cc);
            }
        }
        cfg.q0 = Some(q0);
        Controller::new(model, cfg).context("building the benchmark controller")
    };
    let contacts = match case {
        StepCase::Free | StepCase::Priority | StepCase::Live => return Ok((build(0.0)?, 0.0)),
        StepCase::Clear => return Ok((build(CLEAR_MARGIN)?, CLEAR_MARGIN)),
        StepCase::Contacts(n) => n,
    };
    let margins = [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.8];
    for (i, &m) in margins.iter().enumerate() {
        let mut c = build(m)?;
        let mut d = Driver::new(&c);
        for _ in 0..5 {
            d.step(&mut c);
        }
        let r = c.outputs().constraints;
        if r.contacts + r.overflow >= contacts || i + 1 == margins.len() {
            return Ok((build(m)?, m));
        }
    }
    Ok((build(0.02)?, 0.02))
}

/// Moving targets around the control points' initial poses (as benches/step.rs).
pub(super) struct Driver {
    base: Vec<Isometry3<f64>>,
    targets: Vec<Target>,
    k: u64,
}

impl Driver {
    fn new(c: &Controller) -> Driver {
        let n = c.point_names().len();
        Driver {
            base: (0..n).map(|i| c.point_pose(i)).collect(),
            targets: vec![Target::off(); n],
            k: 0,
        }
    }

    fn step(&mut self, c: &mut Controller) {
        self.k += 1;
        let s = (self.k as f64 * 1e-3).sin() * 0.05;
        for (t, b) in self.targets.iter_mut().zip(&self.base) {
            *t = Target {
                pose: Isometry3::from_parts(
                    Translation3::from(b.translation.vector + Vector3::new(s, s, 0.0)),
                    b.rotation,
                ),
                twist: Vec6::zeros(),
                weight: 1.0,
            };
        }
        std::hint::black_box(c.step(&self.targets));
    }
}

pub(super) struct StepStats {
    pub(super) time: Histogram<u64>,
    pub(super) iterations_sum: u64,
    pub(super) iterations_max: u64,
    pub(super) contacts_sum: u64,
    pub(super) active_sum: u64,
    pub(super) rows_sum: u64,
    pub(super) samples: u64,
    pub(super) allocations: u64,
}

pub(super) fn time_steps(c: &mut Controller, n: usize) -> anyhow::Result<StepStats> {
    let mut d = Driver::new(c);
    for _ in 0..(n / 10).max(10) {
        d.step(c);
    }
    let mut s = StepStats {
        time: hist()?,
        iterations_sum: 0,
        iterations_max: 0,
        contacts_sum: 0,
        active_sum: 0,
        rows_sum: 0,
        samples: 0,
        allocations: 0,
    };
    service::alloc_count::count_allocations_on_this_thread(true);
    let a0 = service::alloc_count::system_calls();
    for _ in 0..n {
        let t = monotonic_ns();
        d.step(c);
        let dt = monotonic_ns().saturating_sub(t).max(1);
        s.time.saturating_record(dt);
        let r = c.outputs().constraints;
        s.iterations_sum += r.iterations as u64;
        s.iterations_max = s.iterations_max.max(r.iterations as u64);
        s.contacts_sum += r.contacts as u64;
        s.active_sum += r.active_rows as u64;
        s.rows_sum += r.rows as u64;
        s.samples += 1;
    }
    s.allocations = service::alloc_count::system_calls().saturating_sub(a0);
    service::alloc_count::count_allocations_on_this_thread(false);
    Ok(s)
}

/// The report's row of `s`, measured with `contacts` contacts wanted at gap margin `margin`; no
/// instruction count yet.
pub(super) fn step_cost(case: StepCase, path: StagePath, margin: f64, s: &StepStats) -> StepCost {
    let n = s.samples.max(1) as f64;
    StepCost {
        case: case.label(),
        path: path.name(),
        contacts: match case {
            StepCase::Contacts(n) => n,
            _ => 0,
        },
        gap_margin_m: margin,
        steps: s.samples,
        time_us: Percentiles::of(&s.time),
        contacts_mean: s.contacts_sum as f64 / n,
        lcp_rows_mean: s.rows_sum as f64 / n,
        active_rows_mean: s.active_sum as f64 / n,
        iterations_mean: s.iterations_sum as f64 / n,
        iterations_max: s.iterations_max,
        allocations: s.allocations,
        instructions_per_step: None,
    }
}

/// The hidden `--role steps`: build the controller and run N steps, nothing else.
pub(super) fn role_steps(steps: u64, contacts: usize, former: bool) -> anyhow::Result<()> {
    let path = if former {
        StagePath::Former
    } else {
        StagePath::Current
    };
    let (mut c, _) = case_controller(StepCase::from_code(contacts), path)?;
    let mut d = Driver::new(&c);
    for _ in 0..steps {
        d.step(&mut c);
    }
    std::hint::black_box(c.outputs().step_index);
    Ok(())
}

pub(super) fn callgrind_total(
    exe: &Path,
    out: &Path,
    steps: u64,
    contacts: usize,
    former: bool,
) -> anyhow::Result<u64> {
    let file = out.join(format!("callgrind.{contacts}.{former}.{steps}.out"));
    let status = Command::new("valgrind")
        .arg("--tool=callgrind")
        .arg(format!("--callgrind-out-file={}", file.display()))
        .arg(exe)
        .args(["bench", "--role", "steps", "--steps"])
        .arg(steps.to_string())
        .arg("--contacts")
        .arg(contacts.to_string())
        .args(former.then_some("--former"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .context("starting valgrind")?;
    if !status.success() {
        anyhow::bail!("valgrind exited with {status}");
    }
    let text =
        std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let _ = std::fs::remove_file(&file);
    text.lines()
        .find_map(|l| {
            l.strip_prefix("summary:")
                .or_else(|| l.strip_prefix("totals:"))
                .and_then(|r| r.split_whitespace().next())
                .and_then(|n| n.parse::<u64>().ok())
        })
        .ok_or_else(|| anyhow!("no instruction total in {}", file.display()))
}

pub(super) fn have_valgrind() -> bool {
    Command::new("valgrind")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Instructions per step: (run of N steps − run of 0 steps) / N; `None` when callgrind fails.
pub(super) fn instructions_per_step(
    exe: &Path,
    out: &Path,
    steps: u64,
    contacts: usize,
    former: bool,
) -> Option<f64> {
    let r = callgrind_total(exe, out, steps, contacts, former)
        .and_then(|full| Ok((full, callgrind_total(exe, out, 0, contacts, former)?)));
    match r {
        Ok((full, empty)) => Some(full.saturating_sub(empty) as f64 / steps.max(1) as f64),
        Err(e) => {
            progress(&format!("callgrind failed ({e:#}); no instruction count"));
            None
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Scaling

/// The synthetic trees of `engine::model::synthetic_tree`.
pub(super) fn synthetic(branches: usize, depth: usize) -> anyhow::Result<Model> {
    engine::model::synthetic_tree(branches, depth).map_err(|e| anyhow!("synthetic model: {e}"))
}

/// Five control points on a synthetic tree: the chain tips, then points further up the chains.
pub(super) fn synthetic_controller(branches: usize, depth: usize) -> anyhow::Result<Controller> {
    let m = synthetic(branches, depth)?;
    let mut cfg = StepConfig::default_for(&m);
    let last = depth * 3 - 1;
    for i in 0..5 {
        let b = i % branches;
        let d = last.saturating_sub((i / branches) * 2);
        let link = format!("b{b}_{d}");
        cfg.control_points.push(ControlPointSpec {
            name: format!("p{i}"),
            link,
            offset: Isometry3::identity(),
            stiffness: Vec6::repeat(500.0),
            coupling_damping: Vec6::repeat(20.0),
        });
    }
    cfg.q0 = Some(m.neutral());
    Controller::new(m, cfg).context("building a synthetic controller")
}

/// Least-squares slope of log y against log x.
pub(super) fn loglog_slope(points: &[(f64, f64)]) -> f64 {
    let p: Vec<(f64, f64)> = points
        .iter()
        .filter(|(x, y)| *x > 0.0 && *y > 0.0)
        .map(|(x, y)| (x.ln(), y.ln()))
        .collect();
    let n = p.len() as f64;
    if p.len() < 2 {
        return 0.0;
    }
    let (mx, my) = (
        p.iter().map(|q| q.0).sum::<f64>() / n,
        p.iter().map(|q| q.1).sum::<f64>() / n,
    );
    let sxx: f64 = p.iter().map(|q| (q.0 - mx).powi(2)).sum();
    let sxy: f64 = p.iter().map(|q| (q.0 - mx) * (q.1 - my)).sum();
    if sxx > 0.0 {
        sxy / sxx
    } else {
        0.0
    }
}
