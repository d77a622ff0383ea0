//! 1 kHz timing of the real controller on the fixed-rate executor: the FR3
//! tracking a circling target among 64 obstacles, one `Controller::update`
//! per 1 ms cycle, for `TELEOP_TIMING_SECONDS` seconds (default 60).
//!
//! Prints one line `TIMING_JSON {...}` with wake-up jitter and compute-time
//! percentiles, missed periods and the real-time settings that applied, and
//! gates only generous bounds (this runs on shared, non-PREEMPT_RT CI
//! machines): missed periods below 2 % of cycles, p99 wake-up jitter below
//! 500 us. Set `TELEOP_TIMING_CPU=N` to pin the loop to CPU N.

use hil_tests::closed_loop::{fr3, ready, tip_pose};
use rt_core::clock::NoClock;
use rt_core::controller::{Controller, UpdateMode};
use rt_core::executor::{CycleInfo, Executor, ExecutorConfig, HistogramSummary};
use rt_core::optimizer::SolverConfig;
use rt_core::rt_setup::{CpuList, RtPolicy, RtSettings};
use rt_core::shaping::ShapingConfig;
use teleop::bench_scene::{circle_target, obstacle_scene};

fn json_str(s: &str) -> String {
    let mut out = String::from("\"");
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => out.push_str(&format!("\\u{:04x}", c as u32)),
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

fn json_hist(h: &HistogramSummary) -> String {
    format!(
        "{{\"count\":{},\"mean\":{},\"p50\":{},\"p99\":{},\"p999\":{},\"max\":{},\"over_2ms\":{}}}",
        h.count, h.mean_ns, h.p50_ns, h.p99_ns, h.p999_ns, h.max_ns, h.overflow
    )
}

#[test]
fn controller_at_1khz_meets_generous_timing_bounds() {
    let seconds: f64 = std::env::var("TELEOP_TIMING_SECONDS")
        .ok()
        .map(|s| s.trim().parse().expect("TELEOP_TIMING_SECONDS must be a number of seconds"))
        .unwrap_or(60.0);
    assert!(seconds > 0.0, "TELEOP_TIMING_SECONDS must be positive");
    let cycles = ((seconds * 1000.0).round() as u64).max(1);

    let model = fr3();
    let q0 = ready();
    let start = tip_pose(&model, &q0);
    let obstacles = obstacle_scene(&model, &q0, 64, 6, 42);
    let mut ctl = Controller::new(&model, SolverConfig::default(), ShapingConfig::default(), &q0)
        .expect("valid controller configuration");

    let mut rt = RtSettings::realtime(80, RtPolicy::Warn);
    if let Ok(cpu) = std::env::var("TELEOP_TIMING_CPU") {
        let cpu: usize = cpu.trim().parse().expect("TELEOP_TIMING_CPU must be a CPU index");
        rt.cpus = Some(CpuList::from_slice(&[cpu]).unwrap());
    }
    let config = ExecutorConfig { rt, ..ExecutorConfig::default() };

    // The cycle: time from the deadline grid (skipped periods advance it),
    // one controller update, a checksum so nothing is optimized away. No
    // allocation (hil-tests/tests/no_alloc_cycle.rs checks `update`).
    let mut first_ns = 0u64;
    let mut checksum = 0.0f64;
    let cycle = move |i: &CycleInfo| {
        if i.index == 0 {
            first_ns = i.scheduled_ns;
        }
        let t = (i.scheduled_ns - first_ns) as f64 * 1e-9;
        let target = circle_target(&start, t);
        let out = ctl.update(&model, &target, &obstacles, 1.0, UpdateMode::Track, &NoClock);
        checksum += out.q_cmd[0];
        std::hint::black_box(checksum);
        i.index + 1 < cycles
    };

    let t0 = std::time::Instant::now();
    let ex = Executor::spawn(&config, cycle).expect("executor starts (Warn policy)");
    let report = ex.rt_report().clone();
    let hb = ex.heartbeat_counter();
    // Wait for the run while the stats stay readable; stop it if it hangs.
    while !ex.is_finished() {
        std::thread::sleep(std::time::Duration::from_millis(200));
        assert!(t0.elapsed().as_secs_f64() < seconds * 1.5 + 10.0, "the executor did not finish");
    }
    let stats = ex.stats();
    let _ = ex.join().expect("the cycle did not panic");
    let wall = t0.elapsed().as_secs_f64();

    let warnings: Vec<String> = report.warnings.iter().map(|w| json_str(w)).collect();
    let kernel = std::fs::read_to_string("/proc/sys/kernel/version").unwrap_or_default();
    let preempt_rt = std::fs::read_to_string("/sys/kernel/realtime").map(|s| s.trim() == "1").unwrap_or(false);
    println!(
        "TIMING_JSON {{\"seconds\":{seconds},\"wall_s\":{wall:.3},\"period_ns\":1000000,\"cycles\":{},\
         \"missed_periods\":{},\"jitter_ns\":{},\"compute_ns\":{},\"fifo_priority\":{},\"memory_locked\":{},\
         \"cpus\":{},\"preempt_rt\":{preempt_rt},\"kernel\":{},\"warnings\":[{}]}}",
        stats.cycles,
        stats.missed_periods,
        json_hist(&stats.jitter),
        json_hist(&stats.compute),
        report.fifo_priority.map_or("null".to_string(), |p| p.to_string()),
        report.memory_locked,
        report.cpus.as_ref().map_or("null".to_string(), |c| format!("{:?}", c.as_slice())),
        json_str(kernel.trim()),
        warnings.join(",")
    );

    assert_eq!(stats.cycles, cycles);
    assert_eq!(hb.load(std::sync::atomic::Ordering::SeqCst), cycles);
    assert!(
        (stats.missed_periods as f64) < 0.02 * cycles as f64,
        "{} missed periods in {cycles} cycles (bound 2 %)",
        stats.missed_periods
    );
    assert!(stats.jitter.p99_ns < 500_000, "p99 wake-up jitter {} ns (bound 500 us)", stats.jitter.p99_ns);
}
