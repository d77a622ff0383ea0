#!/usr/bin/env python3
"""Independent reader of a teleop-rt recording (the `mcap` package from PyPI).

Prints one JSON object: {"channels": {topic: {"schema": name, "encoding": enc,
"messages": n}}, "messages": total, "sequence_gaps": k, "json_errors": k}.
Each message is also decoded as JSON to prove the payloads are readable.
"""
import json
import sys

from mcap.reader import make_reader


def main(path):
    channels = {}
    gaps = 0
    errors = 0
    last_seq = {}
    total = 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            entry = channels.setdefault(
                channel.topic,
                {"schema": schema.name if schema else None, "encoding": channel.message_encoding, "messages": 0},
            )
            entry["messages"] += 1
            total += 1
            want = last_seq.get(channel.topic, -1) + 1
            if message.sequence != want:
                gaps += 1
            last_seq[channel.topic] = message.sequence
            try:
                json.loads(message.data)
            except ValueError:
                errors += 1
    print(json.dumps({"channels": channels, "messages": total, "sequence_gaps": gaps, "json_errors": errors}))


if __name__ == "__main__":
    main(sys.argv[1])
