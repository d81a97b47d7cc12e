//! The port's side of a DeviceState: the guard (stale, teleport, second publisher, implausible) and
//! the acceptance of a state, validated once, into the port's one copy of the last sample.

use super::*;

impl HapticPort {
    /// The guard: whether `s`, arriving at `now_ns`, may be used (its content validated first).
    /// Does not change the port.
    pub fn check(&self, s: &DeviceState, now_ns: u64) -> Result<(), DeviceFault> {
        if validate::device_state(s).is_err() {
            return Err(DeviceFault::NonFinite);
        }
        self.guard(s, now_ns)
    }

    /// The guard on a sample whose content the wire validation passed: plausible, fresh, of the
    /// publisher in charge, no teleport.
    pub(super) fn guard(&self, s: &DeviceState, now_ns: u64) -> Result<(), DeviceFault> {
        if !self.plausible(s) {
            return Err(DeviceFault::Implausible);
        }
        let g = &self.config.guard;
        // Too old, or from the future by as much (one monotonic clock on one machine: a state
        // stamped ahead of the service's clock is not of now either).
        if now_ns.abs_diff(s.timestamp_ns) > g.stale_ns {
            return Err(DeviceFault::Stale);
        }
        if let Some(a) = &self.accepted {
            if s.session != a.session && now_ns.saturating_sub(a.rx_ns) < g.release_ns {
                return Err(DeviceFault::SecondPublisher);
            }
        }
        if let Some((session, seq, p)) = self.last_raw {
            if session == s.session && s.seq > seq {
                let gap = (s.seq - seq).min(1000) as f64;
                let x = Vector3::from(s.pose.position_m);
                if (x - p).norm() > g.max_jump_m * gap {
                    return Err(DeviceFault::Teleport);
                }
            }
        }
        Ok(())
    }

    /// Whether the finite sample `s` is physically possible: speeds, applied wrench and position
    /// within the bounds of [`GuardConfig`] (a NaN bound or value fails).
    pub(super) fn plausible(&self, s: &DeviceState) -> bool {
        let g = &self.config.guard;
        let l = &self.config.limits;
        let norm = |x: &[f64]| Vector3::from_column_slice(x).norm();
        let within = |x: f64, max: f64| x <= max;
        // A declared period shorter than the shortest interval the port measures, or longer
        // than a state may be old, is no device's.
        (g.min_interval_ns..=g.stale_ns.max(g.min_interval_ns)).contains(&s.period_ns)
            && within(norm(&s.pose.position_m), g.workspace_radius_m)
            && within(norm(&s.twist[..3]), g.max_speed_m_per_s)
            && within(norm(&s.twist[3..]), g.max_angular_speed_rad_per_s)
            && within(
                norm(&s.applied_wrench[..3]),
                g.wrench_margin * l.max_force_n,
            )
            && within(
                norm(&s.applied_wrench[3..]),
                g.wrench_margin * l.max_torque_nm,
            )
    }

    /// Takes a device state: validates its content ([`HapticPort::check`]), applies the guard,
    /// and if it passes, updates the target, the observer and the controller's α. Returns the
    /// verdict. A caller that has validated the sample already (the service's tick) calls
    /// [`HapticPort::accept_validated`], so each sample is validated once.
    pub fn accept(&mut self, s: &DeviceState, now_ns: u64) -> Result<(), DeviceFault> {
        let verdict = self.check(s, now_ns);
        self.take(s, now_ns, verdict)
    }

    /// [`HapticPort::accept`] for a sample whose content (`shm_types::validate::device_state`)
    /// and sequence the caller checked.
    pub fn accept_validated(&mut self, s: &DeviceState, now_ns: u64) -> Result<(), DeviceFault> {
        let verdict = self.guard(s, now_ns);
        self.take(s, now_ns, verdict)
    }

    /// A sample the caller's wire validation refused as not finite (or a non-unit quaternion):
    /// the command is zeroed and flagged, as [`HapticPort::accept`] does for one.
    pub fn refuse_content(&mut self) {
        self.fault = Some(DeviceFault::NonFinite);
        self.stats.nonfinite += 1;
    }

    /// The rest of an accept, once the guard's `verdict` is known.
    pub(super) fn take(
        &mut self,
        s: &DeviceState,
        now_ns: u64,
        verdict: Result<(), DeviceFault>,
    ) -> Result<(), DeviceFault> {
        // Teleports are measured from the last sample of the same publisher, refused or not.
        // An implausible sample's position is no reference either (it may be 1e9 m away).
        if !matches!(
            verdict,
            Err(DeviceFault::SecondPublisher | DeviceFault::NonFinite | DeviceFault::Implausible)
        ) && s.pose.position_m.iter().all(|x| x.is_finite())
        {
            self.last_raw = Some((s.session, s.seq, Vector3::from(s.pose.position_m)));
        }
        if let Err(f) = verdict {
            self.fault = Some(f);
            let c = match f {
                DeviceFault::NonFinite => &mut self.stats.nonfinite,
                DeviceFault::Stale => &mut self.stats.stale,
                DeviceFault::Teleport => &mut self.stats.teleports,
                DeviceFault::SecondPublisher => &mut self.stats.second_publisher,
                DeviceFault::Implausible => &mut self.stats.implausible,
            };
            *c += 1;
            return Err(f);
        }
        self.fault = None;
        let g = &self.config.guard;
        // A new engagement (first sample, new session after a release or handover, or the same
        // session back after a release): its energy starts at zero.
        let previous = self
            .accepted
            .filter(|a| now_ns.saturating_sub(a.rx_ns) < g.release_ns);
        if previous.is_none() {
            self.observer.reset();
            self.alpha = [0.0; 2];
        }
        // The sample interval, the same in E and in α: between the device timestamps of this
        // and the previous accepted sample (the declared period for the first), bounded.
        let interval_ns = match previous {
            Some(a) if a.session == s.session => s.timestamp_ns.saturating_sub(a.timestamp_ns),
            _ => s.period_ns,
        };
        let dt = interval_ns
            .max(g.min_interval_ns)
            .min(g.stale_ns.max(g.min_interval_ns)) as f64
            * 1e-9;
        let twist = Vec6::from_column_slice(&s.twist);
        let applied = Vec6::from_column_slice(&s.applied_wrench);
        let pc = &self.config.passivity;
        self.observer
            .observe(&applied, &twist, dt, &self.last_coupling, pc);
        let e = [self.observer.linear_j, self.observer.angular_j];
        self.alpha = self.controller.alpha(e, &twist, dt, pc);
        self.accepted = Some(Accepted {
            session: s.session,
            seq: s.seq,
            timestamp_ns: s.timestamp_ns,
            rx_ns: now_ns,
            position: Vector3::from(s.pose.position_m),
            pose_d: pose_from_wire(&s.pose),
            twist,
        });
        Ok(())
    }
}
