//! `teleop bench operator-link --messages N --json`: latency of the operator
//! link over real loopback sockets, ZMQ and WebSocket, measured in one run.
//!
//! A sender thread publishes VR messages at `--rate-hz`; the link's endpoint
//! threads receive, validate, map and publish them into an operator slot; a
//! reader thread spins on the slot. Per message:
//! * `arrival_to_slot_us`: from the endpoint's receive returning to the
//!   value published in the slot (the core's next read sees it): the
//!   link's own cost (parse, checks, mapping, publish);
//! * `arrival_to_reader_us`: to the moment the spinning reader saw it (adds
//!   the reader's scheduling; it misses values overwritten in between);
//! * `send_to_reader_us`: from the sender's `send` (adds the loopback transport).
//!
//! Prints `{"transports": [{"transport", "messages", "received",
//! "arrival_to_slot_us": {"p50", "p99", "p999", "max", "mean"},
//! "arrival_to_reader_us": {...}, "send_to_reader_us": {...}}],
//! "goal_arrival_to_slot_p99_us": 50}`.

use super::CliError;
use rt_core::control_core::OperatorSample;
use rt_core::slot::Slot;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use teleop_operator::link::{LinkConfig, OperatorLink};
use teleop_operator::mapping::{MappingConfig, MappingMode};
use teleop_operator::message::{to_json, Buttons};
use teleop_operator::web::{WebConfig, WebServer};
use teleop_operator::zmq_input::ZmqInput;
use teleop_runtime::timing::{monotonic_ns, percentiles_us, sleep_until_ns};

/// Arguments of `teleop bench operator-link`.
#[derive(clap::Args, Debug)]
pub struct OperatorBenchArgs {
    /// Messages per transport.
    #[arg(long, default_value_t = 10_000)]
    messages: usize,
    /// Send rate, messages per second.
    #[arg(long, default_value_t = 1000.0)]
    rate_hz: f64,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

fn dist(p: teleop_runtime::timing::Percentiles) -> serde_json::Value {
    serde_json::json!({"p50": p.p50, "p99": p.p99, "p999": p.p999, "max": p.max, "mean": p.avg})
}

/// Run `teleop bench operator-link`. Not real-time.
pub fn run(a: &OperatorBenchArgs) -> Result<(), CliError> {
    if a.messages == 0 || a.messages > 1_000_000 {
        return Err(CliError::usage("--messages: 1..=1000000"));
    }
    if !(a.rate_hz > 0.0 && a.rate_hz <= 20_000.0) {
        return Err(CliError::usage("--rate-hz: (0, 20000]"));
    }
    let mut results = Vec::new();
    for transport in ["zmq", "websocket"] {
        results.push(run_one(transport, a)?);
    }
    let json = serde_json::json!({"transports": results, "rate_hz": a.rate_hz, "goal_arrival_to_slot_p99_us": 50.0});
    if a.json {
        println!("{json}");
    } else {
        for r in &results {
            println!(
                "{}: {} of {} messages; arrival->slot p50 {:.1} us, p99 {:.1} us; send->reader p50 {:.1} us, p99 {:.1} us",
                r["transport"].as_str().unwrap_or(""),
                r["received"],
                r["messages"],
                r["arrival_to_slot_us"]["p50"].as_f64().unwrap_or(0.0),
                r["arrival_to_slot_us"]["p99"].as_f64().unwrap_or(0.0),
                r["send_to_reader_us"]["p50"].as_f64().unwrap_or(0.0),
                r["send_to_reader_us"]["p99"].as_f64().unwrap_or(0.0),
            );
        }
    }
    Ok(())
}

fn run_one(transport: &str, a: &OperatorBenchArgs) -> Result<serde_json::Value, CliError> {
    let slot: &'static Slot<OperatorSample> = Box::leak(Box::new(Slot::new(OperatorSample::EMPTY)));
    let cfg = LinkConfig {
        mapping: MappingConfig { mode: MappingMode::Absolute, ..Default::default() },
        max_rate_hz: a.rate_hz * 2.0 + 100.0,
        burst: 1000.0,
        ..Default::default()
    };
    let link = Arc::new(OperatorLink::new(cfg, None));
    link.enable_latency_log(a.messages);
    link.attach(slot.writer().ok_or_else(|| CliError::runtime("slot writer"))?);
    let n = a.messages;
    let send_ns: Arc<Vec<AtomicU64>> = Arc::new((0..n + 1).map(|_| AtomicU64::new(0)).collect());
    let done = Arc::new(AtomicBool::new(false));
    // The reader: spins on the slot like the core reads it, once per change.
    let mut reader = slot.reader().ok_or_else(|| CliError::runtime("slot reader"))?;
    let (d2, s2) = (done.clone(), send_ns.clone());
    let reader_thread = std::thread::spawn(move || {
        let mut arrival = Vec::with_capacity(n);
        let mut send = Vec::with_capacity(n);
        let mut last = 0u64;
        while !d2.load(Ordering::Acquire) {
            let (v, _) = reader.latest();
            if v.value.seq != last {
                let now = monotonic_ns();
                last = v.value.seq;
                arrival.push(now.saturating_sub(v.value.stamp_ns));
                // Published seq k is the k-th accepted message; all are valid, so k-th sent.
                let sent = s2.get(last as usize).map(|s| s.load(Ordering::Acquire)).unwrap_or(0);
                if sent != 0 {
                    send.push(now.saturating_sub(sent));
                }
            }
            std::hint::spin_loop();
        }
        (arrival, send)
    });
    let msg = |i: usize| {
        let x = 0.3 + 0.05 * (i as f64 * 1e-3).sin();
        to_json(
            i as u64,
            monotonic_ns(),
            [x, 0.0, 0.4],
            [0.0, 0.0, 0.0, 1.0],
            Buttons { deadman: true, ..Default::default() },
        )
    };
    let period = (1e9 / a.rate_hz) as u64;
    match transport {
        "zmq" => {
            let z = ZmqInput::spawn("tcp://127.0.0.1:*", link.clone(), false).map_err(CliError::runtime)?;
            let ctx = zmq::Context::new();
            let s = ctx.socket(zmq::PUB).map_err(|e| CliError::runtime(e.to_string()))?;
            s.connect(&z.endpoint).map_err(|e| CliError::runtime(e.to_string()))?;
            // ZMQ's slow joiner: probe until the link sees one.
            let t0 = monotonic_ns();
            while link.counters().malformed == 0 && monotonic_ns() - t0 < 5_000_000_000 {
                let _ = s.send("probe", 0);
                std::thread::sleep(std::time::Duration::from_millis(10));
            }
            let mut next = monotonic_ns();
            for i in 1..=n {
                sleep_until_ns(next);
                next += period;
                let m = msg(i);
                send_ns[i].store(monotonic_ns(), Ordering::Release);
                s.send(m.as_str(), 0).map_err(|e| CliError::runtime(e.to_string()))?;
            }
            std::thread::sleep(std::time::Duration::from_millis(200));
            z.stop();
        }
        _ => {
            let w = WebServer::spawn(
                WebConfig {
                    state_hz: 1.0,
                    max_connections: 2,
                    robot_name: "fr3".into(),
                    ..WebConfig::new("127.0.0.1:0".parse().expect("an address"))
                },
                link.clone(),
                None,
            )
            .map_err(CliError::runtime)?;
            let (mut ws, _) = tungstenite::connect(format!("ws://{}/ws", w.local_addr))
                .map_err(|e| CliError::runtime(format!("websocket: {e}")))?;
            let mut next = monotonic_ns();
            for i in 1..=n {
                sleep_until_ns(next);
                next += period;
                let m = msg(i);
                send_ns[i].store(monotonic_ns(), Ordering::Release);
                ws.send(tungstenite::Message::text(m)).map_err(|e| CliError::runtime(format!("websocket: {e}")))?;
            }
            std::thread::sleep(std::time::Duration::from_millis(200));
            let _ = ws.close(None);
            w.stop();
        }
    }
    done.store(true, Ordering::Release);
    let (arrival, send) = reader_thread.join().map_err(|_| CliError::runtime("reader thread"))?;
    let c = link.counters();
    Ok(serde_json::json!({
        "transport": transport,
        "messages": n,
        "received": c.accepted,
        "seen_by_reader": arrival.len(),
        "rejected": c.malformed.saturating_sub(1)
            + c.jump
            + c.out_of_order
            + c.seq_out_of_range
            + c.stamp_out_of_range
            + c.flood
            + c.outside_workspace,
        "arrival_to_slot_us": dist(percentiles_us(&link.take_latency_log())),
        "arrival_to_reader_us": dist(percentiles_us(&arrival)),
        "send_to_reader_us": dist(percentiles_us(&send)),
    }))
}
