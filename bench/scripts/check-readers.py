#!/usr/bin/env python3
"""Reads recordings with the Python `mcap` package alone, as a lab user would.

Usage: python3 bench/scripts/check-readers.py FILE_OR_FOLDER...

Needs only `pip install mcap` (which brings its lz4 and zstd decoders). For each
recording: every message is read and its JSON payload parsed, the telemetry samples
are counted and checked against the experiment end record's `samples`, and the
chunk compressions found are listed. Exits non-zero if any file fails.
"""
import json
import pathlib
import sys

from mcap.reader import make_reader


def check(path):
    counts, compressions, ends = {}, set(), []
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is not None:
            compressions = {c.compression or "none" for c in summary.chunk_indexes}
        for _schema, channel, message in reader.iter_messages():
            payload = json.loads(message.data)
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/experiment" and payload.get("kind") == "end":
                ends.append(payload["samples"])
    telemetry = counts.get("/telemetry", 0)
    if ends and sum(ends) != telemetry:
        raise ValueError(f"{telemetry} telemetry messages, the end records say {sum(ends)}")
    return telemetry, counts, sorted(compressions)


def main(args):
    files = []
    for a in args:
        p = pathlib.Path(a)
        files.extend(sorted(p.rglob("*.mcap")) if p.is_dir() else [p])
    if not files:
        print("check-readers: no recordings given", file=sys.stderr)
        return 2
    bad, total = 0, 0
    for path in files:
        try:
            telemetry, counts, compressions = check(path)
            total += telemetry
        except Exception as e:  # any failure of the reader is the finding
            bad += 1
            print(f"{path}: FAILED: {e}")
            continue
        print(f"{path}: {telemetry} telemetry samples, chunks {','.join(compressions) or '-'}, "
              f"messages {counts}")
    print(f"{len(files) - bad} of {len(files)} recordings read, {total} telemetry samples")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
