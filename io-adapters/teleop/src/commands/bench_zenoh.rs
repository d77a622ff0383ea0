//! `teleop bench zenoh --messages N --json`: obstacle messages over Zenoh on
//! loopback, publish -> the controller's obstacle slot, beside the
//! in-process path (perception thread -> slot), and the 1 ms control loop's
//! cycle time with and without the Zenoh traffic, A/B in one run.
//!
//! Two Zenoh sessions in this process, joined over a real loopback TCP
//! connection (a free port); the subscriber is the controller's own
//! (`teleop_zenoh::obstacles::ObstacleSubscriber`, validation and stamp
//! mapping included). The loop runs the bench scene's controller (horizon
//! mode, 8 knots, by default; `--single-step`) on its own thread while the
//! publisher alternates one second of messages with one second of silence.
//!
//! With `--realtime`, as a deployment runs it (`docs/deployment-rt.md`):
//! the loop thread SCHED_FIFO 80 on the last CPU, memory locked, and every
//! other thread (Zenoh's, the publisher's) on the other CPUs; where a setting
//! cannot be applied the run goes on and `loop.realtime.warnings` says why.
//! With `--lowlatency`, both sessions use Zenoh's low-latency transport
//! (`zenoh.lowlatency`). Zenoh's own thread counts come from its
//! `ZENOH_RUNTIME` environment variable (docs/deployment-rt.md, 7a).
//!
//! Prints `{"messages", "obstacles", "payload_bytes", "rate_hz", "lowlatency",
//! "zenoh": {"received", "p50_us", "p99_us", "p999_us", "max_us"},
//! "in_process": {...same...}, "loop": {"horizon", "with_traffic":
//! {"cycles", "p50_us", "p99_us", "p999_us"}, "without_traffic": {...},
//! "realtime": null or {"fifo_priority", "loop_cpu", "other_cpus", "warnings"}}}`.
//! Not real-time.

use super::CliError;
use crate::bench_scene::{circle_target, obstacle_scene};
use rt_core::controller::{Controller, UpdateMode};
use rt_core::kinematics::{forward_kinematics, Kinematics};
use rt_core::model::{MAX_JOINTS, READY_Q};
use rt_core::obstacles::ObstacleBuffer;
use rt_core::optimizer::SolverConfig;
use rt_core::shaping::ShapingConfig;
use rt_core::slot::Slot;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use teleop_runtime::timing::{monotonic_ns, percentiles_us, sleep_until_ns, MonotonicClock, Percentiles};
use teleop_runtime::AttachObstacles;
use teleop_zenoh::obstacles::{ObstaclePublisher, ObstacleSubscriber, StampClock};
use teleop_zenoh::ZenohConfig;

/// Arguments of `teleop bench zenoh`.
#[derive(clap::Args, Debug)]
pub struct ZenohBenchArgs {
    /// Obstacle messages to time (each path).
    #[arg(long, default_value_t = 2000)]
    messages: usize,
    /// Primitives per message.
    #[arg(long, default_value_t = 64)]
    obstacles: usize,
    /// Messages per second (perception's rate is about 30).
    #[arg(long, default_value_t = 100.0)]
    rate_hz: f64,
    /// Horizon knots of the control loop timed beside the traffic.
    #[arg(long, value_name = "H", default_value_t = crate::DEFAULT_HORIZON_KNOTS)]
    horizon: u32,
    /// The control loop in single-step mode.
    #[arg(long, conflicts_with = "horizon")]
    single_step: bool,
    /// Run the loop as deployed: SCHED_FIFO 80 on the last CPU, memory
    /// locked, every other thread on the other CPUs.
    #[arg(long)]
    realtime: bool,
    /// Both sessions on Zenoh's low-latency transport (`zenoh.lowlatency`).
    #[arg(long)]
    lowlatency: bool,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `--realtime`'s split of the CPUs: the loop's and everyone else's.
struct RtSplit {
    loop_cpu: usize,
    others: rt_core::rt_setup::CpuList,
    warnings: Vec<String>,
}

impl RtSplit {
    /// Pin the calling thread (and so every thread it starts from now on,
    /// Zenoh's runtime included) off the loop's CPU. Not real-time.
    fn pin_others() -> Self {
        use rt_core::rt_setup::{apply, CpuList, RtPolicy, RtSettings, MAX_CPUS};
        let n = std::thread::available_parallelism().map_or(1, |n| n.get()).min(MAX_CPUS);
        let loop_cpu = n - 1;
        let mut others = CpuList::new();
        for c in 0..loop_cpu.max(1) {
            let _ = others.push(c);
        }
        let mut warnings = Vec::new();
        if n < 2 {
            warnings.push("one CPU: the loop shares it with every other thread".to_string());
        } else {
            let s = RtSettings { cpus: Some(others.clone()), policy: RtPolicy::Warn, ..RtSettings::none() };
            warnings.extend(apply(&s).map(|r| r.warnings).unwrap_or_else(|e| vec![e.to_string()]));
        }
        RtSplit { loop_cpu, others, warnings }
    }
}

fn figures(p: &Percentiles, n: usize) -> serde_json::Value {
    serde_json::json!({"received": n, "p50_us": p.p50, "p99_us": p.p99, "p999_us": p.p999, "max_us": p.max})
}

/// Run `teleop bench zenoh`.
pub fn run(a: &ZenohBenchArgs) -> Result<(), CliError> {
    if a.obstacles == 0 || a.obstacles > rt_core::obstacles::MAX_OBSTACLES {
        return Err(CliError::usage(format!("--obstacles: 1 to {}", rt_core::obstacles::MAX_OBSTACLES)));
    }
    if !(a.rate_hz.is_finite() && a.rate_hz > 0.0 && a.rate_hz <= 1000.0) || a.messages == 0 {
        return Err(CliError::usage("--rate-hz: (0, 1000]; --messages: at least 1"));
    }
    let model = super::bench::fr3()?;
    let mut q0 = [0.0; MAX_JOINTS];
    q0[..7].copy_from_slice(&READY_Q);
    let scene = obstacle_scene(&model, &q0, a.obstacles, 6.min(a.obstacles - 1), 42);
    let payload_bytes = teleop_zenoh::codec::encode_obstacles("bench", 1, 1, 1, &scene).len();
    // Before any Zenoh thread exists: they inherit this thread's CPUs.
    let split = a.realtime.then(RtSplit::pin_others);
    let loop_rt = split.as_ref().map(|s| {
        let mut cpus = rt_core::rt_setup::CpuList::new();
        let _ = cpus.push(s.loop_cpu);
        rt_core::rt_setup::RtSettings {
            cpus: Some(cpus),
            ..rt_core::rt_setup::RtSettings::realtime(80, rt_core::rt_setup::RtPolicy::Warn)
        }
    });

    // The controller's side and the publisher's, over loopback TCP.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| CliError::runtime(format!("no free loopback port: {e}")))?
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let sub_cfg = ZenohConfig { listen: vec![ep.clone()], lowlatency: a.lowlatency, ..ZenohConfig::loopback("bench") };
    let pub_cfg = ZenohConfig { connect: vec![ep], lowlatency: a.lowlatency, ..ZenohConfig::loopback("bench") };
    let sub = ObstacleSubscriber::open(&sub_cfg, StampClock::default()).map_err(CliError::runtime)?;
    let slot: &'static Slot<ObstacleBuffer> = Box::leak(Box::new(Slot::new(ObstacleBuffer::new())));
    let (tx, rx) = crossbeam_channel::bounded::<ObstacleBuffer>(256);
    let drain = std::thread::spawn(move || while rx.recv().is_ok() {});
    sub.attach(slot.writer().ok_or_else(|| CliError::runtime("slot writer taken"))?, tx);
    sub.intake().enable_latency_log(a.messages + 16);
    let pub_session = pub_cfg.open().map_err(CliError::runtime)?;
    let mut publisher = ObstaclePublisher::new(&pub_session, &pub_cfg).map_err(CliError::runtime)?;
    // Until the two sessions see each other (the first message arrives).
    let t_wait = std::time::Instant::now();
    let mut warm = 0u64;
    while sub.intake().counters().accepted == 0 {
        if t_wait.elapsed().as_secs() > 10 {
            return Err(CliError::runtime("zenoh: the two sessions did not connect within 10 s"));
        }
        warm = publisher.publish(&scene, teleop_zenoh::unix_now_ns()).map_err(CliError::runtime)?;
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(100));
    let _ = sub.intake().take_latency_log();
    sub.intake().enable_latency_log(a.messages + 16);

    // The control loop, on its own thread, for the whole measurement.
    let mut cfg = SolverConfig::default();
    let horizon = crate::knots_or_single_step(a.single_step, a.horizon);
    if let Some(h) = horizon {
        cfg.mode = rt_core::optimizer::SolverMode::Horizon;
        cfg.horizon.knots = h;
        cfg.validate().map_err(|e| CliError::usage(format!("--horizon: {e}")))?;
    }
    let mut ctl =
        Controller::new(&model, cfg, ShapingConfig::default(), &q0).map_err(|e| CliError::usage(e.to_string()))?;
    let stop = Arc::new(AtomicBool::new(false));
    let traffic = Arc::new(AtomicBool::new(false));
    let (stop2, traffic2, model2, scene2) = (stop.clone(), traffic.clone(), model.clone(), scene);
    let control = std::thread::spawn(move || {
        // (the SCHED_FIFO priority obtained, the warnings)
        let rt_applied = loop_rt.map(|rt| match rt_core::rt_setup::apply(&rt) {
            Ok(r) => (r.fifo_priority, r.warnings),
            Err(e) => (None, vec![e.to_string()]),
        });
        let mut kin = Kinematics::new();
        forward_kinematics(&model2, &q0, &mut kin);
        let start = kin.world_t_tip;
        let (mut with, mut without) = (Vec::new(), Vec::new());
        let period = 1_000_000;
        let mut next = monotonic_ns() + period;
        let mut k = 0u64;
        while !stop2.load(Ordering::Relaxed) {
            sleep_until_ns(next);
            next += period;
            let target = circle_target(&start, k as f64 * 1e-3);
            let on = traffic2.load(Ordering::Relaxed);
            let t0 = monotonic_ns();
            let _ = ctl.update(&model2, &target, &scene2, 1.0, UpdateMode::Track, &MonotonicClock);
            let dt = monotonic_ns() - t0;
            if k >= 1000 {
                if on {
                    with.push(dt)
                } else {
                    without.push(dt)
                }
            }
            k += 1;
            let now = monotonic_ns();
            while next < now {
                next += period;
            }
        }
        (with, without, rt_applied)
    });

    // Zenoh: one second of messages, one second of silence, until done.
    let period_ns = (1e9 / a.rate_hz) as u64;
    let mut sent_at = std::collections::HashMap::with_capacity(a.messages);
    let mut sent = 0usize;
    let mut next = monotonic_ns();
    while sent < a.messages {
        traffic.store(true, Ordering::Relaxed);
        let block_end = monotonic_ns() + 1_000_000_000;
        while sent < a.messages && monotonic_ns() < block_end {
            sleep_until_ns(next);
            next += period_ns;
            let t0 = monotonic_ns();
            let seq = publisher.publish(&scene, teleop_zenoh::unix_now_ns()).map_err(CliError::runtime)?;
            sent_at.insert(seq, t0);
            sent += 1;
        }
        std::thread::sleep(std::time::Duration::from_millis(50)); // the last ones arrive
        traffic.store(false, Ordering::Relaxed);
        std::thread::sleep(std::time::Duration::from_millis(950));
        next = monotonic_ns();
    }
    let log = sub.intake().take_latency_log();
    let zenoh_ns: Vec<u64> = log
        .iter()
        .filter(|(s, _)| *s > warm)
        .filter_map(|(s, t)| sent_at.get(s).map(|t0| t.saturating_sub(*t0)))
        .collect();

    // The in-process path, as the runtime's perception thread does it.
    let slot2: &'static Slot<ObstacleBuffer> = Box::leak(Box::new(Slot::new(ObstacleBuffer::new())));
    let mut writer = slot2.writer().ok_or_else(|| CliError::runtime("slot writer taken"))?;
    let (tx2, rx2) = crossbeam_channel::bounded::<ObstacleBuffer>(256);
    let drain2 = std::thread::spawn(move || while rx2.recv().is_ok() {});
    let mut local_ns = Vec::with_capacity(a.messages);
    let mut next = monotonic_ns();
    for i in 0..a.messages {
        sleep_until_ns(next);
        next += period_ns;
        let t0 = monotonic_ns();
        let mut b = scene;
        b.seq = i as u64 + 1;
        b.stamp_ns = t0;
        let _ = tx2.send(b);
        writer.write_in_place(t0, |s| *s = b);
        local_ns.push(monotonic_ns() - t0);
    }
    drop(tx2);
    let _ = drain2.join();
    stop.store(true, Ordering::Relaxed);
    let (with, without, rt_applied) =
        control.join().map_err(|_| CliError::runtime("the control loop thread panicked"))?;
    let counters = sub.intake().counters();
    drop(sub);
    let _ = drain.join();
    let z = percentiles_us(&zenoh_ns);
    let l = percentiles_us(&local_ns);
    let (lw, lo) = (percentiles_us(&with), percentiles_us(&without));
    let loop_fig = |p: &Percentiles, n: usize| serde_json::json!({"cycles": n, "p50_us": p.p50, "p99_us": p.p99, "p999_us": p.p999, "max_us": p.max});
    let json = serde_json::json!({
        "messages": a.messages,
        "obstacles": a.obstacles,
        "payload_bytes": payload_bytes,
        "rate_hz": a.rate_hz,
        "lowlatency": a.lowlatency,
        "zenoh": figures(&z, zenoh_ns.len()),
        "in_process": figures(&l, local_ns.len()),
        "refused": counters.received - counters.accepted,
        "loop": {
            "horizon": horizon.unwrap_or(0),
            "with_traffic": loop_fig(&lw, with.len()),
            "without_traffic": loop_fig(&lo, without.len()),
            "realtime": split.map(|s| {
                let (fifo, loop_warnings) = rt_applied.unwrap_or_default();
                let warnings: Vec<String> = s.warnings.into_iter().chain(loop_warnings).collect();
                serde_json::json!({
                    "fifo_priority": fifo,
                    "loop_cpu": s.loop_cpu,
                    "other_cpus": s.others.as_slice(),
                    "warnings": warnings,
                })
            }),
        },
    });
    if a.json {
        println!("{json}");
    } else {
        println!(
            "obstacles over zenoh ({} primitives, {} B): p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us ({} of {}); \
             in-process p99 {:.2} us; loop p99 {:.1} us with traffic, {:.1} us without",
            a.obstacles,
            payload_bytes,
            z.p50,
            z.p99,
            z.p999,
            zenoh_ns.len(),
            a.messages,
            l.p99,
            lw.p99,
            lo.p99
        );
    }
    Ok(())
}
