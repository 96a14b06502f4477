#!/usr/bin/env python3
"""Bytes per entity of a Rerun recording (Arrow payload of its chunks), largest first.

    python3 viz/rrd_sizes.py RUN.rrd [FRAMES]

Prints JSON: the file size, the Arrow bytes and rows per entity path and, with FRAMES, the file
size per frame. Arrow sizes are uncompressed in-memory sizes; the .rrd stores chunks
LZ4-compressed, so they add up to more than the file (JPEG images do not compress further).
Needs pip install "rerun-sdk[datafusion]==0.36.3".
"""

import json
import os
import sys

import rerun.experimental as rrx


def main(argv):
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    path = argv[1]
    per = {}
    for chunk in rrx.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        e = per.setdefault(chunk.entity_path, {"arrow_bytes": 0, "rows": 0, "chunks": 0})
        e["arrow_bytes"] += batch.nbytes
        e["rows"] += chunk.num_rows
        e["chunks"] += 1
    size = os.path.getsize(path)
    out = {
        "file_bytes": size,
        "entities": dict(sorted(per.items(), key=lambda kv: -kv[1]["arrow_bytes"])),
    }
    if len(argv) > 2:
        out["file_bytes_per_frame"] = round(size / int(argv[2]))
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
