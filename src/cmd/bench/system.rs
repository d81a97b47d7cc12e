//! What the benchmark asks of the machine: CPU count and affinity, and a process's CPU time,
//! resident memory and shared memory from /proc.

use super::report::Rss;

/// Pins thread/process `pid` (0: the calling thread) to `cpus`; returns whether it worked.
pub(super) fn set_affinity(pid: u32, cpus: &[usize]) -> bool {
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET and sched_setaffinity take valid
    // pointers to it.
    unsafe {
        let mut set: libc::cpu_set_t = core::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(
            pid as libc::pid_t,
            core::mem::size_of::<libc::cpu_set_t>(),
            &set,
        ) == 0
    }
}

/// CPUs online (not `available_parallelism`, which follows the cgroup's CPU quota).
pub(super) fn cpu_count() -> usize {
    // SAFETY: sysconf has no preconditions.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n > 0 {
        n as usize
    } else {
        1
    }
}

/// utime + stime of process `pid`, ns (from /proc/PID/stat).
pub(super) fn proc_cpu_ns(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &text[text.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // Fields after the command: state is field 3; utime and stime are fields 14 and 15.
    let utime: u64 = f.get(11)?.parse().ok()?;
    let stime: u64 = f.get(12)?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as u64;
    Some((utime + stime) * 1_000_000_000 / hz)
}

/// Resident set of process `pid`, kB.
pub(super) fn proc_rss_kb(pid: u32) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/statm")).ok()?;
    let pages: u64 = text.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(1) as u64;
    Some(pages * page / 1024)
}

/// Shared memory of process `pid`, kB: mapped (the sizes of its mappings of files under
/// /dev/shm, from /proc/PID/maps: iceoryx2's segments, reserved whole) and resident (`RssShmem`
/// of /proc/PID/status: the pages of shared memory it has touched, part of its resident set).
pub(super) fn proc_shm_kb(pid: u32) -> Option<(u64, u64)> {
    let maps = std::fs::read_to_string(format!("/proc/{pid}/maps")).ok()?;
    let mapped: u64 = maps
        .lines()
        .filter(|l| {
            l.split_whitespace()
                .nth(5)
                .is_some_and(|p| p.starts_with("/dev/shm/"))
        })
        .filter_map(|l| {
            let (a, b) = l.split_whitespace().next()?.split_once('-')?;
            let (a, b) = (
                u64::from_str_radix(a, 16).ok()?,
                u64::from_str_radix(b, 16).ok()?,
            );
            Some(b.saturating_sub(a) / 1024)
        })
        .sum();
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let resident = status
        .lines()
        .find_map(|l| l.strip_prefix("RssShmem:"))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0);
    Some((mapped, resident))
}

/// Resident memory samples of one process over a run, and its largest shared memory.
#[derive(Default)]
pub(super) struct RssTrack {
    samples: Vec<(f64, u64)>,
    shm_mapped_max_kb: u64,
    shm_resident_max_kb: u64,
}

impl RssTrack {
    pub(super) fn sample(&mut self, pid: u32, t_s: f64) {
        if let Some(kb) = proc_rss_kb(pid) {
            self.samples.push((t_s, kb));
        }
        if let Some((mapped, resident)) = proc_shm_kb(pid) {
            self.shm_mapped_max_kb = self.shm_mapped_max_kb.max(mapped);
            self.shm_resident_max_kb = self.shm_resident_max_kb.max(resident);
        }
    }

    /// First, last and largest sample, and the growth from first to last.
    pub(super) fn summary(&self) -> Rss {
        let first = self.samples.first().map_or(0, |s| s.1);
        let last = self.samples.last().map_or(0, |s| s.1);
        let max = self.samples.iter().map(|s| s.1).max().unwrap_or(0);
        Rss {
            samples: self.samples.len(),
            first_kb: first,
            last_kb: last,
            max_kb: max,
            growth_kb: last as f64 - first as f64,
            shm_mapped_max_kb: self.shm_mapped_max_kb,
            shm_resident_max_kb: self.shm_resident_max_kb,
        }
    }
}
