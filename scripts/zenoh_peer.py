#!/usr/bin/env python3
"""An independent Zenoh peer (eclipse-zenoh, the Python API) of the
controller's Zenoh link, written from docs/message-formats.md ("Zenoh")
alone: it subscribes to teleop/<id>/state (JSON) and teleop/<id>/scene
(binary, decoded with struct), checks every documented field, and publishes obstacles on teleop/<id>/obstacles: honest
ones (stamped now) and ones from a clock that runs 2 s ahead, which the
controller must refuse. Prints one JSON summary.

usage: zenoh_peer.py ENDPOINT ROBOT_ID SECONDS
"""
import json
import struct
import sys
import threading
import time

import zenoh

endpoint, robot_id, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("listen/endpoints", "[]")
conf.insert_json5("scouting/multicast/enabled", "false")

lock = threading.Lock()
summary = {"states": 0, "scenes": 0, "errors": [], "supervisor": {}, "t_s_decreased": 0,
           "published_ok": 0, "published_ahead": 0, "max_scene_obstacles": 0}
last_t = [-1.0]
SUPERVISOR = {"Idle", "Tracking", "Hold", "SafePosture", "Fault"}


def err(msg):
    with lock:
        if len(summary["errors"]) < 20:
            summary["errors"].append(msg)


def finite(x):
    return isinstance(x, (int, float)) and x == x and abs(x) != float("inf")


def on_state(sample):
    try:
        m = json.loads(bytes(sample.payload.to_bytes()).decode("utf-8"))
    except Exception as e:  # noqa: BLE001 - any decode failure is a finding
        return err(f"state: not JSON: {e}")
    if m.get("schema") != "teleop.state" or m.get("version") != 1:
        return err(f"state: schema {m.get('schema')} version {m.get('version')}")
    if m.get("robot_id") != robot_id:
        return err(f"state: robot_id {m.get('robot_id')}")
    for k in ("cycle", "stamp_unix_ns", "obstacles_seq"):
        if not isinstance(m.get(k), int) or m[k] < 0:
            return err(f"state: {k} = {m.get(k)!r}")
    if abs(m["stamp_unix_ns"] / 1e9 - time.time()) > 5.0:
        err(f"state: stamp_unix_ns {m['stamp_unix_ns']} is not the wall clock")
    for k in ("q_cmd_rad",) + (("q_rad", "qd_rad_s") if m.get("q_rad") is not None else ()):
        v = m.get(k)
        if not (isinstance(v, list) and len(v) == 7 and all(finite(x) for x in v)):
            return err(f"state: {k} = {v!r}")
    t = m.get("target", {})
    q = t.get("quaternion_xyzw")
    if not (len(t.get("position_m", [])) == 3 and q and len(q) == 4 and abs(sum(x * x for x in q) - 1) < 1e-6):
        return err(f"state: target = {t!r}")
    if m.get("supervisor") not in SUPERVISOR:
        return err(f"state: supervisor = {m.get('supervisor')!r}")
    if not finite(m.get("speed_scale")) or not (0 <= m["speed_scale"] <= 1):
        return err(f"state: speed_scale = {m.get('speed_scale')!r}")
    if m.get("min_clearance_m") is not None and not finite(m["min_clearance_m"]):
        return err("state: min_clearance_m not finite")
    for k in ("deadman", "gripper_closed"):
        if not isinstance(m.get(k), bool):
            return err(f"state: {k} = {m.get(k)!r}")
    with lock:
        summary["states"] += 1
        summary["supervisor"][m["supervisor"]] = summary["supervisor"].get(m["supervisor"], 0) + 1
        if m["t_s"] < last_t[0]:
            summary["t_s_decreased"] += 1
        last_t[0] = m["t_s"]


KINDS = {0: "sphere", 1: "capsule", 2: "box", 3: "halfspace"}
HEADER = struct.Struct("<4sHBBQQQB")  # magic, version, frame, count, publisher, seq, stamp_unix_ns, id length
RECORD = struct.Struct("<II18d")  # id, kind, 15 parameters, velocity[3]


def decode_obstacles(b):
    magic, version, frame, n, publisher, seq, stamp, id_len = HEADER.unpack_from(b, 0)
    if magic != b"TOBS" or version != 1 or frame != 0:
        raise ValueError(f"header {magic} {version} {frame}")
    if len(b) != HEADER.size + id_len + n * RECORD.size:
        raise ValueError(f"length {len(b)} for {n} obstacles")
    robot = b[HEADER.size:HEADER.size + id_len].decode("ascii")
    out = []
    for i in range(n):
        rec = RECORD.unpack_from(b, HEADER.size + id_len + i * RECORD.size)
        out.append({"id": rec[0], "kind": KINDS[rec[1]], "params": rec[2:17], "velocity": rec[17:20]})
    return robot, seq, stamp, out


def encode_obstacles(seq, stamp_unix_ns, obstacles):
    rid = robot_id.encode("ascii")
    b = HEADER.pack(b"TOBS", 1, 0, len(obstacles), 4242, seq, stamp_unix_ns, len(rid)) + rid
    for oid, kind, params in obstacles:
        p = list(params) + [0.0] * (15 - len(params))
        b += RECORD.pack(oid, kind, *p, 0.0, 0.0, 0.0)
    return b


def on_scene(sample):
    try:
        robot, seq, stamp, obstacles = decode_obstacles(bytes(sample.payload.to_bytes()))
    except Exception as e:  # noqa: BLE001 - any decode failure is a finding
        return err(f"scene: {e}")
    if robot != robot_id:
        return err(f"scene: robot {robot}")
    for o in obstacles:
        if not all(finite(x) for x in o["params"] + o["velocity"]):
            return err(f"scene: obstacle {o!r}")
    with lock:
        summary["scenes"] += 1
        summary["max_scene_obstacles"] = max(summary["max_scene_obstacles"], len(obstacles))


def obstacles(seq, stamp_unix_ns):
    # The table (a half-space) and a sphere away from the arm.
    return encode_obstacles(seq, stamp_unix_ns, [(0, 3, (0.0, 0.0, 1.0, 0.0)), (7, 0, (0.3, -0.5, 0.6, 0.05))])


with zenoh.open(conf) as session:
    s1 = session.declare_subscriber(f"teleop/{robot_id}/state", on_state)
    s2 = session.declare_subscriber(f"teleop/{robot_id}/scene", on_scene)
    pub = session.declare_publisher(f"teleop/{robot_id}/obstacles")
    end = time.time() + seconds
    seq = 0
    while time.time() < end:
        seq += 1
        if seq % 10 == 5:
            # A clock 2 s ahead: the controller must refuse it.
            pub.put(obstacles(seq, time.time_ns() + 2_000_000_000))
            summary["published_ahead"] += 1
        else:
            pub.put(obstacles(seq, time.time_ns()))
            summary["published_ok"] += 1
        time.sleep(1 / 30)
    s1.undeclare()
    s2.undeclare()
with lock:
    print(json.dumps(summary))
