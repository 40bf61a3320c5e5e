#!/usr/bin/env python3
"""The real Python MCAP clients, driven by the Rust integration tests (tests/tests/clients.rs).

    mcap_clients.py decode FILE      every message of every channel as one JSON object on stdout
    mcap_clients.py pymcap ARGS...   runs pymcap-cli (doctor, recover, info, ...) in this venv

`decode` uses the PyPI readers only (mcap's NonSeekingReader, mcap-ros2-support for cdr), so
nothing of the Rust code is involved in decoding. It reads with log_time_order=False, the one
Python path that reads a file whose writer was killed (no footer); reaching the cut is reported
as "unfinished" with everything read before it. Output:

    {"unfinished": bool, "error": str|null,
     "channels": {topic: {"schema": name, "schema_encoding": e, "message_encoding": e,
                          "messages": [{"log_time": ns, "publish_time": ns, "sequence": n,
                                        "data": {field: value}}]}}}

Floats that JSON cannot hold (nan, inf) are written as the strings "nan", "inf", "-inf".
"""
import json
import math
import sys

from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader
from mcap_ros2.decoder import DecoderFactory


def plain(value):
    """A decoded ROS 2 message (a SimpleNamespace with __slots__) as plain JSON values."""
    if hasattr(value, "__slots__"):
        return {k: plain(getattr(value, k)) for k in value.__slots__}
    if isinstance(value, (bytes, bytearray)):
        return list(value)
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def decode(path: str) -> int:
    ros2 = DecoderFactory()
    decoders = {}
    channels = {}
    out = {"unfinished": False, "error": None, "channels": channels}
    with open(path, "rb") as f:
        try:
            for schema, channel, message in NonSeekingReader(f).iter_messages(
                log_time_order=False
            ):
                entry = channels.setdefault(
                    channel.topic,
                    {
                        "schema": schema.name if schema else None,
                        "schema_encoding": schema.encoding if schema else None,
                        "message_encoding": channel.message_encoding,
                        "messages": [],
                    },
                )
                if channel.message_encoding == "json":
                    data = json.loads(message.data)
                else:
                    # One decoder per channel, built from its ros2msg schema text.
                    if channel.id not in decoders:
                        decoders[channel.id] = ros2.decoder_for(channel.message_encoding, schema)
                    data = plain(decoders[channel.id](message.data))
                entry["messages"].append(
                    {
                        "log_time": message.log_time,
                        "publish_time": message.publish_time,
                        "sequence": message.sequence,
                        "data": data,
                    }
                )
        except EndOfFile:
            out["unfinished"] = True
        except McapError as e:
            out["error"] = f"{type(e).__name__}: {e}"
    json.dump(out, sys.stdout)
    return 0


def pymcap(args) -> int:
    from pymcap_cli.cli import main

    sys.argv = ["pymcap-cli", *args]
    return main() or 0


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "decode":
        sys.exit(decode(sys.argv[2]))
    if len(sys.argv) >= 2 and sys.argv[1] == "pymcap":
        sys.exit(pymcap(sys.argv[2:]))
    print(__doc__, file=sys.stderr)
    sys.exit(2)
