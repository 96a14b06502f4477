#!/usr/bin/env python3
"""Summarise a flowloop Rerun recording as JSON (used by tests/viz.rs).

    python3 viz/rrd_summary.py RUN.rrd [ENTITY ...]

Prints one JSON object:

- "recordings": application ids of the recording stores, "blueprints": number of blueprint stores;
- "entities": {entity path: [component, ...]} over the first recording, "static": static paths;
- "rows": for each ENTITY asked for, its rows on the `frame` timeline in order, each
  {"frame": int, "<Archetype:component>": value, ...} (the `time` timeline in seconds as
  "time_s"). Binary blobs (images) are replaced by their length in bytes;
- "views": the views of the (first) blueprint store, each {"name", "class", "origin",
  "queries": [contents query expressions], "entities": [recording entity paths the queries
  select]}, in blueprint order.

Needs the Python SDK of the crate's rerun version: pip install "rerun-sdk[datafusion]==0.36.3".
Rerun 0.36.3 has no rerun.dataframe.load_recording; the reader is rerun.experimental.RrdReader.
"""

import json
import sys

import rerun as rr
import rerun.experimental as rrx


def plain(v):
    """Arrow/pandas scalars to JSON-able values."""
    if isinstance(v, (bytes, bytearray, memoryview)):
        return len(v)
    if isinstance(v, dict):
        return {k: plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if hasattr(v, "total_seconds"):
        return v.total_seconds()
    if hasattr(v, "tolist"):
        return v.tolist()
    return v


def matches(rule, entity):
    """Does a query path (`/a/b` or `/a/b/**`) select `entity`?"""
    if rule.endswith("/**"):
        base = rule[: -len("/**")].rstrip("/")
        return entity == base or entity.startswith(base + "/") or base == ""
    return entity == rule


def select(queries, origin, entities):
    """Entities selected by Rerun contents queries: the most specific matching rule wins
    (longer path; an exact path over a subtree; exclusion over inclusion on a tie)."""
    rules = []
    for q in queries:
        q = q.strip()
        include = not q.startswith("-")
        path = q.lstrip("+-").strip().replace("$origin", origin.rstrip("/"))
        if not path.startswith("/"):
            path = "/" + path
        rules.append((include, path))
    out = []
    for e in entities:
        best = None
        for include, path in rules:
            if not matches(path, "/" + e):
                continue
            key = (len(path.replace("/**", "")), not path.endswith("/**"), not include)
            if best is None or key > best[0]:
                best = (key, include)
        if best is not None and best[1]:
            out.append(e)
    return out


def blueprint_views(reader, entities):
    """The views of the first blueprint store, in container order."""
    if not reader.blueprints():
        return []
    store = reader.stream(store=reader.blueprints()[0]).collect()
    cols = {}
    for col in store.schema().component_columns():
        cols.setdefault(col.entity_path, []).append(col.component)
    latest = {}
    for path in cols:
        table = store.reader(index="blueprint", contents=path).to_arrow_table()
        rows = table.to_pylist()
        if rows:
            latest[path] = {k.split(":", 1)[1]: v for k, v in rows[-1].items() if k.startswith(path + ":")}
    def comp(path, name):
        v = latest.get(path, {}).get(name)
        return v[0] if isinstance(v, list) and len(v) == 1 else v
    order = []
    def walk(path):
        if path.startswith("/view/") or path.startswith("view/"):
            order.append("/" + path.lstrip("/"))
            return
        for child in latest.get("/" + path.lstrip("/"), {}).get("ContainerBlueprint:contents") or []:
            walk(child)
    root = latest.get("/viewport", {}).get("ViewportBlueprint:root_container")
    if root:
        raw = root[0] if isinstance(root[0], (list, bytes, bytearray)) else root
        h = bytes(raw).hex()
        walk(f"container/{h[0:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:32]}")
    views = []
    for path in order:
        origin = comp(path, "ViewBlueprint:space_origin") or "/"
        queries = latest.get(path + "/ViewContents", {}).get("ViewContents:query") or []
        views.append(
            {
                "name": comp(path, "ViewBlueprint:display_name"),
                "class": comp(path, "ViewBlueprint:class_identifier"),
                "origin": origin,
                "queries": list(queries),
                "entities": select(queries, "/" + origin.lstrip("/"), entities),
            }
        )
    return views


def main(argv):
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    path, wanted = argv[1], argv[2:]
    reader = rrx.RrdReader(path)
    recordings = reader.recordings()
    out = {
        "sdk_version": rr.__version__,
        "recordings": [r.application_id for r in recordings],
        "blueprints": len(reader.blueprints()),
        "entities": {},
        "static": [],
        "rows": {},
    }
    store = reader.stream().collect()
    for col in store.schema().component_columns():
        path_ = col.entity_path.lstrip("/")
        out["entities"].setdefault(path_, []).append(col.component)
        if col.is_static and path_ not in out["static"]:
            out["static"].append(path_)
    out["views"] = blueprint_views(reader, sorted(out["entities"]))
    for entity in wanted:
        e = "/" + entity.lstrip("/")
        table = store.reader(index="frame", contents=e).to_arrow_table()
        rows = []
        for row in table.to_pylist():
            r = {}
            for k, v in row.items():
                if k == "log_time":
                    continue
                if k == "time":
                    r["time_s"] = plain(v)
                elif k == "frame":
                    r["frame"] = v
                else:
                    r[k.split(":", 1)[1] if k.startswith(e + ":") else k] = plain(v)
            rows.append(r)
        out["rows"][entity] = rows
    json.dump(out, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
