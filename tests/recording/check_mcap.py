"""Reads a fieldpilot recording with readers fieldpilot did not write, and prints what they found
as one JSON object (tests/recording.rs compares it with the daemon's own counters).

- foxglove's `mcap` (PyPI) reads every message with CRC validation (chunks and data section),
  and its summary's statistics;
- `jsonschema` validates each message of a Foxglove channel against the schema of that name
  from npm `@foxglove/schemas` (a directory of NAME.json files, argv[2]);
- pymavlink parses every raw MAVLink datagram of the recording with its own parser.

usage: check_mcap.py FILE.mcap SCHEMA_DIR
"""
import collections
import json
import os
import sys

import jsonschema
from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink2


def main():
    path, schema_dir = sys.argv[1], sys.argv[2]
    validators = {}
    counts = collections.Counter()
    invalid = []
    foxglove = collections.Counter()
    mavlink_types = collections.Counter()
    mavlink_bad = 0
    parsers = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        header = reader.get_header()
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] += 1
            name = schema.name if schema else ""
            if name.startswith("foxglove."):
                short = name.split(".", 1)[1]
                if short not in validators:
                    with open(os.path.join(schema_dir, short + ".json")) as s:
                        validators[short] = jsonschema.Draft7Validator(json.load(s))
                doc = json.loads(message.data)
                errors = list(validators[short].iter_errors(doc))
                if errors and len(invalid) < 5:
                    invalid.append({"topic": channel.topic, "error": errors[0].message})
                foxglove[name] += 1
            if channel.message_encoding == "mavlink":
                p = parsers.setdefault(channel.topic, mavlink2.MAVLink(None))
                p.robust_parsing = True
                for m in p.parse_buffer(bytes(message.data)) or []:
                    if m.get_type() == "BAD_DATA":
                        mavlink_bad += 1
                    else:
                        direction = channel.topic.rsplit("/", 1)[1]
                        mavlink_types[direction + ":" + m.get_type()] += 1
    meta = {}
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            meta[m.name] = dict(m.metadata)
    print(json.dumps({
        "profile": header.profile,
        "counts": counts,
        "statistics_messages": summary.statistics.message_count,
        "statistics_channels": {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()},
        "chunks": len(summary.chunk_indexes),
        "foxglove": foxglove,
        "invalid": invalid,
        "mavlink_types": mavlink_types,
        "mavlink_bad": mavlink_bad,
        "metadata_names": sorted(meta),
        "fieldpilot_version": meta.get("fieldpilot", {}).get("version"),
        "has_config": "config" in meta.get("fieldpilot", {}),
    }))


main()
