//! The process's real-time preparation: memory locked, the loop thread pinned and on SCHED_FIFO as
//! configured, its stack prefaulted, each step's success said in words.

use super::*;

pub(super) fn errno_text() -> String {
    std::io::Error::last_os_error().to_string()
}

/// Locks memory, pins the thread and asks for SCHED_FIFO as configured, saying what worked.
pub fn prepare_realtime(config: &RunConfig) -> RealtimeReport {
    let mut r = RealtimeReport::default();
    prefault_stack();
    if config.lock_memory {
        // MCL_FUTURE under a finite RLIMIT_MEMLOCK would make later mappings (a driver's data
        // segment, mapped when it connects) fail; lock only what exists unless unlimited or root.
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: valid out-pointer.
        let unlimited = unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim) } == 0
            && lim.rlim_cur == libc::RLIM_INFINITY;
        let root = shm_types::ipc::settings::euid() == 0;
        // MCL_ONFAULT (Linux 4.4): lock the pages that are resident and each other page when it is
        // first touched, instead of populating every mapping now. The ports are open by now, and
        // each publisher's data segment is sized for every subscriber's largest buffer (the
        // recorder's): populating them all made the service 163 MB resident, where the loop
        // touches a few slots of each. The tick's own memory is resident (built and used) or
        // locked at its first touch, so no page of it is paged out later either.
        let flags = if unlimited || root {
            libc::MCL_CURRENT | libc::MCL_FUTURE | libc::MCL_ONFAULT
        } else {
            libc::MCL_CURRENT | libc::MCL_ONFAULT
        };
        // SAFETY: mlockall has no memory-safety preconditions.
        if unsafe { libc::mlockall(flags) } == 0 {
            r.memory_locked = true;
            r.messages.push(if flags & libc::MCL_FUTURE != 0 {
                "memory locked (mlockall current and future, each page at its first touch)".to_string()
            } else {
                "memory locked (mlockall current only, each page at its first touch: RLIMIT_MEMLOCK \
                 is finite)"
                    .to_string()
            });
        } else {
            r.messages.push(format!(
                "mlockall not permitted ({}): running unlocked; page faults may add latency. \
                 Raise `ulimit -l` or grant CAP_IPC_LOCK to lock memory",
                errno_text()
            ));
        }
    }
    if let Some(cpu) = config.cpu {
        // SAFETY: a zeroed cpu_set_t is an empty set; CPU_SET and sched_setaffinity take valid
        // pointers to it.
        let ok = unsafe {
            let mut set: libc::cpu_set_t = core::mem::zeroed();
            libc::CPU_SET(cpu, &mut set);
            libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) == 0
        };
        if ok {
            r.pinned = true;
            r.messages.push(format!("loop thread pinned to CPU {cpu}"));
        } else {
            r.messages.push(format!(
                "cannot pin the loop thread to CPU {cpu} ({}): running unpinned",
                errno_text()
            ));
        }
    }
    if let Some(prio) = config.fifo_priority {
        let param = libc::sched_param {
            sched_priority: prio,
        };
        // SAFETY: valid pointer to a sched_param.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
            r.realtime_scheduling = true;
            r.messages.push(format!(
                "SCHED_FIFO priority {prio} granted to the loop thread"
            ));
        } else {
            r.messages.push(format!(
                "SCHED_FIFO priority {prio} not permitted ({}): running with the normal scheduler. \
                 Grant CAP_SYS_NICE or an rtprio limit (`ulimit -r`) to enable it",
                errno_text()
            ));
        }
    }
    r
}

#[inline(never)]
pub(super) fn prefault_stack() {
    // Touch the stack the loop may use, so that the first ticks take no page faults.
    let mut buf = [0u8; 256 * 1024];
    for i in (0..buf.len()).step_by(4096) {
        buf[i] = 1;
    }
    std::hint::black_box(&mut buf);
}
