"""Load benchmark for `strata serve` with the real openpi client: N concurrent clients, each
sending R LIBERO-shaped requests (a new scene every 10 requests, so the cache both hits and
misses). Writes throughput, latency percentiles and failures as JSON.

Usage: python tools/load_bench.py --port 8000 [--clients 8] [--requests 200] [--out FILE]
(start the server first, e.g. `strata serve --checkpoint ckpt/tiny --port 8000`).
"""
import argparse
import json
import threading
import time

import numpy as np
from openpi_client import websocket_client_policy

p = argparse.ArgumentParser()
p.add_argument("--port", type=int, default=8000)
p.add_argument("--clients", type=int, default=8)
p.add_argument("--requests", type=int, default=200)
p.add_argument("--out", default="bench/results/serve_load_tiny.json")
args = p.parse_args()

latencies, failures, lock = [], [], threading.Lock()


def client(idx):
    rng = np.random.default_rng(idx)
    c = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=args.port)
    frame = None
    for r in range(args.requests):
        if r % 10 == 0:
            frame = rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
        obs = {
            "observation/image": frame,
            "observation/wrist_image": frame[::-1].copy(),
            "observation/state": rng.normal(size=8),
            "prompt": "pick up the black bowl on the stove and place it on the plate",
        }
        t = time.perf_counter()
        try:
            out = client_infer(c, obs)
            assert out["actions"].shape == (10, 7)
            with lock:
                latencies.append((time.perf_counter() - t) * 1e3)
        except Exception as e:  # noqa: BLE001 - every failure is counted and reported
            with lock:
                failures.append(repr(e))


def client_infer(c, obs):
    return c.infer(obs)


t0 = time.perf_counter()
threads = [threading.Thread(target=client, args=(i,)) for i in range(args.clients)]
for t in threads:
    t.start()
for t in threads:
    t.join()
wall = time.perf_counter() - t0
lat = np.array(latencies)
result = {
    "clients": args.clients,
    "requests_per_client": args.requests,
    "completed": len(latencies),
    "failed": len(failures),
    "failures": failures[:10],
    "wall_s": wall,
    "throughput_rps": len(latencies) / wall,
    "latency_ms": {q: float(np.percentile(lat, float(q[1:]))) for q in ("p50", "p90", "p99")} if len(lat) else None,
}
with open(args.out, "w") as f:
    json.dump(result, f, indent=2)
print(json.dumps(result, indent=2))
