//! What device-sim keeps while it runs: the felt force over its window, the carrier of a worn device,
//! the answers it got (fresh, echoing the newest state, repeated) and the felt force's statistics.

use super::*;

/// What the operator felt from `--window-from-s` on, over the periods whose command was timely:
/// fresh (or held for at most two periods), answering one of the last three states, not flagged
/// stale. The others (a stalled process
/// makes them) are left out of the force's figures and counted.
pub(super) struct Window {
    pub(super) from_s: f64,
    /// Felt force of the timely periods, µN (3 significant figures; no memory growth).
    pub(super) forces: Histogram<u64>,
    /// Their count, sum of squares (N²) and largest (N).
    pub(super) n: u64,
    pub(super) sum2: f64,
    pub(super) max_n: f64,
    /// Periods whose command was late (held, answering an older state, or stale).
    pub(super) late: u64,
    /// Timely periods whose command was saturated, had passivity damping, was bounded by a
    /// conflict, or faded for an untracked mount.
    pub(super) saturated: u64,
    pub(super) passivity: u64,
    pub(super) conflict: u64,
    pub(super) mount_untracked: u64,
    /// Lowest observer energy E the commands carried, J.
    pub(super) min_energy_j: f64,
}

impl Window {
    pub(super) fn record(
        &mut self,
        t_s: f64,
        force_n: f64,
        timely: Option<&WrenchCommand>,
        late: bool,
    ) {
        if t_s < self.from_s {
            return;
        }
        let Some(c) = timely.filter(|_| !late) else {
            self.late += 1;
            return;
        };
        self.forces
            .saturating_record((force_n * 1e6).round().max(1.0) as u64);
        self.n += 1;
        self.sum2 += force_n * force_n;
        self.max_n = self.max_n.max(force_n);
        let has = |f: u32| u64::from(c.flags & f != 0);
        self.saturated += has(command_flags::SATURATED);
        self.passivity += has(command_flags::PASSIVITY_ACTIVE);
        self.conflict += has(command_flags::CONFLICT);
        self.mount_untracked += has(command_flags::MOUNT_UNTRACKED);
        self.min_energy_j = self.min_energy_j.min(c.port_energy_j);
    }

    pub(super) fn json(&self) -> serde_json::Value {
        let n = self.n;
        let rms = if n > 0 {
            (self.sum2 / n as f64).sqrt()
        } else {
            0.0
        };
        json!({
            "from_s": self.from_s,
            "timely_periods": n,
            "late_periods": self.late,
            "felt_rms_n": rms,
            "felt_p99_n": if n > 0 { self.forces.value_at_quantile(0.99) as f64 * 1e-6 } else { 0.0 },
            "felt_max_n": self.max_n,
            "saturated_commands": self.saturated,
            "passivity_active_commands": self.passivity,
            "passivity_active_share": if n > 0 { self.passivity as f64 / n as f64 } else { 0.0 },
            "conflict_commands": self.conflict,
            "mount_untracked_commands": self.mount_untracked,
            "min_port_energy_j": self.min_energy_j,
        })
    }
}

/// How the operator's body carries the hand's path: a tracked segment, followed from the
/// MocapFrame stream as the service renders it.
pub(super) struct Carrier {
    pub(super) reader: client::Reader<shm_types::MocapFrame>,
    pub(super) targets: engine::mocap_targets::MocapTargets,
    pub(super) segment: u32,
    /// The segment's pose at the manikin's initial configuration (before any frame).
    pub(super) start: nalgebra::Isometry3<f64>,
    /// Worn: the mount's offset `T_seg,d` (the device frame moves with the segment). Ride: the
    /// carrier's offset `T_seg0⁻¹ T_wd`, the device frame staying at the calibration.
    pub(super) offset: nalgebra::Isometry3<f64>,
    pub(super) worn: bool,
    pub(super) frames: u64,
}

impl Carrier {
    /// The carrier's frame at `now` (ns): the segment's target rendered from the newest frames.
    pub(super) fn frame(&mut self, now: u64) -> engine::haptic::DeviceFrame {
        while let Ok(Some(f)) = self.reader.oldest() {
            if shm_types::validate::mocap_frame(&f).is_ok() {
                self.targets.push(&f, now);
                self.frames += 1;
            }
        }
        self.targets.update(now);
        let (pose, twist) = match self.targets.target(self.segment, now) {
            Some(t) => (t.pose, t.twist),
            None => (self.start, engine::math::Vec6::zeros()),
        };
        let mount = engine::haptic::WornMount {
            segment: self.segment,
            offset: self.offset,
        };
        engine::haptic::DeviceFrame::worn(&pose, &twist, &mount, 1.0)
    }
}

/// The device timestamps of the states published lately, by seq (to put the commands' step
/// index against the device's own clock).
pub(super) const STAMP_RING: usize = 1 << 14;

/// How the service answered the states of this session: one command per state, each echoing the
/// newest state, and the manikin's steps against the device's own timestamps.
#[derive(Default)]
pub(super) struct Answers {
    /// Fresh commands answering this session.
    pub(super) commands: u64,
    /// ... whose echoed seq is the newest state published before they were taken.
    pub(super) echo_newest: u64,
    /// ... whose echoed seq is older.
    pub(super) echo_older: u64,
    /// Fresh commands echoing the same state as the previous fresh command.
    pub(super) repeated: u64,
    pub(super) last_echo: u64,
    /// (step index, device timestamp of the echoed state) of the first and last commands.
    pub(super) first: Option<(u64, u64)>,
    /// The manikin's hand in the first command answering this session (world), m.
    pub(super) first_hand_m: Option<[f64; 3]>,
    pub(super) last: Option<(u64, u64)>,
}

impl Answers {
    pub(super) fn record(&mut self, c: &WrenchCommand, newest_seq: u64, stamps: &[(u64, u64)]) {
        self.commands += 1;
        if c.device_seq == newest_seq {
            self.echo_newest += 1;
        } else {
            self.echo_older += 1;
        }
        if c.device_seq == self.last_echo {
            self.repeated += 1;
        }
        self.last_echo = c.device_seq;
        self.first_hand_m.get_or_insert(c.hand_pose.position_m);
        let (seq, ts) = stamps[c.device_seq as usize % STAMP_RING];
        if seq == c.device_seq {
            self.first.get_or_insert((c.step_index, ts));
            self.last = Some((c.step_index, ts));
        }
    }

    pub(super) fn json(&self) -> serde_json::Value {
        let (steps, device_s) = match (self.first, self.last) {
            (Some(a), Some(b)) => (b.0 - a.0, b.1.saturating_sub(a.1) as f64 * 1e-9),
            _ => (0, 0.0),
        };
        json!({
            "commands": self.commands,
            "first_hand_world_m": self.first_hand_m,
            "echo_newest": self.echo_newest,
            "echo_older": self.echo_older,
            "repeated": self.repeated,
            "steps": steps,
            "device_time_s": device_s,
            // With the service's 1 ms step.
            "sim_over_device_time": if device_s > 0.0 { steps as f64 * 1e-3 / device_s } else { 0.0 },
        })
    }
}

/// What the operator felt and what the service said about the port, over the run.
#[derive(Default)]
pub(super) struct Felt {
    pub(super) commands: u64,
    pub(super) max_force_n: f64,
    pub(super) last_force_n: f64,
    pub(super) min_energy_j: f64,
    pub(super) last_energy_j: f64,
    pub(super) passivity_commands: u64,
    pub(super) max_alpha: f64,
    pub(super) saturated: u64,
    pub(super) rate_limited: u64,
    /// Commands zeroed by the service's guard, whatever the fault (stale included).
    pub(super) faults: u64,
    /// ... of which flagged [`command_flags::DEVICE_STALE`]: the state was too old on arrival or
    /// none came for too long, which a stall of either process (tens of ms) legitimately causes.
    pub(super) stale: u64,
    /// ... of which flagged with another fault (teleport, second publisher, non-finite or
    /// implausible state): none of them follows from a slow moment.
    pub(super) other_faults: u64,
    pub(super) last_seq: u64,
}

impl Felt {
    pub(super) fn record(&mut self, applied: &[f64; 6], c: Option<&WrenchCommand>) {
        let f = (applied[0].powi(2) + applied[1].powi(2) + applied[2].powi(2)).sqrt();
        self.max_force_n = self.max_force_n.max(f);
        self.last_force_n = f;
        let Some(c) = c.filter(|c| c.seq != self.last_seq) else {
            return;
        };
        self.last_seq = c.seq;
        self.commands += 1;
        self.min_energy_j = self.min_energy_j.min(c.port_energy_j);
        self.last_energy_j = c.port_energy_j;
        self.max_alpha = self.max_alpha.max(c.passivity_alpha);
        let count = |flag: u32| u64::from(c.flags & flag != 0);
        self.passivity_commands += count(command_flags::PASSIVITY_ACTIVE);
        self.saturated += count(command_flags::SATURATED);
        self.rate_limited += count(command_flags::RATE_LIMITED);
        let other = command_flags::DEVICE_TELEPORT
            | command_flags::SECOND_PUBLISHER
            | command_flags::DEVICE_NONFINITE
            | command_flags::DEVICE_IMPLAUSIBLE;
        self.faults += count(command_flags::DEVICE_STALE | other);
        self.stale += count(command_flags::DEVICE_STALE);
        self.other_faults += count(other);
    }
}
