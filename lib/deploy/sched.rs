//! The scheduling controls of the deployment and of `delaytrack bench`: CPU lists and affinity,
//! `SCHED_FIFO`, the hypervisor's steal time and the memory lock. They use only libc, so the
//! launcher needs nothing of the floors ([`crate::deploy::floor`]) to pin and prioritise its roles.
//!
//! - [`set_affinity`], [`set_rt_priority`]: `sched_setaffinity(2)` and `SCHED_FIFO` for a
//!   process or thread, with a clear warning and `SCHED_OTHER` where the priority is not
//!   permitted; [`lock_memory_if_realtime`]: `mlockall(2)` for a process in `SCHED_FIFO`;
//! - [`allowed_cpus`], [`parse_cpu_list`], [`steal_ms`], [`current_class`].

use std::io::Write as _;

use serde::Serialize;

/// Parses a CPU list such as `0`, `0,1`, `0-3` or `0-1,3`.
pub fn parse_cpu_list(s: &str) -> Result<Vec<usize>, String> {
    let mut v = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let bad = || format!("CPU list {s:?}: {part:?} is not a CPU number or a range a-b");
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (usize, usize) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
                if a > b {
                    return Err(bad());
                }
                v.extend(a..=b);
            }
            None => v.push(part.parse().map_err(|_| bad())?),
        }
    }
    if v.is_empty() {
        return Err(format!("CPU list {s:?} names no CPU"));
    }
    if let Some(c) = v.iter().find(|&&c| c >= libc::CPU_SETSIZE as usize) {
        return Err(format!("CPU list {s:?}: CPU {c} is beyond {}", libc::CPU_SETSIZE));
    }
    v.sort_unstable();
    v.dedup();
    Ok(v)
}

/// The CPUs this process may run on.
pub fn allowed_cpus() -> Vec<usize> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; sched_getaffinity writes into it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return vec![0];
        }
        (0..libc::CPU_SETSIZE as usize).filter(|&c| libc::CPU_ISSET(c, &set)).collect()
    }
}

/// CPU time the hypervisor ran something else while this guest's CPUs wanted to run (the
/// `steal` column of the `cpu` line of /proc/stat, summed over the CPUs), in ms since boot, at
/// the kernel's `USER_HZ` resolution (10 ms here); `None` where /proc/stat has no such column.
/// The difference over a timing run tells whether late ticks coincide with the host taking the
/// vCPUs away.
pub fn steal_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let cpu = stat.lines().find(|l| l.starts_with("cpu "))?;
    // cpu user nice system idle iowait irq softirq steal ...
    let ticks: u64 = cpu.split_whitespace().nth(8)?.parse().ok()?;
    // SAFETY: plain libc call.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    (hz > 0).then(|| ticks as f64 * 1e3 / hz as f64)
}

/// Pins the calling thread (`pid` 0) or process `pid` to `cpus`. Async-signal-safe (usable
/// between fork and exec).
pub fn set_affinity(pid: i32, cpus: &[usize]) -> std::io::Result<()> {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET stays within CPU_SETSIZE (checked
    // by parse_cpu_list); sched_setaffinity only reads it.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(pid, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// The scheduling class a process ended up in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SchedClass {
    Other,
    Fifo(i32),
}

impl SchedClass {
    pub fn label(&self) -> String {
        match self {
            SchedClass::Other => "SCHED_OTHER".into(),
            SchedClass::Fifo(p) => format!("SCHED_FIFO {p}"),
        }
    }
}

/// `SCHED_FIFO` at priority `prio` (1..=99) for the calling thread (`pid` 0) or process `pid`.
/// Async-signal-safe. `Err` when not permitted (no `CAP_SYS_NICE`, no RLIMIT_RTPRIO).
pub fn set_rt_priority(pid: i32, prio: i32) -> std::io::Result<()> {
    let p = libc::sched_param { sched_priority: prio };
    // SAFETY: plain syscall with a valid sched_param.
    if unsafe { libc::sched_setscheduler(pid, libc::SCHED_FIFO, &p) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// Back to `SCHED_OTHER` for the calling thread.
pub fn set_normal_priority() {
    let p = libc::sched_param { sched_priority: 0 };
    // SAFETY: plain syscall with a valid sched_param.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &p) };
}

/// Asks for `SCHED_FIFO prio` for the calling thread; where not permitted, warns once on
/// stderr and stays in `SCHED_OTHER`. Returns the class obtained.
pub fn request_rt_priority(who: &str, prio: Option<i32>) -> SchedClass {
    let Some(p) = prio else { return SchedClass::Other };
    match set_rt_priority(0, p) {
        Ok(()) => SchedClass::Fifo(p),
        Err(e) => {
            let _ = writeln!(
                std::io::stderr(),
                "warning: {who}: SCHED_FIFO priority {p} not permitted ({e}); running in SCHED_OTHER"
            );
            SchedClass::Other
        }
    }
}

/// Locks every page of the process, present and future (`mlockall(MCL_CURRENT | MCL_FUTURE)`),
/// when the caller runs in `SCHED_FIFO`: a real-time role or timer then takes no page fault
/// (and no swap-in) while it runs. Warns once and returns `false` where not permitted.
pub fn lock_memory_if_realtime(who: &str) -> bool {
    if current_class(0) == SchedClass::Other {
        return false;
    }
    // SAFETY: plain syscall.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        let e = std::io::Error::last_os_error();
        let _ =
            writeln!(std::io::stderr(), "warning: {who}: mlockall not permitted ({e}); pages may fault during the run");
        return false;
    }
    true
}

/// The class and priority the kernel reports for process `pid` (0: the caller).
pub fn current_class(pid: i32) -> SchedClass {
    // SAFETY: plain syscalls.
    let policy = unsafe { libc::sched_getscheduler(pid) };
    if policy == libc::SCHED_FIFO {
        let mut p = libc::sched_param { sched_priority: 0 };
        // SAFETY: writes into p.
        unsafe { libc::sched_getparam(pid, &mut p) };
        SchedClass::Fifo(p.sched_priority)
    } else {
        SchedClass::Other
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The steal column is read from /proc/stat (Linux has it since 2.6.11) as a whole number of
    /// `USER_HZ` ticks, and the counter does not run backwards.
    #[test]
    fn steal_time_is_read_and_does_not_decrease() {
        let a = steal_ms().expect("/proc/stat has a steal column");
        // SAFETY: plain libc call.
        let tick_ms = 1e3 / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        assert!(a >= 0.0 && ((a / tick_ms).round() * tick_ms - a).abs() < 1e-6, "{a}");
        let b = steal_ms().unwrap();
        assert!(b >= a, "{a} then {b}");
    }

    /// CPU lists: single CPUs, ranges, mixtures, duplicates; errors name the bad part.
    #[test]
    fn cpu_lists_parse_and_reject_bad_parts() {
        assert_eq!(parse_cpu_list("1").unwrap(), vec![1]);
        assert_eq!(parse_cpu_list("0-2,5,1").unwrap(), vec![0, 1, 2, 5]);
        assert!(parse_cpu_list("2-1").unwrap_err().contains("\"2-1\""));
        assert!(parse_cpu_list("x").is_err());
        assert!(parse_cpu_list("").is_err());
        assert!(parse_cpu_list("5000").is_err());
    }

    /// Affinity round trip: pinning this thread to one allowed CPU shows only that CPU.
    #[test]
    fn affinity_pins_the_calling_thread() {
        std::thread::spawn(|| {
            let all = allowed_cpus();
            set_affinity(0, &[all[0]]).unwrap();
            assert_eq!(allowed_cpus(), vec![all[0]]);
        })
        .join()
        .unwrap();
    }
}
