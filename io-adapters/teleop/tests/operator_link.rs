//! The operator link end to end over real sockets on loopback: ZMQ
//! publishers (this test and a pyzmq script) and WebSocket clients drive the
//! core's operator slot; every kind of bad message is rejected and counted;
//! one operator holds control at a time; off loopback a token is required.

use rt_core::control_core::OperatorSample;
use rt_core::math::{rot_from_axis_angle, Transform, Vec3};
use rt_core::slot::{Slot, SlotReader};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::{Duration, Instant};
use teleop_operator::link::{LinkConfig, LinkCounters, OperatorLink, SourceId};
use teleop_operator::live::LiveView;
use teleop_operator::mapping::{MappingConfig, MappingMode};
use teleop_operator::message::{to_json, Buttons};
use teleop_operator::web::{WebConfig, WebServer};
use teleop_operator::zmq_input::ZmqInput;
use teleop_runtime::timing::monotonic_ns;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

const HELD: Buttons = Buttons { deadman: true, clutch: false, gripper: false };

fn robot_t_vr() -> Transform {
    Transform::new(rot_from_axis_angle(&Vec3::z(), 0.7), Vec3::new(0.4, -0.2, 0.1))
}

fn absolute() -> LinkConfig {
    LinkConfig {
        mapping: MappingConfig { mode: MappingMode::Absolute, robot_t_vr: robot_t_vr(), ..Default::default() },
        ..Default::default()
    }
}

fn slot_reader() -> (&'static Slot<OperatorSample>, SlotReader<'static, OperatorSample>) {
    let slot: &'static Slot<OperatorSample> = Box::leak(Box::new(Slot::new(OperatorSample::EMPTY)));
    let r = slot.reader().unwrap();
    (slot, r)
}

fn link(cfg: LinkConfig) -> (Arc<OperatorLink>, SlotReader<'static, OperatorSample>) {
    let (slot, r) = slot_reader();
    let l = Arc::new(OperatorLink::new(cfg, None));
    l.attach(slot.writer().unwrap());
    (l, r)
}

fn wait_for(what: &str, secs: f64, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed().as_secs_f64() < secs, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// A PUB socket connected to `endpoint`, past ZMQ's slow-joiner window:
/// probes (malformed on purpose) until the link has counted one.
fn publisher(endpoint: &str, l: &OperatorLink) -> (zmq::Context, zmq::Socket) {
    let ctx = zmq::Context::new();
    let s = ctx.socket(zmq::PUB).unwrap();
    s.connect(endpoint).unwrap();
    let before = l.counters().malformed;
    wait_for("the ZMQ subscription", 10.0, || {
        s.send("probe", 0).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        l.counters().malformed > before
    });
    // Let in-flight probes land.
    std::thread::sleep(Duration::from_millis(50));
    (ctx, s)
}

fn msg(seq: u64, p: [f64; 3]) -> String {
    to_json(seq, seq * 10_000_000, p, [0.0, 0.0, 0.0, 1.0], HELD)
}

fn zmq_link(
    cfg: LinkConfig,
    token_required: bool,
) -> (Arc<OperatorLink>, SlotReader<'static, OperatorSample>, ZmqInput) {
    let (l, r) = link(cfg);
    let z = ZmqInput::spawn("tcp://127.0.0.1:*", l.clone(), token_required).unwrap();
    (l, r, z)
}

#[test]
fn a_zmq_publisher_drives_the_target_slot() {
    let (l, mut r, z) = zmq_link(absolute(), false);
    let (_ctx, s) = publisher(&z.endpoint, &l);
    for i in 1..=50u64 {
        s.send(msg(i, [0.1 + 0.001 * i as f64, 0.2, 0.3]).as_str(), 0).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
    wait_for("50 accepted", 5.0, || l.counters().accepted == 50);
    let (v, _) = r.latest();
    let expect = robot_t_vr().transform_point(&Vec3::new(0.15, 0.2, 0.3));
    let got = Vec3::new(v.value.position[0], v.value.position[1], v.value.position[2]);
    assert!((got - expect).norm() < 1e-9, "{got:?} vs {expect:?}");
    let q = robot_t_vr().quaternion_xyzw();
    assert!(v.value.quaternion_xyzw.iter().zip(q).all(|(a, b)| (a - b).abs() < 1e-9));
    assert!(v.value.deadman && !v.value.clutch);
    assert_eq!(v.value.seq, 50, "one slot value per accepted message");
    z.stop();
}

#[test]
fn every_kind_of_bad_message_is_rejected_counted_and_kept_from_the_core() {
    let mut cfg = absolute();
    // A workspace that ends 5 mm beyond the first target in +x.
    let first = robot_t_vr().transform_point(&Vec3::new(0.1, 0.2, 0.3));
    cfg.workspace_min_m = [first.x - 0.5, first.y - 0.5, first.z - 0.5];
    cfg.workspace_max_m = [first.x + 0.5, first.y + 0.5, first.z + 0.5];
    let (l, mut r, z) = zmq_link(cfg, false);
    let (_ctx, s) = publisher(&z.endpoint, &l);
    let base = l.counters();
    s.send(msg(10, [0.1, 0.2, 0.3]).as_str(), 0).unwrap();
    wait_for("the valid message", 5.0, || l.counters().accepted == 1);
    let good = r.latest().0.value;
    let good_json = msg(11, [0.1, 0.2, 0.3]);
    let bad: Vec<(&str, Vec<Vec<u8>>)> = vec![
        ("oversized", vec![vec![b'{'; 3000]]),
        ("malformed", vec![b"not json".to_vec()]),
        ("malformed", vec![good_json.replace("\"seq\":11", "\"seq\":\"eleven\"").into_bytes()]),
        ("malformed", vec![b"a".to_vec(), b"b".to_vec(), b"c".to_vec()]),
        ("non_finite", vec![good_json.replace("0.2", "NaN").into_bytes()]),
        ("non_unit_quaternion", vec![good_json.replace("[0.0,0.0,0.0,1.0]", "[0.0,0.0,0.5,1.0]").into_bytes()]),
        ("wrong_controller", vec![good_json.replace("right", "left").into_bytes()]),
        ("out_of_order", vec![msg(10, [0.1, 0.2, 0.3]).into_bytes()]),
        ("out_of_order", vec![msg(3, [0.1, 0.2, 0.3]).into_bytes()]),
    ];
    for (_, frames) in &bad {
        s.send_multipart(frames.iter(), 0).unwrap();
    }
    let n_bad = bad.len() as u64;
    let total = |c: &LinkCounters| {
        c.oversized
            + c.malformed
            + c.non_finite
            + c.non_unit_quaternion
            + c.wrong_controller
            + c.out_of_order
            + c.jump
            + c.outside_workspace
    };
    wait_for("every bad message counted", 5.0, || total(&l.counters()) == total(&base) + n_bad);
    let c = l.counters();
    let get = |c: &LinkCounters, k: &str| serde_json::to_value(c).unwrap()[k].as_u64().unwrap();
    for k in ["oversized", "non_finite", "non_unit_quaternion", "wrong_controller"] {
        assert_eq!(get(&c, k) - get(&base, k), 1, "{k}: {c:?}");
    }
    assert_eq!(c.malformed - base.malformed, 3);
    assert_eq!(c.out_of_order, 2);
    // Nothing invalid reached the slot.
    let (now, fresh) = r.latest();
    assert!(!fresh, "the slot was not written");
    assert_eq!(now.value, good);
    // Far outside the workspace: 0.6 m is beyond any single step's jump
    // budget, so the link must first lose track of this sender (silent past
    // the 500 ms control timeout; stamps 100 s later are refused now, they
    // no longer walk the speed check).
    let vr = |p: Vec3| {
        let v = robot_t_vr().inverse().transform_point(&p);
        [v.x, v.y, v.z]
    };
    let q1 = [0.0, 0.0, 0.0, 1.0];
    std::thread::sleep(Duration::from_millis(600));
    let s_ns = 700_000_000u64;
    s.send(to_json(12, s_ns, vr(first + Vec3::new(0.0, 0.0, 0.6)), q1, HELD).as_str(), 0).unwrap();
    wait_for("outside", 5.0, || l.counters().outside_workspace == 1);
    assert!(!r.latest().1, "nothing reached the slot");
    // A jump (0.67 m in 10 ms): rejected, and the arm is held (deadman withdrawn) at the last good target.
    let inside = vr(first + Vec3::new(0.3, 0.0, 0.0));
    s.send(to_json(13, s_ns + 10_000_000, inside, q1, HELD).as_str(), 0).unwrap();
    wait_for("the jump", 5.0, || l.counters().jump == 1);
    let held = r.latest().0.value;
    assert!(!held.deadman);
    assert_eq!(held.position, good.position);
    // Still held while the deadman stays down...
    s.send(to_json(14, s_ns + 20_000_000, inside, q1, HELD).as_str(), 0).unwrap();
    wait_for("accepted", 5.0, || l.counters().accepted == 2);
    let v = r.latest().0.value;
    assert!(!v.deadman, "after a jump the deadman must be released first");
    assert!((Vec3::from(v.position) - (first + Vec3::new(0.3, 0.0, 0.0))).norm() < 1e-9);
    // ...released, then held again: the arm follows.
    let released = Buttons { deadman: false, ..HELD };
    s.send(to_json(15, s_ns + 30_000_000, inside, q1, released).as_str(), 0).unwrap();
    s.send(to_json(16, s_ns + 40_000_000, inside, q1, HELD).as_str(), 0).unwrap();
    wait_for("re-engaged", 5.0, || r.latest().0.value.deadman);
    assert_eq!(l.counters().jump, 1);
    z.stop();
}

#[test]
fn flooding_is_dropped_and_counted() {
    let mut cfg = absolute();
    cfg.max_rate_hz = 50.0;
    cfg.burst = 5.0;
    let (l, _r, z) = zmq_link(cfg, false);
    let (_ctx, s) = publisher(&z.endpoint, &l);
    let base = l.counters();
    for i in 1..=300u64 {
        s.send(msg(i, [0.1, 0.2, 0.3]).as_str(), 0).unwrap();
    }
    wait_for("300 seen", 5.0, || {
        let c = l.counters();
        // Stamps run 10 ms per message, far faster than they arrive: the
        // late ones that pass the rate limit are stamp_out_of_range.
        c.accepted + c.flood + c.out_of_order + c.stamp_out_of_range + c.seq_out_of_range - base.flood >= 300
    });
    let c = l.counters();
    assert!(c.flood - base.flood >= 250, "{c:?}");
    assert!(c.accepted >= 1 && c.accepted <= 40, "{c:?}");
    z.stop();
}

#[test]
fn off_loopback_messages_need_the_pairing_token() {
    let mut cfg = absolute();
    cfg.token = Some("a-long-pairing-token-0123".into());
    let (l, _r, z) = zmq_link(cfg, true);
    let (_ctx, s) = publisher(&z.endpoint, &l);
    s.send(msg(1, [0.1, 0.2, 0.3]).as_str(), 0).unwrap();
    let wrong = msg(2, [0.1, 0.2, 0.3]).replace("\"seq\":2", "\"seq\":2,\"token\":\"a-long-pairing-token-0124\"");
    s.send(wrong.as_str(), 0).unwrap();
    wait_for("2 unauthorized", 5.0, || l.counters().unauthorized == 2);
    assert_eq!(l.counters().accepted, 0);
    let right = msg(3, [0.1, 0.2, 0.3]).replace("\"seq\":3", "\"seq\":3,\"token\":\"a-long-pairing-token-0123\"");
    s.send(right.as_str(), 0).unwrap();
    wait_for("accepted", 5.0, || l.counters().accepted == 1);
    z.stop();
}

#[test]
fn two_zmq_operators_one_holds_control() {
    let mut cfg = absolute();
    cfg.control_timeout_ns = 300_000_000;
    let (l, _r, z) = zmq_link(cfg, false);
    let (_ctx, s) = publisher(&z.endpoint, &l);
    let named =
        |seq: u64, who: &str| msg(seq, [0.1, 0.2, 0.3]).replace("\"seq\"", &format!("\"operator\":\"{who}\",\"seq\""));
    s.send(named(1, "alice").as_str(), 0).unwrap();
    wait_for("alice holds", 5.0, || l.counters().accepted == 1);
    s.send(named(1, "bob").as_str(), 0).unwrap();
    wait_for("bob refused", 5.0, || l.counters().refused_operator == 1);
    assert_eq!(l.control(&SourceId::Zmq("alice".into()), monotonic_ns()).name(), "yours");
    // Alice goes silent past the timeout: Bob gets control.
    std::thread::sleep(Duration::from_millis(400));
    s.send(named(2, "bob").as_str(), 0).unwrap();
    wait_for("bob holds", 5.0, || l.counters().accepted == 2);
    assert_eq!(l.counters().control_timed_out, 1);
    assert_eq!(l.counters().control_granted, 2);
    z.stop();
}

type Ws = WebSocket<MaybeTlsStream<TcpStream>>;

fn ws_connect(url: &str) -> Ws {
    let (mut ws, _) = tungstenite::connect(url).unwrap();
    if let MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    }
    ws
}

/// Read messages until one of `kind` arrives (or the timeout).
fn ws_expect(ws: &mut Ws, kind: &str, secs: f64) -> serde_json::Value {
    let t0 = Instant::now();
    loop {
        assert!(t0.elapsed().as_secs_f64() < secs, "no '{kind}' message within {secs} s");
        match ws.read() {
            Ok(Message::Text(t)) => {
                let v: serde_json::Value = serde_json::from_str(&t).unwrap();
                if v["type"] == kind {
                    return v;
                }
            }
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(e) => panic!("websocket: {e}"),
        }
    }
}

fn web(cfg: LinkConfig, token_required: bool) -> (Arc<OperatorLink>, SlotReader<'static, OperatorSample>, WebServer) {
    let (l, r) = link(cfg);
    let w = WebServer::spawn(
        WebConfig {
            token_required,
            max_connections: 4,
            robot_name: "fr3".into(),
            ..WebConfig::new("127.0.0.1:0".parse().unwrap())
        },
        l.clone(),
        None,
    )
    .unwrap();
    (l, r, w)
}

#[test]
fn websocket_single_operator_rule_release_and_timeout() {
    let mut cfg = absolute();
    cfg.control_timeout_ns = 300_000_000;
    let (l, mut r, w) = web(cfg, false);
    let url = format!("ws://{}/ws", w.local_addr);
    let mut a = ws_connect(&url);
    let hello = ws_expect(&mut a, "hello", 5.0);
    assert_eq!(hello["mapping"], "absolute");
    a.send(Message::text(msg(1, [0.1, 0.2, 0.3]))).unwrap();
    wait_for("a holds", 5.0, || l.counters().accepted == 1);
    let mut b = ws_connect(&url);
    assert_eq!(ws_expect(&mut b, "hello", 5.0)["control"], "taken");
    b.send(Message::text(msg(1, [0.3, 0.2, 0.3]))).unwrap();
    let refused = ws_expect(&mut b, "refused", 5.0);
    assert!(refused["reason"].as_str().unwrap().contains("holds control"), "{refused}");
    assert_eq!(l.counters().refused_operator, 1);
    assert_eq!(r.latest().0.value.seq, 1, "the refused message did not reach the slot");
    // A releases: control passes to B.
    a.send(Message::text(r#"{"type": "release"}"#)).unwrap();
    wait_for("released", 5.0, || l.counters().control_released == 1);
    assert!(!r.latest().0.value.deadman, "a release holds the arm at once");
    b.send(Message::text(msg(2, [0.3, 0.2, 0.3]))).unwrap();
    wait_for("b holds", 5.0, || l.counters().accepted == 2);
    // B goes silent beyond the timeout: A may take over.
    a.send(Message::text(msg(5, [0.1, 0.2, 0.3]))).unwrap();
    ws_expect(&mut a, "refused", 5.0);
    std::thread::sleep(Duration::from_millis(400));
    a.send(Message::text(msg(6, [0.1, 0.2, 0.3]))).unwrap();
    wait_for("a holds again", 5.0, || l.counters().accepted == 3);
    // B disconnecting now changes nothing; A disconnecting releases.
    drop(b);
    a.close(None).unwrap();
    wait_for("a's disconnect releases", 5.0, || l.counters().control_released == 2);
    w.stop();
}

#[test]
fn websocket_drops_oversized_and_garbage_and_keeps_serving() {
    let (l, _r, w) = web(absolute(), false);
    let url = format!("ws://{}/ws", w.local_addr);
    let mut big = ws_connect(&url);
    ws_expect(&mut big, "hello", 5.0);
    let _ = big.send(Message::text("x".repeat(20_000)));
    wait_for("oversized counted", 5.0, || l.counters().oversized == 1);
    // Raw garbage on the port, and a request head that never ends.
    {
        use std::io::{Read, Write};
        let mut g = TcpStream::connect(w.local_addr).unwrap();
        g.write_all(b"\x00\x01garbage\r\n\r\n").unwrap();
        let mut resp = Vec::new();
        let _ = g.read_to_end(&mut resp);
        assert!(resp.starts_with(b"HTTP/1.1 405"), "{}", String::from_utf8_lossy(&resp));
        let mut g2 = TcpStream::connect(w.local_addr).unwrap();
        g2.write_all(&vec![b'A'; 9000]).unwrap();
        let mut resp = Vec::new();
        let _ = g2.read_to_end(&mut resp);
        assert!(resp.starts_with(b"HTTP/1.1 431"), "{}", String::from_utf8_lossy(&resp));
    }
    // Text frames that are not messages.
    let mut c = ws_connect(&url);
    ws_expect(&mut c, "hello", 5.0);
    c.send(Message::text("{\"seq\": 1}")).unwrap();
    let rej = ws_expect(&mut c, "rejected", 5.0);
    assert!(rej["reason"].as_str().unwrap().contains("stamp_ns"), "{rej}");
    // And the endpoint still works.
    c.send(Message::text(msg(1, [0.1, 0.2, 0.3]))).unwrap();
    wait_for("accepted", 5.0, || l.counters().accepted == 1);
    let status: serde_json::Value = {
        use std::io::{Read, Write};
        let mut h = TcpStream::connect(w.local_addr).unwrap();
        h.write_all(b"GET /status.json HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
        let mut resp = String::new();
        h.read_to_string(&mut resp).unwrap();
        serde_json::from_str(resp.split("\r\n\r\n").nth(1).unwrap()).unwrap()
    };
    assert_eq!(status["counters"]["accepted"], 1);
    assert_eq!(status["counters"]["oversized"], 1);
    w.stop();
}

#[test]
fn websocket_off_loopback_needs_the_token() {
    let mut cfg = absolute();
    cfg.token = Some("a-long-pairing-token-0123".into());
    let (l, _r, w) = web(cfg, true);
    let err = tungstenite::connect(format!("ws://{}/ws", w.local_addr)).unwrap_err();
    assert!(err.to_string().contains("401"), "{err}");
    assert!(tungstenite::connect(format!("ws://{}/ws?token=a-long-pairing-token-0124", w.local_addr)).is_err());
    assert_eq!(l.counters().unauthorized, 2);
    let mut ok = ws_connect(&format!("ws://{}/ws?token=a-long-pairing-token-0123", w.local_addr));
    ws_expect(&mut ok, "hello", 5.0);
    w.stop();
}

#[test]
fn websocket_streams_the_live_state() {
    let model = teleop::demo::demo_model().unwrap();
    let live = Arc::new(LiveView::new(model));
    let mut q = [0.0; rt_core::model::MAX_JOINTS];
    q[..7].copy_from_slice(&rt_core::model::READY_Q);
    live.update_measured(5, &q, 0.08);
    let (slot, _r) = slot_reader();
    let l = Arc::new(OperatorLink::new(LinkConfig::default(), Some(live.clone())));
    l.attach(slot.writer().unwrap());
    let w = WebServer::spawn(
        WebConfig { max_connections: 4, robot_name: "fr3".into(), ..WebConfig::new("127.0.0.1:0".parse().unwrap()) },
        l.clone(),
        Some(live),
    )
    .unwrap();
    let mut c = ws_connect(&format!("ws://{}/ws", w.local_addr));
    let s = ws_expect(&mut c, "state", 5.0);
    assert_eq!(s["q_rad"].as_array().unwrap().len(), 7);
    assert!(s["spheres"].as_array().unwrap().len() > 20, "{s}");
    let tip = &s["tip"]["position"];
    assert!((tip[0].as_f64().unwrap() - 0.3069).abs() < 1e-3, "the ready pose's tip: {tip}");
    // Clutch mode latches to the arm's pose: the first engaged message targets the tip.
    c.send(Message::text(msg(1, [5.0, 5.0, 5.0]))).unwrap();
    wait_for("accepted", 5.0, || l.counters().accepted == 1);
    w.stop();
}

/// The second, independent client: a pyzmq script (scripts/vr_publisher.py).
#[test]
fn a_pyzmq_publisher_drives_the_slot_and_its_bad_messages_are_counted() {
    let (l, mut r, z) = zmq_link(absolute(), false);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/vr_publisher.py");
    let out = std::process::Command::new("python3")
        .args([script, "--endpoint", &z.endpoint, "--messages", "200", "--rate-hz", "200", "--bad"])
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "vr_publisher.py failed (pip install pyzmq): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let valid = report["valid"].as_u64().unwrap();
    wait_for("the script's messages", 5.0, || l.counters().accepted >= valid);
    let c = l.counters();
    assert_eq!(c.accepted, valid, "{c:?} / {report}");
    assert_eq!(c.non_finite, 1, "{c:?}");
    assert_eq!(c.non_unit_quaternion, 1, "{c:?}");
    assert_eq!(c.out_of_order, 1, "{c:?}");
    let (v, _) = r.latest();
    let last = &report["last_position"];
    let expect = robot_t_vr().transform_point(&Vec3::new(
        last[0].as_f64().unwrap(),
        last[1].as_f64().unwrap(),
        last[2].as_f64().unwrap(),
    ));
    assert!((Vec3::from(v.value.position) - expect).norm() < 1e-9);
    z.stop();
}

/// `teleop bench operator-link` (the contract's fields) on a short run.
#[test]
fn the_operator_link_bench_reports_both_transports() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["bench", "operator-link", "--messages", "300", "--rate-hz", "2000", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let t = v["transports"].as_array().unwrap();
    assert_eq!(t.len(), 2);
    for (r, name) in t.iter().zip(["zmq", "websocket"]) {
        assert_eq!(r["transport"], name);
        assert_eq!(r["received"], 300, "{r}");
        let p = &r["arrival_to_slot_us"];
        let (p50, p99) = (p["p50"].as_f64().unwrap(), p["p99"].as_f64().unwrap());
        assert!(p50 > 0.0 && p50 <= p99 && p99 <= p["max"].as_f64().unwrap(), "{r}");
    }
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_teleop"))
        .args(["bench", "operator-link", "--messages", "0"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--messages"));
}

/// Publish `alice`'s messages at 200 Hz for `secs` while `flood` runs on
/// another socket; returns how many alice sent.
fn alice_under_flood(
    endpoint: &str,
    l: &OperatorLink,
    alice_token: Option<&str>,
    secs: f64,
    flood: impl FnOnce(zmq::Socket, Arc<std::sync::atomic::AtomicBool>) + Send + 'static,
) -> u64 {
    use std::sync::atomic::{AtomicBool, Ordering};
    let (_ctx_a, a) = publisher(endpoint, l);
    let (_ctx_m, m) = publisher(endpoint, l);
    let alice = |seq: u64| {
        let mut v: serde_json::Value =
            serde_json::from_str(&to_json(seq, monotonic_ns(), [0.1, 0.2, 0.3], [0.0, 0.0, 0.0, 1.0], HELD)).unwrap();
        v["operator"] = "alice".into();
        if let Some(t) = alice_token {
            v["token"] = t.into();
        }
        v.to_string()
    };
    // Alice takes control, then the flood starts and runs during her messages.
    let before = l.counters().accepted;
    a.send(alice(1).as_str(), 0).unwrap();
    wait_for("alice holds", 5.0, || l.counters().accepted == before + 1);
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let flooder = std::thread::spawn(move || flood(m, st));
    std::thread::sleep(Duration::from_millis(50));
    let t0 = Instant::now();
    let mut sent = 1u64;
    while t0.elapsed().as_secs_f64() < secs {
        sent += 1;
        a.send(alice(sent).as_str(), 0).unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(100));
    stop.store(true, Ordering::Relaxed);
    flooder.join().unwrap();
    sent
}

/// Item 11: a refused second publisher's flood (valid messages, another
/// name) does not take the operator's rate limit.
#[test]
fn a_refused_zmq_flood_does_not_starve_the_operator() {
    let (l, _r, z) = zmq_link(absolute(), false);
    let base = l.counters();
    let sent = alice_under_flood(&z.endpoint, &l, None, 1.0, |m, stop| {
        let mut seq = 0u64;
        // About 40 000 valid messages per second (the issue's flood): 400 every 10 ms.
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            for _ in 0..400 {
                seq += 1;
                let v = msg(seq, [0.3, 0.2, 0.3]).replace("\"seq\"", "\"operator\":\"mallory\",\"seq\"");
                let _ = m.send(v.as_str(), zmq::DONTWAIT);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    });
    wait_for("alice's messages", 5.0, || l.counters().accepted - base.accepted >= sent);
    let c = l.counters();
    eprintln!("alice sent {sent}; {c:?}");
    assert_eq!(c.accepted - base.accepted, sent, "{c:?}");
    assert!(c.refused_operator - base.refused_operator + c.flood - base.flood > 1000, "the flood ran: {c:?}");
    assert_eq!((c.jump, c.control_granted), (0, 1), "{c:?}");
    z.stop();
}

/// Item 11: off loopback, a flood without the token (even under the
/// operator's name) is refused before the rate limit and costs her nothing.
#[test]
fn an_unauthenticated_zmq_flood_costs_the_operator_nothing() {
    let mut cfg = absolute();
    cfg.token = Some("a-long-pairing-token-0123".into());
    let (l, _r, z) = zmq_link(cfg, true);
    let base = l.counters();
    let sent = alice_under_flood(&z.endpoint, &l, Some("a-long-pairing-token-0123"), 1.0, |m, stop| {
        let mut seq = 0u64;
        // About 40 000 valid messages per second (the issue's flood): 400 every 10 ms.
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            for _ in 0..400 {
                seq += 1;
                let v = msg(seq, [0.3, 0.2, 0.3]).replace("\"seq\"", "\"operator\":\"alice\",\"seq\"");
                let _ = m.send(v.as_str(), zmq::DONTWAIT);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    });
    wait_for("alice's messages", 5.0, || l.counters().accepted - base.accepted >= sent);
    let c = l.counters();
    eprintln!("alice sent {sent}; {c:?}");
    assert_eq!(c.accepted - base.accepted, sent, "{c:?}");
    assert!(c.unauthorized > 1000, "the flood ran: {c:?}");
    assert_eq!((c.flood, c.jump), (0, 0), "{c:?}");
    z.stop();
}

fn page_server(token: Option<&str>) -> (Arc<OperatorLink>, WebServer, std::path::PathBuf) {
    let mut cfg = absolute();
    cfg.token = token.map(String::from);
    let (l, _r) = link(cfg);
    let dir = std::env::temp_dir().join(format!("teleop-page-{}-{}", std::process::id(), monotonic_ns()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("index.html"), "<html>operator</html>").unwrap();
    let w = WebServer::spawn(
        WebConfig {
            web_root: Some(dir.clone()),
            token_required: token.is_some(),
            max_connections: 4,
            robot_name: "fr3".into(),
            head_timeout_ns: 300_000_000,
            ws_idle_timeout_ns: 400_000_000,
            max_pending: 32,
            ..WebConfig::new("127.0.0.1:0".parse().unwrap())
        },
        l.clone(),
        None,
    )
    .unwrap();
    (l, w, dir)
}

/// GET `path`: the status line and the time to the whole answer.
fn get(addr: std::net::SocketAddr, path: &str) -> (String, Duration) {
    use std::io::{Read, Write};
    let t0 = Instant::now();
    let mut h = TcpStream::connect(addr).unwrap();
    h.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    h.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes()).unwrap();
    let mut resp = Vec::new();
    let _ = h.read_to_end(&mut resp);
    let line = String::from_utf8_lossy(&resp).lines().next().unwrap_or("").to_string();
    (line, t0.elapsed())
}

/// Item 12: 200 silent (half-open) connections and 4 idle WebSockets do not
/// keep the page or a real WebSocket out; the silent ones are dropped.
#[test]
fn silent_connections_cannot_lock_the_page_out() {
    let (l, w, dir) = page_server(None);
    let url = format!("ws://{}/ws", w.local_addr);
    // Four idle WebSockets take every slot.
    let idle: Vec<Ws> = (0..4).map(|_| ws_connect(&url)).collect();
    let silent: Vec<TcpStream> = (0..200).map(|_| TcpStream::connect(w.local_addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(50));
    let (line, took) = get(w.local_addr, "/");
    eprintln!("page under 200 silent connections: {line} in {:.1} ms", took.as_secs_f64() * 1e3);
    assert!(line.contains("200"), "{line}");
    assert!(took < Duration::from_millis(100), "{took:?}");
    // The idle WebSockets are closed after 400 ms: a real one gets a slot.
    std::thread::sleep(Duration::from_millis(600));
    let mut real = ws_connect(&url);
    ws_expect(&mut real, "hello", 2.0);
    let c = l.counters();
    // 200 silent: the ones evicted (beyond 32 pending) plus the ones timed out (300 ms).
    assert_eq!(c.connections_refused + c.connections_timed_out - 4, 200, "{c:?}");
    assert!(c.connections_timed_out > 4, "{c:?}");
    // A WebSocket that pings stays open past the idle timeout.
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(900) {
        real.send(Message::text(r#"{"type":"ping"}"#)).unwrap();
        let _ = real.read();
        std::thread::sleep(Duration::from_millis(100));
    }
    real.send(Message::text(msg(1, [0.1, 0.2, 0.3]))).unwrap();
    wait_for("the pinging socket is still served", 2.0, || l.counters().accepted == 1);
    drop((idle, silent));
    w.stop();
    let _ = std::fs::remove_dir_all(dir);
}

/// Item 12: 200 simultaneous WebSocket upgrades without the token are all
/// refused (401) at once, without taking a slot, and the page is served
/// meanwhile.
#[test]
fn unauthenticated_websockets_are_refused_fast_without_a_slot() {
    use std::io::{Read, Write};
    let token = "a-long-pairing-token-0123";
    let (l, w, dir) = page_server(Some(token));
    let addr = w.local_addr;
    let upgrade = "GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
                   Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n";
    let t0 = Instant::now();
    let mut socks: Vec<TcpStream> = (0..200)
        .map(|_| {
            let mut s = TcpStream::connect(addr).unwrap();
            // An evicted connection may be closed before this lands.
            let _ = s.write_all(upgrade.as_bytes());
            s
        })
        .collect();
    let (line, took) = get(addr, "/");
    let mut worst = Duration::ZERO;
    let mut answered = 0;
    for s in &mut socks {
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let mut resp = Vec::new();
        let _ = s.read_to_end(&mut resp);
        if resp.starts_with(b"HTTP/1.1 401") {
            answered += 1;
        }
        worst = worst.max(t0.elapsed());
    }
    eprintln!(
        "200 unauthenticated upgrades: {answered} answered 401, all within {:.1} ms; page {line} in {:.1} ms",
        worst.as_secs_f64() * 1e3,
        took.as_secs_f64() * 1e3
    );
    assert!(line.contains("200") && took < Duration::from_millis(100), "{line} {took:?}");
    // Up to 32 pending: a burst beyond that evicts the oldest (counted), the rest are refused with 401.
    let c = l.counters();
    assert_eq!(answered as u64, c.unauthorized, "{c:?}");
    assert_eq!(c.unauthorized + c.connections_refused, 200, "{c:?}");
    // 2 s: on 2 shared CPU cores the 200 threads' 50 ms drains overlap (measured 0.2-0.4 s here);
    // before, the accept thread served them one after another, 10.6 s for 200.
    assert!(worst < Duration::from_secs(2), "{worst:?}");
    // With the token, a WebSocket still gets a slot.
    let mut ok = ws_connect(&format!("ws://{addr}/ws?token={token}"));
    ws_expect(&mut ok, "hello", 2.0);
    w.stop();
    let _ = std::fs::remove_dir_all(dir);
}
