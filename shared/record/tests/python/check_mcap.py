#!/usr/bin/env python3
"""Decode an ldvnav recording with the PyPI readers (mcap + mcap-ros2-support), independently
of the Rust code, and print what it holds. Not wired into CI.

    pip install mcap mcap-ros2-support
    python3 check_mcap.py FILE.mcap

Uses NonSeekingReader with log_time_order=False: PLATFORM.md found it is the only Python path
that reads an unfinished (crashed) file. Exits 1 if nothing was read; a decoding failure raises.
"""
import collections
import json
import sys

from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader
from mcap_ros2.decoder import DecoderFactory


def read_one(item, ros2, decoders, counts, first):
    schema, channel, message = item
    if channel.message_encoding == "json":
        decoded = json.loads(message.data)
    else:
        # Decoders are built once per channel from its ros2msg schema text.
        if channel.id not in decoders:
            decoders[channel.id] = ros2.decoder_for(channel.message_encoding, schema)
        decoded = decoders[channel.id](message.data)
    counts[channel.topic] += 1
    if channel.topic not in first:
        first[channel.topic] = (schema.name if schema else None, message.log_time, decoded)


def main(path: str) -> int:
    counts = collections.Counter()
    first = {}
    ros2 = DecoderFactory()
    decoders = {}
    unfinished = False
    with open(path, "rb") as f:
        reader = NonSeekingReader(f)
        try:
            for item in reader.iter_messages(log_time_order=False):
                read_one(item, ros2, decoders, counts, first)
        except EndOfFile:
            # A killed writer leaves no footer: everything up to the last flush was read.
            unfinished = True

    for topic in sorted(counts):
        name, log_time, msg = first[topic]
        print(f"{topic}: {counts[topic]} messages, schema {name}, first log_time {log_time}")
        print(f"    {msg}")
    if unfinished:
        print("UNFINISHED: no footer (writer killed?); messages above are up to the last flush")
    return 0 if counts else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
