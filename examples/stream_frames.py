#!/usr/bin/env python3
"""Stream a recorded ultrasound run (tests/data/*.ultrasound.csv) to microswim over the
WebSocket and print the estimates.

    pip install websockets            # the only dependency (tested with websockets 17)
    microswim serve &                 # listens on 127.0.0.1:8080
    python3 examples/stream_frames.py tests/data/circle_default.ultrasound.csv
    python3 examples/stream_frames.py RUN.csv --estimator sdc --url http://127.0.0.1:8080

It creates a session with the file header's plant parameters and ultrasound sigma, sends every
frame as {"op": "frame", "seq": k, "t", "x"?, "y"?, "applied": {"force", "torque"}} (x / y only
when that transducer tracked the frame; `applied` is the previous row's F and tau, the
zero-order hold of the recording), reads the {"op": "estimate", "seq": k, ...} answer, prints
one line per simulated second and, when the file has ground truth, the position and heading
RMS. The session is deleted at the end (--keep keeps it).
"""

import argparse
import os
import asyncio
import json
import math
import sys
import urllib.request

from websockets.asyncio.client import connect


def read_run(path):
    with open(path) as f:
        header = json.loads(f.readline().lstrip("#").strip())
        columns = f.readline().strip().split(",")
        rows = []
        for line in f:
            if line.strip():
                rows.append(dict(zip(columns, map(float, line.strip().split(",")))))
    return header, rows


# An API key for a service that requires one (never printed).
KEY = os.environ.get("MICROSWIM_API_KEY")


def rest(base, method, path, body=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method)
    req.add_header("content-type", "application/json")
    if KEY:
        req.add_header("authorization", f"Bearer {KEY}")
    try:
        with urllib.request.urlopen(req, timeout=10) as res:
            text = res.read()
            return json.loads(text) if text else None
    except urllib.error.HTTPError as e:
        sys.exit(f"{method} {path}: {e.code} {e.read().decode()}")


async def stream(args):
    header, rows = read_run(args.csv)
    base = args.url.rstrip("/")
    sigma = header.get("noise", {}).get("sigma") or 5e-5
    first = rows[0]
    session = rest(base, "POST", "/v1/sessions", {
        "swimmer": {"mass": header["m"], "inertia": header["i0"], "xv1": header["xv1"],
                    "yv2": header["yv2"], "nv3": header["nv3"],
                    "friction": header.get("friction", [0, 0, 0]),
                    "friction_eps": header.get("friction_eps", [2e-5, 0.05])},
        "estimator": {"kind": args.estimator, "filter": {"noise": {"sigma_pos": sigma}}},
        "initial": {"x": first.get("true_x", first["x"]), "y": first.get("true_y", first["y"]),
                    "phi": first.get("true_phi", 0.0), "sigma_pos": sigma,
                    "sigma_phi": 0.1 if "true_phi" in first else math.pi},
    })
    sid = session["id"]
    print(f"session {sid} ({args.estimator}), {len(rows)} frames from {args.csv}")
    ws_url = base.replace("http://", "ws://", 1) + f"/v1/sessions/{sid}/stream"
    se_pos = se_phi = 0.0
    scored = 0
    try:
        headers = {"Authorization": f"Bearer {KEY}"} if KEY else None
        async with connect(ws_url, max_size=2**20, additional_headers=headers) as ws:
            prev = first
            next_print = rows[0]["t"]
            for k, row in enumerate(rows):
                msg = {"op": "frame", "seq": k, "t": row["t"],
                       "applied": {"force": prev["F"], "torque": prev["tau"]}}
                if row.get("x_valid", 1) != 0:
                    msg["x"] = row["x"]
                if row.get("y_valid", 1) != 0:
                    msg["y"] = row["y"]
                await ws.send(json.dumps(msg))
                reply = json.loads(await ws.recv())
                if reply["op"] != "estimate":
                    sys.exit(f"frame {k}: {json.dumps(reply)}")
                e = reply["estimate"]
                if "true_x" in row and row["t"] - rows[0]["t"] >= 1.0:
                    se_pos += (e["x"] - row["true_x"]) ** 2 + (e["y"] - row["true_y"]) ** 2
                    d = e["phi_unwrapped"] - row["true_phi"]
                    se_phi += math.atan2(math.sin(d), math.cos(d)) ** 2
                    scored += 1
                if row["t"] >= next_print:
                    d = reply["diagnostics"]
                    print(f"t={row['t']:6.2f} s  x={e['x']*1e3:7.4f} mm  y={e['y']*1e3:7.4f} mm  "
                          f"phi={math.degrees(e['phi']):7.2f} deg  "
                          f"sd(x)={e['std']['x']*1e6:5.1f} um  nis={d['nis']:5.2f}  {d['health']}")
                    next_print += 1.0
                prev = row
    finally:
        if not args.keep:
            rest(base, "DELETE", f"/v1/sessions/{sid}")
    if scored:
        print(f"after 1 s: position RMS {math.sqrt(se_pos / scored) * 1e6:.2f} um, "
              f"heading RMS {math.degrees(math.sqrt(se_phi / scored)):.2f} deg over {scored} frames")


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("csv", help="an ultrasound run, e.g. tests/data/*.ultrasound.csv")
    p.add_argument("--url", default="http://127.0.0.1:8080", help="service base URL")
    p.add_argument("--estimator", choices=["ekf", "sdc"], default="ekf")
    p.add_argument("--keep", action="store_true", help="do not delete the session at the end")
    asyncio.run(stream(p.parse_args()))


if __name__ == "__main__":
    main()
