#!/usr/bin/env python3
"""A Zenoh router that the project did not write (eclipse-zenoh, the Python
API, in router mode), for the router-restart test of the Zenoh link
(io-adapters/teleop/tests/zenoh_perception.rs). Listens on ENDPOINT with
multicast scouting off, prints "ready" once it listens, and routes until it
is killed.

usage: zenoh_router.py ENDPOINT
"""
import json
import sys
import time

import zenoh

conf = zenoh.Config()
conf.insert_json5("mode", '"router"')
conf.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)
print("ready", flush=True)
while True:
    time.sleep(3600)
