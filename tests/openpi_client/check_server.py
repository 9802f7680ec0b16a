"""Drives `strata serve` with the real openpi client (openpi-client 0.1.2 from PyPI), the way
openpi's LIBERO example does: uint8 224x224x3 images, float64 state, a prompt.

Usage: python check_server.py PORT [PAUSE_S]

With PAUSE_S the client also sits idle that long (a robot between episodes) and must still be
served: the server's idle timeout must count the client's automatic pong replies as life.
"""
import sys
import time

import numpy as np
from openpi_client import websocket_client_policy

port = int(sys.argv[1])
client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)

meta = client.get_server_metadata()
assert meta["policy"] == "strata", meta
assert meta["action_dim"] == 7 and meta["action_horizon"] == 10, meta

rng = np.random.default_rng(0)
frame = rng.integers(0, 256, size=(224, 224, 3), dtype=np.uint8)
obs = {
    "observation/image": frame,
    "observation/wrist_image": frame[::-1].copy(),
    "observation/state": np.linspace(-0.5, 0.5, 8),
    "prompt": "pick up the black bowl between the plate and the ramekin and place it on the plate",
}
assert obs["observation/state"].dtype == np.float64

routes = []
for i in range(4):
    out = client.infer(obs)
    actions = out["actions"]
    assert isinstance(actions, np.ndarray), type(actions)
    assert actions.shape == (10, 7) and actions.dtype == np.float32, (actions.shape, actions.dtype)
    assert np.isfinite(actions).all()
    assert out["server_timing"]["infer_ms"] > 0
    assert ("prev_total_ms" in out["server_timing"]) == (i > 0), out["server_timing"]
    assert out["policy_timing"]["infer_ms"] > 0
    routes.append(out["strata"]["route"])
assert routes == ["miss", "hit", "hit", "hit"], routes

# A bad request raises RuntimeError in the client; the connection keeps working.
bad = dict(obs, **{"observation/image": np.zeros((224, 224), np.uint8)})
try:
    client.infer(bad)
    raise AssertionError("a 2-D image was accepted")
except RuntimeError as e:
    assert "observation/image" in str(e), e
assert client.infer(obs)["actions"].shape == (10, 7)

# A new scene misses, the old one is still cached.
other = dict(obs, **{"observation/image": 255 - frame})
assert client.infer(other)["strata"]["route"] == "miss"
assert client.infer(obs)["strata"]["route"] == "hit"
if len(sys.argv) > 2:
    time.sleep(float(sys.argv[2]))
    assert client.infer(obs)["actions"].shape == (10, 7)
print("openpi-client check passed:", routes)
