//! Optional real-time settings of the calling thread: SCHED_FIFO priority,
//! CPU affinity, `mlockall`, a stack prefault and a CPU wake-up latency
//! bound (PM QoS, `/dev/cpu_dma_latency`) (feature `std`, Linux only).
//!
//! [`apply`] is **not real-time**: it makes system calls that can block, and
//! builds error and warning strings. Call it once, on the thread that will run
//! the real-time loop, before the loop starts ([`crate::executor`] does this
//! itself on its own thread).
//!
//! Each setting that fails is described by an [`RtError`] whose message names
//! the setting, the errno text and the fix, e.g.
//! `SCHED_FIFO priority 80: Operation not permitted (EPERM): run as root, or
//! grant CAP_SYS_NICE / set `rtprio` in /etc/security/limits.conf ...`.
//! Under [`RtPolicy::Enforce`] the first failure is returned as the error;
//! under [`RtPolicy::Warn`] it is recorded in [`RtReport::warnings`] and the
//! remaining settings are still tried.
//!
//! See `docs/deployment-rt.md` for how each setting maps to the system
//! configuration of a PREEMPT_RT PC (limits.conf, systemd, isolated cores).

use core::fmt;
use std::format;
use std::string::{String, ToString};
use std::vec::Vec;

#[cfg(not(target_os = "linux"))]
compile_error!("rt-core's `std` feature (rt_setup, executor, watchdog) needs Linux");

/// Most CPUs a [`CpuList`] can name.
pub const MAX_CPUS: usize = 16;

/// A fixed-capacity list of CPU indices (as in `/sys/devices/system/cpu/cpuN`).
/// Build it with `CpuList::from_slice(&[2, 3]).unwrap()`.
pub type CpuList = heapless::Vec<usize, MAX_CPUS>;

/// What to do when a setting cannot be applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum RtPolicy {
    /// Return the first failure as an error; the settings after it are not
    /// tried (the ones before it stay applied).
    Enforce,
    /// Record the failure as a warning string and go on with the others.
    #[default]
    Warn,
}

/// The real-time settings to apply to the calling thread (and, for
/// `lock_memory`, the whole process). Plain data; the default applies nothing.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct RtSettings {
    /// Switch the calling thread to `SCHED_FIFO` at this priority (1..=99 on
    /// Linux). `None` keeps the current policy.
    pub fifo_priority: Option<i32>,
    /// Pin the calling thread to these CPUs. `None` keeps the current mask.
    pub cpus: Option<CpuList>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`: lock every page of the process,
    /// now and later, so the loop never page-faults to disk (process-wide).
    pub lock_memory: bool,
    /// Touch this many KiB of the calling thread's stack, so its pages are
    /// resident (and, after `lock_memory`, locked) before the loop runs.
    pub prefault_stack_kib: usize,
    /// Ask the kernel (PM QoS, `/dev/cpu_dma_latency`) to keep every CPU's
    /// wake-up latency at or under this many microseconds, which keeps idle
    /// CPUs out of deep sleep states (0: they poll when idle, as cyclictest
    /// asks by default). Process-wide, held until the process exits.
    pub cpu_latency_us: Option<u32>,
    /// What a failure does.
    pub policy: RtPolicy,
}

impl RtSettings {
    /// Settings that apply nothing (the same as `Default`). Not real-time.
    pub fn none() -> Self {
        Self::default()
    }

    /// The usual settings of a real-time loop: SCHED_FIFO at `priority`,
    /// memory locked, 256 KiB of stack prefaulted, no pinning, with `policy`.
    /// Not real-time.
    pub fn realtime(priority: i32, policy: RtPolicy) -> Self {
        Self {
            fifo_priority: Some(priority),
            cpus: None,
            lock_memory: true,
            prefault_stack_kib: 256,
            cpu_latency_us: None,
            policy,
        }
    }
}

/// One setting, as named in errors and warnings.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RtSetting {
    /// `SCHED_FIFO` at the given priority.
    FifoPriority(i32),
    /// Affinity to the given CPUs.
    CpuAffinity(Vec<usize>),
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)`.
    LockMemory,
    /// A stack prefault of `kib` KiB, where `available_kib` were left.
    PrefaultStack {
        /// Requested KiB.
        kib: usize,
        /// KiB of stack left below the caller's frame (minus a safety margin).
        available_kib: usize,
    },
    /// A PM QoS CPU latency bound of the given microseconds.
    CpuLatency(u32),
}

impl fmt::Display for RtSetting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::FifoPriority(p) => write!(f, "SCHED_FIFO priority {p}"),
            Self::CpuAffinity(cpus) => write!(f, "CPU affinity {cpus:?}"),
            Self::LockMemory => f.write_str("mlockall(MCL_CURRENT|MCL_FUTURE)"),
            Self::PrefaultStack { kib, .. } => write!(f, "stack prefault of {kib} KiB"),
            Self::CpuLatency(us) => write!(f, "CPU latency bound of {us} us (/dev/cpu_dma_latency)"),
        }
    }
}

/// A setting that could not be applied, with the errno the system gave.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RtError {
    /// The setting.
    pub setting: RtSetting,
    /// The errno (`EPERM`, `EINVAL`, ...).
    pub errno: i32,
}

impl RtError {
    /// The errno's symbolic name (`"EPERM"`), or `"errno N"` for an unusual one.
    /// Not real-time.
    pub fn errno_name(&self) -> String {
        errno_name(self.errno)
    }

    /// The system's text for the errno (`strerror`). Not real-time.
    pub fn errno_text(&self) -> String {
        std::io::Error::from_raw_os_error(self.errno).to_string().split(" (os error").next().unwrap_or("").to_string()
    }

    /// How to fix it (what to grant or configure). Not real-time.
    pub fn fix(&self) -> String {
        let e = self.errno;
        match &self.setting {
            RtSetting::FifoPriority(_) if e == libc::EPERM => "run as root, or grant CAP_SYS_NICE \
                 (`setcap cap_sys_nice+ep <binary>`) / set `rtprio` in /etc/security/limits.conf \
                 (LimitRTPRIO= in a systemd unit); inside a cgroup-v1 cpu group also give it an RT budget \
                 (cpu.rt_runtime_us)"
                .to_string(),
            RtSetting::FifoPriority(_) if e == libc::EINVAL => {
                // SAFETY: plain queries without pointers.
                let (lo, hi) = unsafe {
                    (libc::sched_get_priority_min(libc::SCHED_FIFO), libc::sched_get_priority_max(libc::SCHED_FIFO))
                };
                format!("choose a priority in {lo}..={hi} (sched_get_priority_min/max(SCHED_FIFO))")
            }
            RtSetting::FifoPriority(_) => "see pthread_setschedparam(3) and sched(7)".to_string(),
            RtSetting::CpuAffinity(_) if e == libc::EINVAL => format!(
                "name only CPUs that are online and allowed to this process (online: {}; check `taskset -p $$`, \
                 the cgroup cpuset and systemd CPUAffinity=/AllowedCPUs=), each below {}",
                read_trimmed("/sys/devices/system/cpu/online").unwrap_or_else(|| "unknown".to_string()),
                libc::CPU_SETSIZE
            ),
            RtSetting::CpuAffinity(_) if e == libc::EPERM => {
                "run as root or grant CAP_SYS_NICE to change the affinity".to_string()
            }
            RtSetting::CpuAffinity(_) => "see pthread_setaffinity_np(3)".to_string(),
            RtSetting::LockMemory if e == libc::ENOMEM || e == libc::EPERM || e == libc::EAGAIN => {
                "raise the locked-memory limit: `memlock unlimited` in /etc/security/limits.conf or \
                 LimitMEMLOCK=infinity in a systemd unit, or grant CAP_IPC_LOCK (or run as root)"
                    .to_string()
            }
            RtSetting::LockMemory => "see mlockall(2)".to_string(),
            RtSetting::CpuLatency(_) if e == libc::EACCES || e == libc::EPERM => {
                "run as root, or let the service's user write /dev/cpu_dma_latency (a udev rule, or \
                 DeviceAllow=/dev/cpu_dma_latency rw in a systemd unit), or set the idle states on the kernel \
                 command line (idle=poll / processor.max_cstate=1)"
                    .to_string()
            }
            RtSetting::CpuLatency(_) if e == libc::ENOENT => {
                "this kernel has no PM QoS device (CONFIG_CPU_IDLE off?); bound the idle states on the kernel \
                 command line instead (idle=poll / processor.max_cstate=1)"
                    .to_string()
            }
            RtSetting::CpuLatency(_) => "see Documentation/power/pm_qos_interface.rst".to_string(),
            RtSetting::PrefaultStack { available_kib, .. } => format!(
                "only {available_kib} KiB of this thread's stack are left: lower prefault_stack_kib or give the \
                 thread a bigger stack (ExecutorConfig::stack_kib)"
            ),
        }
    }
}

impl fmt::Display for RtError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {} ({}): {}", self.setting, self.errno_text(), self.errno_name(), self.fix())
    }
}

impl std::error::Error for RtError {}

/// What [`apply`] did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RtReport {
    /// The SCHED_FIFO priority now in force, when it was applied.
    pub fifo_priority: Option<i32>,
    /// The CPUs the thread is now pinned to, when that was applied.
    pub cpus: Option<CpuList>,
    /// Whether `mlockall` succeeded.
    pub memory_locked: bool,
    /// KiB of stack touched (0 when not asked or when it failed).
    pub stack_prefaulted_kib: usize,
    /// The PM QoS CPU latency bound now held, when that was applied.
    pub cpu_latency_us: Option<u32>,
    /// One message per setting that failed under [`RtPolicy::Warn`] (the
    /// [`RtError`]'s text).
    pub warnings: Vec<String>,
}

impl RtReport {
    /// Whether every requested setting was applied.
    pub fn all_applied(&self) -> bool {
        self.warnings.is_empty()
    }
}

/// Apply `settings` to the calling thread (the memory lock is process-wide).
/// Order: memory lock, stack prefault, CPU affinity, CPU latency bound,
/// SCHED_FIFO (so the page faults of locking happen before the thread
/// outranks others).
///
/// **Not real-time**: system calls that can block, and allocation of the
/// report. Under [`RtPolicy::Enforce`] the first failure is the error (the
/// settings before it stay applied); under [`RtPolicy::Warn`] failures become
/// [`RtReport::warnings`] and the result is always `Ok`.
pub fn apply(settings: &RtSettings) -> Result<RtReport, RtError> {
    let mut report = RtReport::default();
    let fail = |report: &mut RtReport, err: RtError| -> Result<(), RtError> {
        match settings.policy {
            RtPolicy::Enforce => Err(err),
            RtPolicy::Warn => {
                report.warnings.push(err.to_string());
                Ok(())
            }
        }
    };
    if settings.lock_memory {
        match lock_memory() {
            Ok(()) => report.memory_locked = true,
            Err(e) => fail(&mut report, e)?,
        }
    }
    if settings.prefault_stack_kib > 0 {
        match prefault_stack(settings.prefault_stack_kib) {
            Ok(()) => report.stack_prefaulted_kib = settings.prefault_stack_kib,
            Err(e) => fail(&mut report, e)?,
        }
    }
    if let Some(cpus) = &settings.cpus {
        match set_affinity(cpus) {
            Ok(()) => report.cpus = Some(cpus.clone()),
            Err(e) => fail(&mut report, e)?,
        }
    }
    if let Some(us) = settings.cpu_latency_us {
        match hold_cpu_latency(us) {
            Ok(()) => report.cpu_latency_us = Some(us),
            Err(e) => fail(&mut report, e)?,
        }
    }
    if let Some(p) = settings.fifo_priority {
        match set_fifo_priority(p) {
            Ok(()) => report.fifo_priority = Some(p),
            Err(e) => fail(&mut report, e)?,
        }
    }
    Ok(report)
}

/// The file descriptor holding this process's PM QoS request (-1: none).
static CPU_LATENCY_FD: std::sync::Mutex<(i32, u32)> = std::sync::Mutex::new((-1, 0));

/// Hold a PM QoS request that every CPU wakes within `max_us` microseconds:
/// write the bound to `/dev/cpu_dma_latency` and keep the file open (the
/// kernel drops the request when it closes). A second call replaces the
/// bound. Process-wide, held until the process exits. Not real-time.
pub fn hold_cpu_latency(max_us: u32) -> Result<(), RtError> {
    let err = |errno: i32| RtError { setting: RtSetting::CpuLatency(max_us), errno };
    let mut held = CPU_LATENCY_FD.lock().unwrap_or_else(|p| p.into_inner());
    let value = i32::try_from(max_us).map_err(|_| err(libc::EINVAL))?;
    if held.0 < 0 {
        // SAFETY: a NUL-terminated path; the flags are plain constants.
        let fd = unsafe { libc::open(c"/dev/cpu_dma_latency".as_ptr(), libc::O_WRONLY | libc::O_CLOEXEC) };
        if fd < 0 {
            return Err(err(std::io::Error::last_os_error().raw_os_error().unwrap_or(libc::EIO)));
        }
        held.0 = fd;
    }
    let bytes = value.to_ne_bytes();
    // SAFETY: `bytes` is valid for its 4 bytes during the call; the fd is ours.
    let n = unsafe { libc::write(held.0, bytes.as_ptr().cast(), bytes.len()) };
    if n != bytes.len() as isize {
        return Err(err(std::io::Error::last_os_error().raw_os_error().unwrap_or(libc::EIO)));
    }
    held.1 = max_us;
    Ok(())
}

/// The PM QoS CPU latency bound this process holds, microseconds (`None`:
/// none). Not real-time.
pub fn held_cpu_latency() -> Option<u32> {
    let held = CPU_LATENCY_FD.lock().unwrap_or_else(|p| p.into_inner());
    (held.0 >= 0).then_some(held.1)
}

/// Switch the calling thread to `SCHED_FIFO` at `priority`
/// (`pthread_setschedparam(pthread_self(), ...)`). Not real-time.
pub fn set_fifo_priority(priority: i32) -> Result<(), RtError> {
    let param = libc::sched_param { sched_priority: priority };
    // SAFETY: `param` is a valid sched_param for the duration of the call.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(RtError { setting: RtSetting::FifoPriority(priority), errno: rc })
    }
}

/// The calling thread's scheduling policy and priority
/// (`pthread_getschedparam`); `SCHED_FIFO` is `libc::SCHED_FIFO`. Not real-time.
pub fn current_scheduling() -> (i32, i32) {
    let mut policy = 0;
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: both out-pointers are valid.
    let rc = unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut param) };
    if rc == 0 {
        (policy, param.sched_priority)
    } else {
        (-1, -1)
    }
}

/// Pin the calling thread to `cpus` (`pthread_setaffinity_np`). An empty list
/// or an index at or above `CPU_SETSIZE` fails with `EINVAL`. Not real-time.
pub fn set_affinity(cpus: &CpuList) -> Result<(), RtError> {
    let err = |errno| RtError { setting: RtSetting::CpuAffinity(cpus.to_vec()), errno };
    if cpus.is_empty() || cpus.iter().any(|&c| c >= libc::CPU_SETSIZE as usize) {
        return Err(err(libc::EINVAL));
    }
    // SAFETY: cpu_set_t is plain bits; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    for &c in cpus {
        // SAFETY: `c` is below CPU_SETSIZE (checked above).
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // SAFETY: `set` is a valid cpu_set_t of the size passed.
    let rc =
        unsafe { libc::pthread_setaffinity_np(libc::pthread_self(), core::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc == 0 {
        Ok(())
    } else {
        Err(err(rc))
    }
}

/// The CPUs the calling thread may run on (`pthread_getaffinity_np`), at most
/// [`MAX_CPUS`] of them. Not real-time.
pub fn current_affinity() -> CpuList {
    let mut out = CpuList::new();
    // SAFETY: cpu_set_t is plain bits.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    // SAFETY: `set` is a valid out-buffer of the size passed.
    let rc = unsafe {
        libc::pthread_getaffinity_np(libc::pthread_self(), core::mem::size_of::<libc::cpu_set_t>(), &mut set)
    };
    if rc == 0 {
        for c in 0..libc::CPU_SETSIZE as usize {
            // SAFETY: `c` is below CPU_SETSIZE.
            if unsafe { libc::CPU_ISSET(c, &set) } && out.push(c).is_err() {
                break;
            }
        }
    }
    out
}

/// `mlockall(MCL_CURRENT | MCL_FUTURE)` (process-wide). Not real-time.
pub fn lock_memory() -> Result<(), RtError> {
    // SAFETY: no pointers.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(RtError { setting: RtSetting::LockMemory, errno: last_errno() })
    }
}

/// KiB left between the safety margin below the caller's frame and the end of
/// the calling thread's stack.
const STACK_MARGIN_KIB: usize = 64;

/// Touch `kib` KiB of the calling thread's stack below the caller's frame, one
/// page at a time. Fails with `EINVAL` (touching nothing) when fewer than
/// `kib` KiB plus a 64 KiB margin are left. Not real-time.
pub fn prefault_stack(kib: usize) -> Result<(), RtError> {
    let available_kib = stack_left_kib().map(|k| k.saturating_sub(STACK_MARGIN_KIB));
    let available = available_kib.unwrap_or(0);
    if available_kib.is_none() || kib > available {
        return Err(RtError {
            setting: RtSetting::PrefaultStack { kib, available_kib: available },
            errno: libc::EINVAL,
        });
    }
    touch_pages(kib.div_ceil(4));
    Ok(())
}

/// KiB of the calling thread's stack below the current frame, from
/// `pthread_getattr_np`.
fn stack_left_kib() -> Option<usize> {
    // SAFETY: the attr is initialised by pthread_getattr_np before use and
    // destroyed after; the out-pointers are valid.
    unsafe {
        let mut attr: libc::pthread_attr_t = core::mem::zeroed();
        if libc::pthread_getattr_np(libc::pthread_self(), &mut attr) != 0 {
            return None;
        }
        let mut addr: *mut libc::c_void = core::ptr::null_mut();
        let mut size: libc::size_t = 0;
        let rc = libc::pthread_attr_getstack(&attr, &mut addr, &mut size);
        libc::pthread_attr_destroy(&mut attr);
        if rc != 0 {
            return None;
        }
        let marker = 0u8;
        let here = core::ptr::addr_of!(marker) as usize;
        let lo = addr as usize;
        (here > lo && here <= lo + size).then(|| (here - lo) / 1024)
    }
}

/// One 4 KiB frame per page, written, recursing `pages - 1` more.
#[inline(never)]
fn touch_pages(pages: usize) {
    let mut page = [0u8; 4096];
    // SAFETY: writing into a local array.
    unsafe { core::ptr::write_volatile(page.as_mut_ptr(), 1) };
    core::hint::black_box(&mut page);
    if pages > 1 {
        touch_pages(pages - 1);
    }
    // Keeps the frame alive across the call (no tail call).
    core::hint::black_box(&page);
}

fn last_errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

fn read_trimmed(path: &str) -> Option<String> {
    std::fs::read_to_string(path).ok().map(|s| s.trim().to_string())
}

fn errno_name(e: i32) -> String {
    let name = match e {
        libc::EPERM => "EPERM",
        libc::ENOENT => "ENOENT",
        libc::ESRCH => "ESRCH",
        libc::EINTR => "EINTR",
        libc::EAGAIN => "EAGAIN",
        libc::ENOMEM => "ENOMEM",
        libc::EACCES => "EACCES",
        libc::EFAULT => "EFAULT",
        libc::EBUSY => "EBUSY",
        libc::EINVAL => "EINVAL",
        libc::ENOSYS => "ENOSYS",
        libc::ENOTSUP => "ENOTSUP",
        _ => return format!("errno {e}"),
    };
    name.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_priority_is_named_under_enforce_and_warned_under_warn() {
        let mut s = RtSettings { fifo_priority: Some(1000), policy: RtPolicy::Enforce, ..RtSettings::none() };
        let s2 = s.clone();
        let e = std::thread::spawn(move || apply(&s2).unwrap_err()).join().unwrap();
        let msg = e.to_string();
        assert!(msg.starts_with("SCHED_FIFO priority 1000: "), "{msg}");
        assert!(msg.contains("(EINVAL)") && msg.contains("Invalid argument"), "{msg}");
        assert!(msg.contains("1..=99"), "{msg}");
        s.policy = RtPolicy::Warn;
        let r = std::thread::spawn(move || apply(&s)).join().unwrap().unwrap();
        assert_eq!(r.fifo_priority, None);
        assert_eq!(r.warnings.len(), 1);
        assert!(r.warnings[0].starts_with("SCHED_FIFO priority 1000"), "{:?}", r.warnings);
    }

    #[test]
    fn bad_cpu_and_oversized_prefault_fail_with_their_names() {
        let cpus = CpuList::from_slice(&[MAX_CPUS * 64]).unwrap();
        let e = set_affinity(&cpus).unwrap_err();
        assert_eq!(e.errno, libc::EINVAL);
        assert!(e.to_string().starts_with("CPU affinity [1024]: Invalid argument (EINVAL): "), "{e}");
        let e = set_affinity(&CpuList::new()).unwrap_err();
        assert!(e.to_string().starts_with("CPU affinity []"), "{e}");
        let e = std::thread::Builder::new()
            .stack_size(256 * 1024)
            .spawn(|| prefault_stack(10_000))
            .unwrap()
            .join()
            .unwrap()
            .unwrap_err();
        assert!(e.to_string().starts_with("stack prefault of 10000 KiB: Invalid argument (EINVAL): only "), "{e}");
        // A feasible one works on a small thread.
        std::thread::Builder::new()
            .stack_size(512 * 1024)
            .spawn(|| prefault_stack(256))
            .unwrap()
            .join()
            .unwrap()
            .unwrap();
    }

    #[test]
    fn affinity_to_an_allowed_cpu_applies() {
        let allowed = current_affinity();
        let one = CpuList::from_slice(&allowed[..1]).unwrap();
        let got = std::thread::spawn(move || {
            let s = RtSettings { cpus: Some(one), policy: RtPolicy::Enforce, ..RtSettings::none() };
            let r = apply(&s).unwrap();
            (r, current_affinity())
        })
        .join()
        .unwrap();
        assert_eq!(got.0.cpus.as_deref(), Some(&allowed[..1]));
        assert_eq!(got.1.as_slice(), &allowed[..1]);
    }

    /// Drop CAP_SYS_NICE from the calling thread's effective set (the raw
    /// capset syscall is per-thread). Returns false where that is impossible.
    fn drop_cap_sys_nice() -> bool {
        #[repr(C)]
        struct Header {
            version: u32,
            pid: i32,
        }
        #[repr(C)]
        #[derive(Clone, Copy, Default)]
        struct Data {
            effective: u32,
            permitted: u32,
            inheritable: u32,
        }
        const V3: u32 = 0x2008_0522;
        const CAP_SYS_NICE: u32 = 23;
        let mut h = Header { version: V3, pid: 0 };
        let mut d = [Data::default(); 2];
        // SAFETY: valid header and a two-element data array, as V3 needs.
        unsafe {
            if libc::syscall(libc::SYS_capget, &mut h as *mut Header, d.as_mut_ptr()) != 0 {
                return false;
            }
            d[0].effective &= !(1 << CAP_SYS_NICE);
            h = Header { version: V3, pid: 0 };
            libc::syscall(libc::SYS_capset, &mut h as *mut Header, d.as_ptr()) == 0
        }
    }

    #[test]
    fn without_cap_sys_nice_fifo_warns_eperm_with_the_fix_and_enforce_errors() {
        let out = std::thread::spawn(|| {
            // SAFETY: plain query.
            let rtprio_limit = unsafe {
                let mut l: libc::rlimit = core::mem::zeroed();
                libc::getrlimit(libc::RLIMIT_RTPRIO, &mut l);
                l.rlim_cur
            };
            if !drop_cap_sys_nice() || rtprio_limit >= 80 {
                return None; // cannot make this thread unprivileged here
            }
            let warn = apply(&RtSettings { fifo_priority: Some(80), ..RtSettings::none() });
            let enforce =
                apply(&RtSettings { fifo_priority: Some(80), policy: RtPolicy::Enforce, ..RtSettings::none() });
            Some((warn, enforce, current_scheduling()))
        })
        .join()
        .unwrap();
        let Some((warn, enforce, sched)) = out else {
            std::eprintln!("skipped: cannot drop CAP_SYS_NICE here");
            return;
        };
        let warn = warn.unwrap();
        assert_eq!(warn.fifo_priority, None);
        assert_eq!(warn.warnings.len(), 1);
        let w = &warn.warnings[0];
        assert!(w.starts_with("SCHED_FIFO priority 80: Operation not permitted (EPERM): run as root"), "{w}");
        assert!(w.contains("CAP_SYS_NICE") && w.contains("rtprio") && w.contains("limits.conf"), "{w}");
        let e = enforce.unwrap_err();
        assert_eq!(e.errno, libc::EPERM);
        assert_eq!(e.setting, RtSetting::FifoPriority(80));
        assert_ne!(sched.0, libc::SCHED_FIFO);
    }

    /// The PM QoS request: held (and reported) where the device is writable,
    /// otherwise an error that names the setting and says how to grant it.
    /// Either way `apply` under `Warn` goes on with the other settings.
    #[test]
    fn cpu_latency_bound_is_held_or_named_with_its_fix() {
        let writable = std::fs::OpenOptions::new().write(true).open("/dev/cpu_dma_latency").is_ok();
        let rep = apply(&RtSettings { cpu_latency_us: Some(5), prefault_stack_kib: 16, ..RtSettings::none() }).unwrap();
        assert_eq!(rep.stack_prefaulted_kib, 16, "the other settings still apply");
        if writable {
            assert_eq!(rep.cpu_latency_us, Some(5));
            assert!(rep.all_applied(), "{:?}", rep.warnings);
            assert_eq!(held_cpu_latency(), Some(5));
            // A second request replaces the bound on the same descriptor.
            hold_cpu_latency(0).unwrap();
            assert_eq!(held_cpu_latency(), Some(0));
        } else {
            assert_eq!(rep.cpu_latency_us, None);
            assert_eq!(rep.warnings.len(), 1);
            let w = &rep.warnings[0];
            assert!(w.starts_with("CPU latency bound of 5 us (/dev/cpu_dma_latency)"), "{w}");
            assert!(w.contains("udev") || w.contains("PM QoS"), "{w}");
            let e = hold_cpu_latency(5).unwrap_err();
            assert_eq!(e.setting, RtSetting::CpuLatency(5));
        }
    }
}
