//! The real-time loop around [`Controller::step`]: it owns the clock, the ports and the process's
//! real-time settings; `step` stays a pure function of its inputs.
//!
//! Two clockings. `Timer`: absolute deadlines `t0 + k·T` on `CLOCK_MONOTONIC` (`T = 1/--rate-hz`),
//! sleep to just before the deadline and spin the rest; a tick that ends after the next deadline
//! counts the deadlines it missed as overruns and the schedule skips them (no catch-up burst).
//! `Device`: each DeviceState is answered at once; the wake-up is blocking on the driver's iceoryx2
//! event, busy-polling, blocking with a spin window around the next expected sample, or the
//! hybrid (sleep on the clock to just before the expected sample, then busy-poll). A state
//! earlier than half its declared period after the last answered one waits to its allowed time
//! (`tick::RateGate`: counted; the newest state then is answered), so a flood never makes the
//! loop spin.
//!
//! **The force before the step, any rate.** Each tick first publishes the command answering the
//! newest device state, made from it and the manikin's current state (`Tick::command`, eq. 9 at
//! the hand as the last step left it), and only then steps the manikin. The manikin keeps its own
//! fixed 1 ms step (`tick::SimClock`) and steps as often as the driving clock demands: the timer's
//! deadlines, or the device's timestamps. A 4 kHz device gets a command per state and the manikin
//! steps every fourth; a 250 Hz one steps it four times per state. Chosen over a step of the real
//! period because the step's stability (RKMK4 on eq. 10 with the coupling's stiffness, the
//! contacts' LCP with its rest gap) and its energy ledger are made for a fixed `dt`, a replay is
//! bit-for-bit only with a fixed `dt`, and the step's cost (18.5 µs free, 163 µs with 64 contacts)
//! does not have to scale with the device's rate.
//!
//! Everything the tick needs is allocated before the first tick (histograms, targets, ports); the
//! tick records counters and flags, never a log line. Diagnostics go out at 10 Hz. Dead nodes of
//! crashed processes are removed at start and by a housekeeping thread with its own node, so the
//! filesystem walk never runs on the loop thread. SIGINT/SIGTERM end the loop after the current
//! tick; the last command is a zero wrench flagged safe-stop.

mod realtime;

pub use realtime::prepare_realtime;

use core::time::Duration;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use hdrhistogram::Histogram;
use shm_types::{clock_mode, wake_mode, Diagnostics, Percentiles, ServiceConfigText};

use crate::alloc_count::{count_allocations_on_this_thread, system_calls, use_pool_on_this_thread};
use crate::alloc_pool::POOL;
use crate::endpoints::{self, ConfigPublisher, Endpoints, OpenError};
use crate::tick::{RateGate, Tick, TooLarge, MIN_DEVICE_PERIOD_NS};
use engine::haptic::PortConfig;
use engine::mocap_targets::MocapTiming;
use engine::step::Controller;
use shm_types::ipc::clock::{monotonic_ns, new_session, sleep_until_ns, spin_until_ns};
use shm_types::ipc::signal::termination_requested;

// ---------------------------------------------------------------------------------------------
// Configuration

/// What drives the loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClockMode {
    /// The service's own absolute deadlines.
    Timer,
    /// Each DeviceState triggers a step.
    Device,
}

/// How the loop waits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WakeStrategy {
    /// Timer: sleep to the deadline minus `spin_us`, spin the rest. Device: block on the event.
    Block,
    /// Busy-poll (costs a whole core).
    Poll,
    /// Device: block until `spin_us` before the next expected sample, busy-poll until `spin_us`
    /// after it, then block again. Timer: as `Block`.
    SpinWindow,
    /// Device: sleep on the clock (not on the event; timer slack 1 ns) until `spin_us` plus the
    /// 90th percentile of the sleeps' overshoot before the next expected sample (the last one's
    /// timestamp plus its declared `period_ns`), then busy-poll until it comes, at most half a
    /// period past the expected time, then block on the event. The sample is taken by a poll, as
    /// in `Poll`, while the CPU is spent only from shortly before it is due. Timer: as `Block`.
    Hybrid,
}

/// Settings of a run.
#[derive(Clone, Debug)]
pub struct RunConfig {
    /// Instance prefix (iceoryx2 domain and service-name root).
    pub prefix: String,
    /// Clocking.
    pub clock: ClockMode,
    /// Wake-up strategy.
    pub wake: WakeStrategy,
    /// Tick rate of the timer clock, Hz.
    pub rate_hz: f64,
    /// Spin margin (timer) or half window (device spin-window), µs.
    pub spin_us: u64,
    /// The haptic port: calibration, rate limits, passivity observer and controller, guard.
    pub haptic: PortConfig,
    /// Stop after this long (None: until SIGINT/SIGTERM).
    pub duration: Option<Duration>,
    /// Try `mlockall`.
    pub lock_memory: bool,
    /// Pin the loop thread to this CPU.
    pub cpu: Option<usize>,
    /// Ask for SCHED_FIFO at this priority.
    pub fifo_priority: Option<i32>,
    /// How often the housekeeping thread removes dead nodes.
    pub cleanup_interval: Duration,
    /// Whether [`CountingAllocator`] is the global allocator.
    pub count_allocations: bool,
    /// Serve the loop thread's allocations from the fixed pool ([`crate::alloc_pool`]; needs
    /// [`CountingAllocator`]). Off only to measure the loop without it.
    pub alloc_pool: bool,
    /// Mocap older than this counts as disconnected: its targets hold and fade out.
    pub mocap_timeout: Duration,
    /// How long the mocap targets take to fade out after the timeout, or in at the first frame
    /// (their weight ramps, so the commanded force does not jump).
    pub mocap_fade: Duration,
    /// The configuration's JSON the housekeeping thread publishes on
    /// [`shm_types::topology::SERVICE_CONFIG`] (none: nothing published).
    pub published_config: Option<String>,
    /// How often the loop publishes a keyframe besides one when a reader attaches (None: only
    /// then).
    pub keyframe_every: Option<Duration>,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            prefix: shm_types::topology::DEFAULT_PREFIX.to_string(),
            clock: ClockMode::Timer,
            wake: WakeStrategy::Hybrid,
            rate_hz: 1000.0,
            spin_us: 50,
            haptic: PortConfig::default(),
            duration: None,
            lock_memory: true,
            cpu: None,
            fifo_priority: None,
            cleanup_interval: Duration::from_secs(1),
            count_allocations: false,
            alloc_pool: true,
            mocap_timeout: Duration::from_millis(500),
            mocap_fade: Duration::from_millis(300),
            published_config: None,
            keyframe_every: Some(Duration::from_secs(5)),
        }
    }
}

/// Why a run could not start.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A setting is out of range.
    #[error("{0}")]
    Config(String),
    /// The ports could not be opened.
    #[error(transparent)]
    Ports(#[from] OpenError),
    /// The manikin has more links or control points than the wire types hold.
    #[error(transparent)]
    TooLarge(#[from] TooLarge),
}

/// What the real-time preparation achieved, in sentences for the operator.
#[derive(Clone, Debug, Default)]
pub struct RealtimeReport {
    /// `mlockall` succeeded.
    pub memory_locked: bool,
    /// SCHED_FIFO granted.
    pub realtime_scheduling: bool,
    /// The loop thread is pinned.
    pub pinned: bool,
    /// One sentence per attempt.
    pub messages: Vec<String>,
}

/// The end of a run.
#[derive(Clone, Debug)]
pub struct RunSummary {
    /// The last Diagnostics (also published).
    pub diagnostics: Diagnostics,
    /// Real-time preparation.
    pub realtime: RealtimeReport,
    /// Failures to send or receive (counted, not fatal).
    pub port_errors: u64,
    /// Keyframes published (one per reader that attached, and periodic ones while read).
    pub keyframes: u64,
    /// Keyframes not published because the tick's state did not fit one (should stay 0).
    pub keyframe_errors: u64,
    /// The manikin's clock against the driving clock, and the commands.
    pub clock: ClockSummary,
}

/// How the manikin's own 1 ms clock followed the clock driving the loop, and how the commands
/// were made.
#[derive(Clone, Copy, Debug, Default)]
pub struct ClockSummary {
    /// Commands published (one per device state answered, or per timer tick), safe-stop aside.
    pub commands: u64,
    /// Steps of the manikin.
    pub steps: u64,
    /// Steps owed but skipped (the loop fell behind; no catch-up burst).
    pub skipped_steps: u64,
    /// Times the manikin's clock re-anchored after the device was silent.
    pub reanchors: u64,
    /// Time of the driving clock the manikin did not live (skipped steps, gaps), ms.
    pub lost_ms: f64,
    /// Device states that came earlier than half their declared period after the last answered
    /// one (device clock): each waited to its allowed time or was superseded.
    pub rate_limited_states: u64,
    /// From the wake-up to the command published, µs.
    pub command_latency_us: Percentiles,
    /// Device states already waiting when the hybrid's sleep ended (`--wake hybrid`): each was
    /// answered late by the rest of the sleep, as with `--wake block`.
    pub states_during_sleep: u64,
    /// Soft engage ramps begun (attach, reattach, return from a zero-force command).
    pub engages: u64,
}

// ---------------------------------------------------------------------------------------------
// The loop

const DIAGNOSTICS_PERIOD_NS: u64 = 100_000_000;

fn percentiles(h: &Histogram<u64>) -> Percentiles {
    if h.is_empty() {
        return Percentiles::default();
    }
    let us = |ns: u64| ns as f64 / 1000.0;
    Percentiles {
        p50: us(h.value_at_quantile(0.5)),
        p99: us(h.value_at_quantile(0.99)),
        p999: us(h.value_at_quantile(0.999)),
        max: us(h.max()),
    }
}

fn cpu_time_ns() -> u64 {
    // SAFETY: a zeroed rusage is valid; getrusage writes into it.
    let mut u: libc::rusage = unsafe { core::mem::zeroed() };
    // SAFETY: valid out-pointer.
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
    let tv = |t: libc::timeval| t.tv_sec as u64 * 1_000_000_000 + t.tv_usec as u64 * 1000;
    tv(u.ru_utime) + tv(u.ru_stime)
}

/// The clock the loop reads: `CLOCK_MONOTONIC` in the service, injected so that the loop's reads
/// are in one place (the pure tick reads none).
pub trait Clock {
    /// Now, ns.
    fn now_ns(&self) -> u64;
}

/// `CLOCK_MONOTONIC` (the timestamp clock of every sample).
#[derive(Clone, Copy, Debug, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now_ns(&self) -> u64 {
        monotonic_ns()
    }
}

/// The publishing shell around the pure [`Tick`]: the clock, the endpoints, the wake-up, timing
/// histograms and diagnostics.
struct Loop<C: Clock> {
    clock: C,
    tick: Tick,
    ports: Endpoints,
    config: RunConfig,
    step_hist: Histogram<u64>,
    late_hist: Histogram<u64>,
    /// From the wake-up to the command published (the force before the step), ns.
    command_hist: Histogram<u64>,
    /// See [`ClockSummary::states_during_sleep`].
    states_during_sleep: u64,
    /// The device clock's rate limit.
    gate: RateGate,
    session: u64,
    diagnostics_seq: u64,
    overruns: u64,
    late_ticks: u64,
    port_errors: u64,
    dead_nodes: Arc<AtomicU64>,
    window_start_ns: u64,
    window_ticks: u64,
    window_cpu_ns: u64,
    next_diagnostics_ns: u64,
    allocations_at_start: u64,
    pool_served_at_start: u64,
    pool_exhausted_at_start: u64,
    /// Whether the loop thread's allocations come from the pool.
    pooled: bool,
    last_diagnostics: Diagnostics,
    realtime: RealtimeReport,
    /// The configuration's sample, for the housekeeping thread.
    config_text: Option<Box<ServiceConfigText>>,
    /// When the next periodic keyframe is due (loop clock, ns).
    next_keyframe_ns: u64,
    /// Keyframes published, and those the tick's state did not fit.
    keyframes: u64,
    keyframe_errors: u64,
}

impl<C: Clock> Loop<C> {
    fn new(
        clock: C,
        controller: Controller,
        ports: Endpoints,
        config: RunConfig,
    ) -> Result<Loop<C>, RunError> {
        let hist = || {
            Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3)
                .map_err(|e| RunError::Config(format!("cannot size the latency histograms: {e}")))
        };
        let now = clock.now_ns();
        let session = new_session();
        let timing = MocapTiming {
            timeout_ns: config.mocap_timeout.as_nanos() as u64,
            fade_ns: config.mocap_fade.as_nanos() as u64,
        };
        let tick = Tick::new(controller, config.haptic, timing, session)?;
        let config_text = match &config.published_config {
            Some(json) => Some(Box::new(ServiceConfigText::new(session, json).ok_or_else(
                || {
                    RunError::Config(format!(
                        "the configuration's JSON is {} bytes, more than the {} a sample holds",
                        json.len(),
                        shm_types::MAX_CONFIG_TEXT
                    ))
                },
            )?)),
            None => None,
        };
        Ok(Loop {
            config_text,
            clock,
            tick,
            step_hist: hist()?,
            late_hist: hist()?,
            command_hist: hist()?,
            states_during_sleep: 0,
            gate: RateGate::default(),
            session,
            diagnostics_seq: 0,
            overruns: 0,
            late_ticks: 0,
            port_errors: 0,
            dead_nodes: Arc::new(AtomicU64::new(ports.dead_nodes_cleaned_at_start())),
            window_start_ns: now,
            window_ticks: 0,
            window_cpu_ns: cpu_time_ns(),
            next_diagnostics_ns: now + DIAGNOSTICS_PERIOD_NS,
            next_keyframe_ns: now,
            keyframes: 0,
            keyframe_errors: 0,
            allocations_at_start: 0,
            pool_served_at_start: 0,
            pool_exhausted_at_start: 0,
            pooled: false,
            last_diagnostics: Diagnostics::default(),
            realtime: RealtimeReport::default(),
            ports,
            config,
        })
    }

    fn take_mocap(&mut self, now: u64) {
        match self.ports.take_mocap() {
            Ok(Some(f)) => self.tick.accept_mocap(&f, now),
            Ok(None) => {}
            Err(_) => self.port_errors += 1,
        }
    }

    /// One tick: the command answering the newest inputs, published before the manikin steps;
    /// then the steps its own 1 ms clock owes at `t_ns` of the driving clock (the timer's
    /// deadline, or the device's timestamp), at most `max_steps`, and the avatar state if it
    /// stepped. `device_rejected` flags the command when this tick's device input was refused.
    fn tick(&mut self, woke_ns: u64, t_ns: u64, max_steps: u32, device_rejected: bool) {
        let (ports, clock, hist, errors) = (
            &mut self.ports,
            &self.clock,
            &mut self.command_hist,
            &mut self.port_errors,
        );
        // The tick's order is the tick's own (`Tick::answer`): the command is published here,
        // before the manikin steps.
        let steps = self
            .tick
            .answer(woke_ns, t_ns, max_steps, device_rejected, |command| {
                command.timestamp_ns = clock.now_ns();
                if ports.publish_command(command).is_err() {
                    *errors += 1;
                }
                let published = clock.now_ns();
                hist.saturating_record(published.saturating_sub(woke_ns).max(1));
            });
        if steps > 0 {
            let tick = &mut self.tick;
            if self
                .ports
                .publish_avatar(|a| tick.fill_avatar(a, woke_ns))
                .is_err()
            {
                self.port_errors += 1;
            }
            self.window_ticks += u64::from(steps);
        }
        let end = self.clock.now_ns();
        self.step_hist
            .saturating_record(end.saturating_sub(woke_ns).max(1));
    }

    fn record_lateness(&mut self, lateness_ns: u64, period_ns: u64) {
        self.late_hist.saturating_record(lateness_ns.max(1));
        if lateness_ns > period_ns / 4 {
            self.late_ticks += 1;
        }
    }

    /// Diagnostics at 10 Hz and, between two ticks, the keyframe when one is due.
    fn diagnostics_if_due(&mut self, now: u64) {
        if now >= self.next_diagnostics_ns {
            self.next_diagnostics_ns = now + DIAGNOSTICS_PERIOD_NS;
            self.publish_diagnostics(now);
            let attached = self.ports.keyframe_reader_attached();
            self.keyframe_if_due(now, attached);
        }
    }

    /// Publishes a keyframe of the tick's state (the state after the last tick: the loop calls it
    /// between ticks) when a reader attached (looked for with the diagnostics, so within 100 ms)
    /// or, while a reader is attached, every `keyframe_every`.
    fn keyframe_if_due(&mut self, now: u64, attached: bool) {
        let periodic = self
            .config
            .keyframe_every
            .is_some_and(|_| now >= self.next_keyframe_ns && self.ports.has_keyframe_readers());
        if !(attached || periodic) {
            return;
        }
        if let Some(every) = self.config.keyframe_every {
            self.next_keyframe_ns = now + every.as_nanos() as u64;
        }
        let tick = &self.tick;
        match self
            .ports
            .publish_keyframe(|kf| tick.save_keyframe(kf).is_ok())
        {
            Ok(true) => self.keyframes += 1,
            Ok(false) => self.keyframe_errors += 1,
            Err(_) => self.port_errors += 1,
        }
    }

    fn publish_diagnostics(&mut self, now: u64) {
        let window_ns = now.saturating_sub(self.window_start_ns).max(1);
        let cpu = cpu_time_ns();
        let tick_rate_hz = self.window_ticks as f64 * 1e9 / window_ns as f64;
        let cpu_share = cpu.saturating_sub(self.window_cpu_ns) as f64 / window_ns as f64;
        self.window_start_ns = now;
        self.window_ticks = 0;
        self.window_cpu_ns = cpu;
        self.diagnostics_seq += 1;
        let (t, port) = (&self.tick, self.tick.port());
        let pool = POOL.stats();
        // Eq. 3's blend and tank (γ = 1, no tank, without priorities).
        let prio = match t.controller().outputs().priority {
            p if p.on => p,
            _ => engine::control::PriorityReport {
                gamma: 1.0,
                ..Default::default()
            },
        };
        let d = Diagnostics {
            seq: self.diagnostics_seq,
            timestamp_ns: now,
            session: self.session,
            step_index: t.controller().outputs().step_index,
            clock: match self.config.clock {
                ClockMode::Timer => clock_mode::TIMER,
                ClockMode::Device => clock_mode::DEVICE,
            },
            wake: match self.config.wake {
                WakeStrategy::Block => wake_mode::BLOCK,
                WakeStrategy::Poll => wake_mode::POLL,
                WakeStrategy::SpinWindow => wake_mode::SPIN_WINDOW,
                WakeStrategy::Hybrid => wake_mode::HYBRID,
            },
            rate_hz: self.config.rate_hz,
            tick_rate_hz,
            ticks: t.ticks,
            overruns: self.overruns,
            late_ticks: self.late_ticks,
            step_time_us: percentiles(&self.step_hist),
            lateness_us: percentiles(&self.late_hist),
            rejected_inputs: t.rejected.total(),
            rejected: t.rejected,
            nonfinite_outputs: t.nonfinite_outputs,
            allocations_since_start: if self.config.count_allocations {
                system_calls().saturating_sub(self.allocations_at_start)
            } else {
                u64::MAX
            },
            pool_allocations_since_start: if self.config.count_allocations && self.pooled {
                pool.served.saturating_sub(self.pool_served_at_start)
            } else {
                u64::MAX
            },
            pool_exhausted: pool.exhausted.saturating_sub(self.pool_exhausted_at_start),
            pool_high_water_bytes: pool.high_water_bytes as u64,
            dead_nodes_cleaned: self.dead_nodes.load(Ordering::Relaxed),
            device_seq: t.device_ids().1,
            mocap_seq: t.mocap_seq(),
            port_energy_j: t.port_energy_j(),
            cpu_share,
            passivity_energy_j: port.observer.energy_j,
            passivity_energy_min_j: port.observer.min_energy_j,
            passivity_dissipated_j: port.controller.dissipated_j,
            // The linear channel's, like the commands' `passivity_alpha`.
            passivity_alpha_max: port.controller.linear.max_alpha,
            passivity_activations: port.controller.activations,
            priority_gamma: prio.gamma,
            priority_tank_j: prio.tank_j,
            priority_floor_events: prio.floor_events,
            saturated_commands: port.stats.saturated,
            rate_limited_commands: port.stats.rate_limited,
            // Implausible states (finite but out of the guard's bounds) have no field of their own.
            device_nonfinite: port.stats.nonfinite + port.stats.implausible,
            device_stale: port.stats.stale,
            device_teleports: port.stats.teleports,
            device_second_publisher: port.stats.second_publisher,
            device_connected: u8::from(port.hand_target(now).is_some()),
            mocap_connected: u8::from(t.mocap().connected(now)),
            memory_locked: u8::from(self.realtime.memory_locked),
            realtime_scheduling: u8::from(self.realtime.realtime_scheduling),
            reserved: 0,
        };
        if self.ports.publish_diagnostics(&d).is_err() {
            self.port_errors += 1;
        }
        self.last_diagnostics = d;
    }

    fn should_stop(&self, end_ns: Option<u64>) -> bool {
        termination_requested() || end_ns.is_some_and(|e| self.clock.now_ns() >= e)
    }

    fn run_timer(&mut self, end_ns: Option<u64>) {
        let period_ns = (1e9 / self.config.rate_hz).round() as u64;
        let spin_ns = self.config.spin_us * 1000;
        // The steps one deadline may owe: one at 1 kHz (an overrun deadline is a skipped step),
        // four at 250 Hz; faster than the step, two (a late tick catches up one slot).
        let dt_ns = self.tick.clock().dt_ns();
        let max_steps = if period_ns < dt_ns {
            2
        } else {
            period_ns.div_ceil(dt_ns) as u32
        };
        let mut deadline = self.clock.now_ns() + period_ns;
        while !self.should_stop(end_ns) {
            let woke = match self.config.wake {
                WakeStrategy::Poll => spin_until_ns(deadline),
                WakeStrategy::Block | WakeStrategy::SpinWindow | WakeStrategy::Hybrid => {
                    sleep_until_ns(deadline.saturating_sub(spin_ns));
                    spin_until_ns(deadline)
                }
            };
            self.record_lateness(woke - deadline, period_ns);
            let mut rejected = false;
            match self.ports.take_device() {
                Ok(Some(s)) => rejected = !self.tick.accept_device(&s, woke),
                Ok(None) => {}
                Err(_) => self.port_errors += 1,
            }
            self.take_mocap(woke);
            // The manikin's clock follows the deadlines (exact, so a 1 kHz timer steps once per
            // tick and a deadline the loop overran is a skipped step, as it is an overrun).
            self.tick(woke, deadline, max_steps, rejected);
            self.diagnostics_if_due(woke);
            // No catch-up: deadlines the tick overran are counted and skipped.
            let end = self.clock.now_ns();
            let mut next = deadline + period_ns;
            if end > next {
                let missed = (end - next) / period_ns + 1;
                self.overruns += missed;
                next += missed * period_ns;
            }
            deadline = next;
        }
    }

    fn run_device(&mut self, end_ns: Option<u64>) {
        let spin_ns = self.config.spin_us * 1000;
        let stale_ns = self.config.haptic.guard.stale_ns.max(MIN_DEVICE_PERIOD_NS);
        // A device silent for longer than its states may be old re-anchors the manikin's clock.
        self.tick.set_clock_reanchor_ns(stale_ns);
        let idle = Duration::from_millis(50);
        // The next state's expected time and the device's period, ns.
        let mut expected_ns: Option<(u64, u64)> = None;
        // The hybrid's estimate of how late a sleep on the clock wakes, ns: its 90th percentile,
        // so that the sample is rarely there before the loop spins (the mean woke too late for
        // one state in twenty on a shared VM).
        let mut oversleep = OversleepQuantile::default();
        if self.config.wake == WakeStrategy::Hybrid {
            // The hybrid sleeps on the clock: the kernel's default 50 µs timer slack would make
            // each sleep that much later (the loop thread only).
            // SAFETY: PR_SET_TIMERSLACK takes an integer argument and touches no memory.
            unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
        }
        while !self.should_stop(end_ns) {
            match self.config.wake {
                // A state that came while the last one was answered had its notification
                // consumed with that one's (after the tick): look at the buffer before blocking.
                WakeStrategy::Block => {
                    if !self.ports.device_pending() {
                        self.wait_event(idle);
                    }
                }
                WakeStrategy::Poll => {
                    let give_up = self.clock.now_ns() + idle.as_nanos() as u64;
                    while !self.ports.device_pending() && self.clock.now_ns() < give_up {
                        core::hint::spin_loop();
                    }
                }
                WakeStrategy::SpinWindow => match expected_ns {
                    Some((expected, _)) => {
                        let now = self.clock.now_ns();
                        let open = expected.saturating_sub(spin_ns);
                        if now < open && !self.ports.device_pending() {
                            self.wait_event(Duration::from_nanos(open - now));
                        }
                        let close = expected + spin_ns;
                        while !self.ports.device_pending() && self.clock.now_ns() < close {
                            core::hint::spin_loop();
                        }
                        if !self.ports.device_pending() {
                            self.wait_event(idle);
                        }
                    }
                    None => self.wait_event(idle),
                },
                WakeStrategy::Hybrid => match expected_ns {
                    Some((expected, period)) => {
                        let now = self.clock.now_ns();
                        // Wake `spin_us` plus the sleeps' 90th-percentile overshoot before the
                        // sample.
                        let lead = (spin_ns + oversleep.ns).min(period / 2);
                        let open = expected.saturating_sub(lead);
                        if now < open && !self.ports.device_pending() {
                            let until = open.min(now + idle.as_nanos() as u64);
                            sleep_until_ns(until);
                            oversleep.record(self.clock.now_ns().saturating_sub(until));
                            if self.ports.device_pending() {
                                self.states_during_sleep += 1;
                            }
                        }
                        let give_up = expected + period / 2;
                        while !self.ports.device_pending() && self.clock.now_ns() < give_up {
                            core::hint::spin_loop();
                        }
                        if !self.ports.device_pending() {
                            self.wait_event(idle);
                        }
                    }
                    None => self.wait_event(idle),
                },
            }
            let mut woke = self.clock.now_ns();
            match self.ports.take_device() {
                Ok(Some(mut s)) => {
                    // The rate limit: an early state (a flood, or a device faster than its
                    // declared period) waits to its allowed time; the newest state then is
                    // answered. Time of a state: its timestamp, or its arrival if later.
                    let period = s.period_ns.clamp(MIN_DEVICE_PERIOD_NS, stale_ns);
                    if let Err(wait) = self.gate.check(s.timestamp_ns.min(woke), period) {
                        sleep_until_ns(woke + wait.min(period));
                        let _ = self.ports.drain_device_events();
                        match self.ports.take_device() {
                            Ok(Some(newer)) => s = newer,
                            Ok(None) => {}
                            Err(_) => self.port_errors += 1,
                        }
                        woke = self.clock.now_ns();
                    }
                    let accepted = self.tick.accept_device(&s, woke);
                    let t = if accepted {
                        s.timestamp_ns.min(woke)
                    } else {
                        woke
                    };
                    self.gate.pass(t);
                    // The state's declared period, bounded (the one answered may be newer than
                    // the one the rate limit looked at).
                    let period = s.period_ns.clamp(MIN_DEVICE_PERIOD_NS, stale_ns);
                    if accepted {
                        self.record_lateness(woke.saturating_sub(s.timestamp_ns), period);
                        expected_ns = Some((s.timestamp_ns.saturating_add(period), period));
                    }
                    self.take_mocap(woke);
                    // One step per ms of the device's time, whatever its rate: a 4 kHz device
                    // steps the manikin every fourth state, a 250 Hz one four times a state.
                    let max_steps = period.div_ceil(self.tick.clock().dt_ns()) as u32 + 1;
                    self.tick(woke, t, max_steps, !accepted);
                    // The state's notifications, consumed once it is answered: two system calls
                    // (the last one finds the socket empty) kept off the answer's path.
                    let _ = self.ports.drain_device_events();
                }
                Ok(None) => {}
                Err(_) => self.port_errors += 1,
            }
            self.diagnostics_if_due(self.clock.now_ns());
        }
    }

    fn wait_event(&mut self, timeout: Duration) {
        let until_diag = self
            .next_diagnostics_ns
            .saturating_sub(self.clock.now_ns())
            .max(1000);
        let t = timeout.min(Duration::from_nanos(until_diag));
        if self.ports.wait_device_event(t).is_err() {
            self.port_errors += 1;
        }
    }

    /// The last command: zero wrench, safe-stop.
    fn safe_stop(&mut self) {
        let mut c = self.tick.safe_stop();
        c.timestamp_ns = self.clock.now_ns();
        if self.ports.publish_command(&c).is_err() {
            self.port_errors += 1;
        }
        self.publish_diagnostics(self.clock.now_ns());
    }
}

/// A running estimate of the 90th percentile of how late a sleep wakes (the hybrid's lead): each
/// sleep later than the estimate raises it by nine steps, each other lowers it by one, so it
/// settles where one sleep in ten is later (a stochastic quantile estimate; no history kept).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
struct OversleepQuantile {
    ns: u64,
}

impl OversleepQuantile {
    /// One step of the estimate, ns.
    const STEP_NS: u64 = 1_000;
    /// It never exceeds this (a stall is not a sleep's lateness), ns.
    const MAX_NS: u64 = 500_000;

    fn record(&mut self, late_ns: u64) {
        self.ns = if late_ns > self.ns {
            (self.ns + 9 * Self::STEP_NS).min(Self::MAX_NS)
        } else {
            self.ns.saturating_sub(Self::STEP_NS)
        };
    }
}

/// The housekeeping thread: removes dead nodes and publishes the configuration (`text`), at start
/// and at every `interval`, off the loop's thread.
fn housekeeping(
    prefix: String,
    interval: Duration,
    text: Option<Box<ServiceConfigText>>,
    stop: Arc<AtomicBool>,
    cleaned: Arc<AtomicU64>,
    first_published: std::sync::mpsc::SyncSender<()>,
) {
    let Ok(node) = endpoints::domain_node(&prefix, "manikin-service-housekeeping") else {
        let _ = first_published.send(());
        return;
    };
    let config = text
        .as_ref()
        .and_then(|_| ConfigPublisher::open(&node, &prefix).ok());
    let mut next = monotonic_ns();
    let mut first = Some(first_published);
    while !stop.load(Ordering::Relaxed) {
        let now = monotonic_ns();
        if now >= next {
            next = now + interval.as_nanos() as u64;
            if let (Some(p), Some(t)) = (&config, &text) {
                let _ = p.publish(t);
            }
            if let Some(f) = first.take() {
                let _ = f.send(());
            }
            cleaned.fetch_add(endpoints::cleanup_dead_nodes(&node), Ordering::Relaxed);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Opens the ports and prepares the process without running: the caller may then report, and
/// [`Prepared::run`] runs the loop.
pub struct Prepared {
    inner: Loop<MonotonicClock>,
}

/// Checks the configuration, opens the ports (refusing a second instance), sizes every buffer and
/// prepares the process for real time. Nothing runs yet.
pub fn prepare(controller: Controller, config: RunConfig) -> Result<Prepared, RunError> {
    check_config(&config)?;
    let ports = Endpoints::open(&config.prefix)?;
    let mut inner = Loop::new(MonotonicClock, controller, ports, config)?;
    inner.realtime = prepare_realtime(&inner.config);
    Ok(Prepared { inner })
}

/// The checks [`prepare`] makes of the configuration before it opens anything.
pub fn check_config(config: &RunConfig) -> Result<(), RunError> {
    if !(config.rate_hz.is_finite() && config.rate_hz > 0.0 && config.rate_hz <= 20_000.0) {
        return Err(RunError::Config(format!(
            "--rate-hz {} is out of range: give a rate in (0, 20000] Hz",
            config.rate_hz
        )));
    }
    let limits_ok = |v: f64| v.is_finite() && v >= 0.0;
    let limits = &config.haptic.limits;
    if !limits_ok(limits.max_force_n) || !limits_ok(limits.max_torque_nm) {
        return Err(RunError::Config(
            "the device limits must be finite and non-negative".to_string(),
        ));
    }
    Ok(())
}

impl Prepared {
    /// The real-time preparation's report.
    pub fn realtime(&self) -> &RealtimeReport {
        &self.inner.realtime
    }

    /// Runs the loop until SIGINT/SIGTERM (install [`install_termination_handler`] first) or the
    /// configured duration, then sends the safe-stop command and closes every port.
    pub fn run(self) -> RunSummary {
        let mut l = self.inner;
        let stop = Arc::new(AtomicBool::new(false));
        let (first_published, config_out) = std::sync::mpsc::sync_channel(1);
        let keeper = {
            let (prefix, interval, text, stop, cleaned) = (
                l.config.prefix.clone(),
                l.config.cleanup_interval,
                l.config_text.take(),
                stop.clone(),
                l.dead_nodes.clone(),
            );
            std::thread::Builder::new()
                .name("housekeeping".to_string())
                .spawn(move || housekeeping(prefix, interval, text, stop, cleaned, first_published))
                .ok()
        };
        // The configuration is out before the first tick, so a reader (a recorder) has it before
        // the first avatar state (on a loaded machine the thread's node took over a second).
        if keeper.is_some() {
            let _ = config_out.recv_timeout(Duration::from_secs(5));
        }
        let end_ns = l
            .config
            .duration
            .map(|d| l.clock.now_ns() + d.as_nanos() as u64);
        let now = l.clock.now_ns();
        l.window_start_ns = now;
        l.next_diagnostics_ns = now + DIAGNOSTICS_PERIOD_NS;
        // From the first tick on, the loop thread's allocations come from the pool (set up and
        // prefaulted here, before the clock starts) and every call to the system allocator is
        // counted, iceoryx2's included.
        l.pooled = l.config.alloc_pool && use_pool_on_this_thread(true);
        count_allocations_on_this_thread(true);
        let pool = POOL.stats();
        l.pool_served_at_start = pool.served;
        l.pool_exhausted_at_start = pool.exhausted;
        l.allocations_at_start = system_calls();
        match l.config.clock {
            ClockMode::Timer => l.run_timer(end_ns),
            ClockMode::Device => l.run_device(end_ns),
        }
        l.safe_stop();
        count_allocations_on_this_thread(false);
        use_pool_on_this_thread(false);
        stop.store(true, Ordering::Relaxed);
        if let Some(k) = keeper {
            let _ = k.join();
        }
        let clock = l.tick.clock();
        let summary = RunSummary {
            diagnostics: l.last_diagnostics,
            realtime: l.realtime.clone(),
            port_errors: l.port_errors,
            keyframes: l.keyframes,
            keyframe_errors: l.keyframe_errors,
            clock: ClockSummary {
                commands: l.tick.commands,
                steps: l.tick.ticks,
                skipped_steps: clock.skipped_steps,
                reanchors: clock.reanchors,
                lost_ms: clock.lost_ns as f64 * 1e-6,
                rate_limited_states: l.gate.limited,
                command_latency_us: percentiles(&l.command_hist),
                states_during_sleep: l.states_during_sleep,
                engages: l.tick.port().stats.engages,
            },
        };
        drop(l);
        summary
    }
}

#[cfg(test)]
mod tests {
    use super::OversleepQuantile;

    /// Lateness uniform on 0..100 µs (a fixed linear congruential sequence): the estimate settles
    /// at the 90th percentile, 90 µs, not at the mean or median (50 µs).
    #[test]
    fn the_hybrids_lead_settles_at_the_90th_percentile_of_the_oversleep() {
        let mut q = OversleepQuantile::default();
        let mut x: u64 = 12345;
        let mut sum = 0.0;
        let n = 20_000;
        for i in 0..n {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            q.record((x >> 33) % 100_000);
            if i >= n / 2 {
                sum += q.ns as f64;
            }
        }
        let settled_us = sum / (n / 2) as f64 / 1000.0;
        assert!(
            (85.0..=95.0).contains(&settled_us),
            "settled at {settled_us:.1} µs, not the 90th percentile (90 µs)"
        );
        // A stall is not a sleep's lateness: bounded.
        for _ in 0..1000 {
            q.record(u64::MAX / 2);
        }
        assert_eq!(q.ns, OversleepQuantile::MAX_NS);
    }
}
