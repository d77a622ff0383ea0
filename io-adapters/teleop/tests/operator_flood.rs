//! `teleop serve` with the live operator link under the floods of issue 17
//! (items 11 and 12), A/B in one test: the same run without and with a flood.
//! The flood: a refused second ZMQ publisher sending about 40 000 valid
//! messages per second (another `operator` name) and 200 silent TCP
//! connections to the page's port, renewed every 0.5 s. The real operator
//! (90 Hz over ZMQ) must get every message accepted in both runs, the
//! control loop's p99 must stay within noise, and the page must be served
//! within 100 ms throughout the flood.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use teleop_operator::message::{to_json, Buttons};
use teleop_runtime::timing::monotonic_ns;

const HELD: Buttons = Buttons { deadman: true, clutch: false, gripper: false };
/// How long the operator sends in each run, s (the service runs 1.5 s longer).
const SEND_S: f64 = 2.5;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// GET `path`: the status line and the time to the whole answer.
fn get(addr: SocketAddr, path: &str) -> Option<(String, Duration)> {
    let t0 = Instant::now();
    let mut h = TcpStream::connect(addr).ok()?;
    h.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    h.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes()).ok()?;
    let mut resp = Vec::new();
    let _ = h.read_to_end(&mut resp);
    Some((String::from_utf8_lossy(&resp).lines().next().unwrap_or("").to_string(), t0.elapsed()))
}

fn named(seq: u64, who: &str, p: [f64; 3], deadman: bool) -> String {
    let b = Buttons { deadman, ..HELD };
    let mut v: serde_json::Value =
        serde_json::from_str(&to_json(seq, monotonic_ns(), p, [0.0, 0.0, 0.0, 1.0], b)).unwrap();
    v["operator"] = who.into();
    v.to_string()
}

/// The floods of items 11 and 12, until `stop`.
fn start_flood(stop: &Arc<AtomicBool>, endpoint: &str, http: SocketAddr) -> Vec<std::thread::JoinHandle<()>> {
    let mut threads = Vec::new();
    // The ZMQ flood: 400 valid messages under another name every 10 ms.
    let (st, ep) = (stop.clone(), endpoint.to_string());
    threads.push(std::thread::spawn(move || {
        let ctx = zmq::Context::new();
        let m = ctx.socket(zmq::PUB).unwrap();
        m.connect(&ep).unwrap();
        let mut seq = 0;
        while !st.load(Ordering::Relaxed) {
            for _ in 0..400 {
                seq += 1;
                let _ = m.send(named(seq, "mallory", [0.1, 0.2, 0.3], true).as_str(), zmq::DONTWAIT);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }));
    // The connection flood: 200 silent connections, renewed every 0.5 s.
    let st = stop.clone();
    threads.push(std::thread::spawn(move || {
        while !st.load(Ordering::Relaxed) {
            let held: Vec<TcpStream> = (0..200).filter_map(|_| TcpStream::connect(http).ok()).collect();
            std::thread::sleep(Duration::from_millis(500));
            drop(held);
        }
    }));
    threads
}

struct Run {
    summary: serde_json::Value,
    sent: u64,
    /// The slowest page answer during the flood, ms (0 without one).
    page_worst_ms: f64,
    pages: u32,
}

fn run(flood: bool) -> Run {
    let (zport, hport) = (free_port(), free_port());
    let cal = concat!(env!("CARGO_MANIFEST_DIR"), "/../../calibration/example.toml");
    let web = concat!(env!("CARGO_MANIFEST_DIR"), "/../../web");
    let dir = std::env::temp_dir().join(format!("teleop-flood-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join(format!("flood-{flood}.toml"));
    std::fs::write(
        &cfg,
        format!(
            "version = 1\nduration_s = {}\n[robot]\nname = \"fr3\"\n[plant]\nkind = \"in-process\"\n\
             [realtime]\npolicy = \"warn\"\nfifo_priority = 80\n\
             # SUP-08 judges elapsed time; this shared VM stalls processes for tens of ms (173 ms seen in CI).\n\
             watchdog_stall_periods = 1000\n\
             [operator]\nsource = \"live\"\nzmq = \"tcp://127.0.0.1:{zport}\"\nhttp = \"127.0.0.1:{hport}\"\n\
             web_root = \"{web}\"\n\
             [calibration]\npath = \"{cal}\"\n\
             [core.supervisor]\nstate_timeout_ns = 200000000\nvr_hold_timeout_ns = 300000000\n",
            SEND_S + 2.5
        ),
    )
    .unwrap();
    let child = Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["serve", "--config", cfg.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let http: SocketAddr = format!("127.0.0.1:{hport}").parse().unwrap();
    let t0 = Instant::now();
    while get(http, "/status.json").is_none_or(|(l, _)| !l.contains("200")) {
        assert!(t0.elapsed() < Duration::from_secs(20), "teleop serve did not come up");
        std::thread::sleep(Duration::from_millis(20));
    }
    let endpoint = format!("tcp://127.0.0.1:{zport}");
    let ctx = zmq::Context::new();
    let alice = ctx.socket(zmq::PUB).unwrap();
    alice.connect(&endpoint).unwrap();
    // ZMQ's slow joiner: the subscription reaches the publisher within this (loopback; the pyzmq client waits as long).
    std::thread::sleep(Duration::from_millis(500));
    let stop = Arc::new(AtomicBool::new(false));
    let mut threads = Vec::new();
    // The operator: 90 Hz, a 5 cm circle, deadman held; after 0.3 s (she
    // holds control) the flood starts, and the page is fetched every 100 ms.
    let start = Instant::now();
    let mut sent = 0u64;
    let mut next = start;
    // The page is fetched every 100 ms on its own thread, so a slow fetch
    // never silences the operator (her stream is the other measurement).
    let mut pager: Option<std::thread::JoinHandle<(Duration, u32)>> = None;
    while start.elapsed().as_secs_f64() < SEND_S {
        let t = start.elapsed().as_secs_f64();
        let w = 2.0 * std::f64::consts::PI * t / 4.0;
        sent += 1;
        // The deadman released for the first 0.15 s, then held (SUP-07: a
        // deadman held from the first message never engages).
        let p = [0.1 + 0.05 * w.cos(), 0.2 + 0.05 * w.sin(), 0.3];
        alice.send(named(sent, "alice", p, t >= 0.15).as_str(), 0).unwrap();
        if flood && threads.is_empty() && t >= 0.3 {
            threads = start_flood(&stop, &endpoint, http);
            let st = stop.clone();
            pager = Some(std::thread::spawn(move || {
                let (mut worst, mut pages) = (Duration::ZERO, 0u32);
                while !st.load(Ordering::Relaxed) {
                    let (line, took) = get(http, "/").expect("the page answers");
                    assert!(line.contains("200"), "the page under the flood: {line}");
                    worst = worst.max(took);
                    pages += 1;
                    std::thread::sleep(Duration::from_millis(100));
                }
                (worst, pages)
            }));
        }
        next += Duration::from_nanos(1_000_000_000 / 90);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
    }
    stop.store(true, Ordering::Relaxed);
    for t in threads {
        t.join().unwrap();
    }
    let (page_worst, pages) = pager.map(|p| p.join().unwrap()).unwrap_or((Duration::ZERO, 0));
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(0), "{err}");
    let summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().last().unwrap()).unwrap();
    Run { summary, sent, page_worst_ms: page_worst.as_secs_f64() * 1e3, pages }
}

#[test]
fn floods_cost_the_operator_nothing_in_a_running_service() {
    let a = run(false);
    let b = run(true);
    let op = |r: &Run, k: &str| r.summary["operator"][k].as_u64().unwrap();
    let p99 = |r: &Run| r.summary["jitter_p99_us"].as_f64().unwrap();
    let hold = |r: &Run| r.summary["cycles_per_state"][2].as_u64().unwrap();
    eprintln!(
        "no flood: alice sent {}, accepted {}, jitter p99 {:.1} us, compute p99 {:.1} us, hold cycles {}",
        a.sent,
        op(&a, "accepted"),
        p99(&a),
        a.summary["compute_p99_us"],
        hold(&a)
    );
    eprintln!(
        "flood: alice sent {}, accepted {}, jitter p99 {:.1} us, compute p99 {:.1} us, hold cycles {}, \
         refused {} flood {} connections refused {} timed out {}; page {} times, slowest {:.1} ms",
        b.sent,
        op(&b, "accepted"),
        p99(&b),
        b.summary["compute_p99_us"],
        hold(&b),
        op(&b, "refused_operator"),
        op(&b, "flood"),
        op(&b, "connections_refused"),
        op(&b, "connections_timed_out"),
        b.pages,
        b.page_worst_ms
    );
    // Every message of the operator's is accepted, with and without the flood.
    assert_eq!(op(&a, "accepted"), a.sent, "{}", a.summary);
    assert_eq!(op(&b, "accepted"), b.sent, "{}", b.summary);
    assert_eq!((op(&b, "jump"), op(&b, "control_granted")), (0, 1), "{}", b.summary);
    // The flood ran and was refused.
    assert!(op(&b, "refused_operator") + op(&b, "flood") > 20_000, "{}", b.summary);
    assert!(op(&b, "connections_refused") + op(&b, "connections_timed_out") > 100, "{}", b.summary);
    // No Hold the flood caused: the hold cycles stay those of the start and
    // end (measured 698 without, 697 with; 100 cycles = 100 ms of slack).
    assert!(hold(&b) <= hold(&a) + 100, "hold cycles {} vs {}", hold(&b), hold(&a));
    assert!(b.pages >= 20 && b.page_worst_ms < 100.0, "page {} times, slowest {} ms", b.pages, b.page_worst_ms);
    // The loop's p99 within noise: CI shares 2 cores between the loop, the
    // link's threads and the flooders (this test's own process); measured
    // here on 2 shared cores: 38 us without, 72 us with the flood (the
    // flooders' own CPU), so 2x + 100 us.
    assert!(p99(&b) <= p99(&a) * 2.0 + 100.0, "jitter p99 {} us vs {} us", p99(&b), p99(&a));
    assert_eq!(b.summary["cycles_per_state"][4], 0, "{}", b.summary);
    // The operator drove the arm in both runs.
    for r in [&a, &b] {
        assert!(r.summary["cycles_per_state"][1].as_u64().unwrap() > 1000, "{}", r.summary);
    }
}
