#!/usr/bin/env python3
"""A VR controller publisher over ZMQ (pyzmq): an independent client of the
operator link (docs/message-formats.md).

It connects a PUB socket to the link's SUB endpoint and sends the right
controller moving on a small circle, the deadman released for the first
--release-s seconds, then held (SUP-07: a deadman held from the first
message never engages, as a person picks up the controller, then presses). With --bad it also
sends one message of each of three bad kinds (NaN position, non-unit
quaternion, a repeated sequence number). Prints a JSON report on stdout.

  python3 scripts/vr_publisher.py --endpoint tcp://127.0.0.1:5555 --messages 900
"""
import argparse
import json
import math
import sys
import time

import zmq


def message(seq, stamp_ns, position, quaternion, deadman=True, clutch=False, gripper=False):
    return {
        "seq": seq,
        "stamp_ns": stamp_ns,
        "controller": "right",
        "pose": {"position": position, "quaternion_xyzw": quaternion},
        "buttons": {"deadman": deadman, "clutch": clutch, "gripper": gripper},
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--endpoint", default="tcp://127.0.0.1:5555")
    ap.add_argument("--messages", type=int, default=900)
    ap.add_argument("--rate-hz", type=float, default=90.0)
    ap.add_argument("--center", type=float, nargs=3, default=[0.1, 0.2, 0.3])
    ap.add_argument("--radius-m", type=float, default=0.05)
    ap.add_argument("--period-s", type=float, default=4.0)
    ap.add_argument("--release-s", type=float, default=0.25, help="deadman released for this long first")
    ap.add_argument("--bad", action="store_true", help="also send three bad messages")
    a = ap.parse_args()

    ctx = zmq.Context()
    sock = ctx.socket(zmq.PUB)
    sock.connect(a.endpoint)
    time.sleep(0.5)  # ZMQ's slow joiner: let the subscription arrive.
    t0 = time.monotonic()
    valid = 0
    last = None
    seq = 0
    for i in range(a.messages):
        seq += 1
        t = time.monotonic() - t0
        w = 2 * math.pi * t / a.period_s
        p = [a.center[0] + a.radius_m * math.cos(w), a.center[1] + a.radius_m * math.sin(w), a.center[2]]
        held = t >= a.release_s
        sock.send_string(json.dumps(message(seq, time.monotonic_ns(), p, [0.0, 0.0, 0.0, 1.0], deadman=held)))
        valid += 1
        last = p
        if a.bad and i == a.messages // 2:
            # Python writes NaN as a bare NaN token: the link counts it as non-finite.
            sock.send_string(json.dumps(message(seq + 1, time.monotonic_ns(), [float("nan"), 0.0, 0.0], [0, 0, 0, 1])))
            sock.send_string(json.dumps(message(seq + 1, time.monotonic_ns(), p, [0.0, 0.0, 0.6, 1.0])))
            sock.send_string(json.dumps(message(seq, time.monotonic_ns(), p, [0.0, 0.0, 0.0, 1.0])))
        time.sleep(1.0 / a.rate_hz)
    time.sleep(0.1)
    sock.close(linger=1000)
    ctx.term()
    json.dump({"sent": seq, "valid": valid, "bad": 3 if a.bad else 0, "last_position": last}, sys.stdout)
    print()


if __name__ == "__main__":
    main()
