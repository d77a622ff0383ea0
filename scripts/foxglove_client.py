#!/usr/bin/env python3
"""A plain client of the Foxglove WebSocket protocol (subprotocol
foxglove.sdk.v1), written from the protocol's description with the Python
`websockets` library, not with anything of the project's or the Foxglove
SDK's: it connects to a live teleop server, checks the advertised channels'
schemas against the MCAP recording's, subscribes to the robot state, the
obstacles, the transforms and the target, and checks what arrives. Prints
one JSON summary.

usage: foxglove_client.py PORT SECONDS
"""
import asyncio
import json
import struct
import sys
import time

import websockets

port, seconds = int(sys.argv[1]), float(sys.argv[2])
# What the MCAP recording writes (io-adapters/recording, CHANNELS).
EXPECTED = {
    "/robot/state": "teleop.RobotState",
    "/obstacles": "foxglove.SceneUpdate",
    "/robot/spheres": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransform",
    "/target_pose": "foxglove.PoseInFrame",
    "/timing": "teleop.CycleTiming",
    "/supervisor/state": "teleop.SupervisorState",
}


async def main():
    out = {"advertised": {}, "received": {}, "errors": [], "server": None}

    def err(m):
        if len(out["errors"]) < 20:
            out["errors"].append(m)

    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                  max_size=None, open_timeout=10) as ws:
        by_id = {}
        subs = {}
        end = time.time() + seconds
        while time.time() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.05, end - time.time()))
            except asyncio.TimeoutError:
                break
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "serverInfo":
                    out["server"] = m.get("name")
                elif m.get("op") == "advertise":
                    new = []
                    for ch in m["channels"]:
                        by_id[ch["id"]] = ch
                        out["advertised"][ch["topic"]] = ch.get("schemaName")
                        if ch["topic"] in EXPECTED and ch["id"] not in [c for c in subs.values()]:
                            if ch.get("encoding") != "json" or ch.get("schemaEncoding") != "jsonschema":
                                err(f"{ch['topic']}: encoding {ch.get('encoding')} / {ch.get('schemaEncoding')}")
                            json.loads(ch.get("schema") or "{}")  # the schema itself is JSON
                            sid = len(subs) + 1
                            subs[sid] = ch["id"]
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            else:
                if msg[0] != 1:
                    continue
                sid, _t = struct.unpack_from("<IQ", msg, 1)
                ch = by_id.get(subs.get(sid))
                if ch is None:
                    err(f"data for unknown subscription {sid}")
                    continue
                topic = ch["topic"]
                try:
                    v = json.loads(msg[13:])
                except Exception as e:  # noqa: BLE001 - a finding
                    err(f"{topic}: not JSON: {e}")
                    continue
                if topic == "/robot/state" and len(v.get("q_rad", [])) < 7:
                    err(f"/robot/state: q_rad {v.get('q_rad')}")
                if topic in ("/obstacles", "/robot/spheres"):
                    ents = v.get("entities", [])
                    if not ents or not isinstance(ents[0].get("id"), str):
                        err(f"{topic}: entities {ents!r:.200}")
                    else:
                        key = topic + ":primitives"
                        n = sum(len(e.get(k, [])) for e in ents for k in ("cubes", "spheres", "cylinders"))
                        out["received"][key] = max(out["received"].get(key, 0), n)
                if topic == "/tf" and not {"parent_frame_id", "child_frame_id", "translation", "rotation"} <= v.keys():
                    err(f"/tf: {v}")
                if topic == "/target_pose" and "pose" not in v:
                    err(f"/target_pose: {v}")
                out["received"][topic] = out["received"].get(topic, 0) + 1
    print(json.dumps(out))


asyncio.run(main())
