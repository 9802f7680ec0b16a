"""Byte-level interop of strata's msgpack-numpy codec with openpi-client's (0.1.2, PyPI).

Usage: python msgpack_interop.py write DIR   # DIR/py.msgpack, made by openpi_client.msgpack_numpy
       python msgpack_interop.py check DIR   # DIR/py_roundtrip.msgpack == py.msgpack byte for byte,
                                             # and DIR/rust.msgpack unpacks to what strata meant

crates/serve/tests/interop.rs runs both halves around its own decode / re-encode / encode.
"""
import pathlib
import sys

import numpy as np
from openpi_client import msgpack_numpy

DTYPES = ["bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
          "float16", "float32", "float64"]


def message():
    """Every dtype as an array and as a scalar, strings, bytes, ints, floats, None, nesting."""
    rng = np.random.default_rng(0)
    return {
        "observation/image": rng.integers(0, 256, size=(4, 5, 3), dtype=np.uint8),
        "observation/state": np.linspace(-0.5, 0.5, 8),
        "arrays": {d: (np.arange(6) % 2 if d == "bool" else np.arange(6)).astype(d).reshape(2, 3)
                   for d in DTYPES},
        "scalars": {d: np.array(1).astype(d)[()] for d in DTYPES},
        "empty": np.zeros((0, 3), dtype=np.float32),
        "fortran_order_copy": np.asfortranarray(np.arange(6, dtype=np.int16).reshape(2, 3)),
        "prompt": "pick up the black bowl \u2192 plate",
        "raw": b"\x00\xffbytes",
        "ints": [0, -1, 127, 128, -33, 2**31, -(2**63), 2**64 - 1],
        "floats": [0.5, -1e300, float("inf")],
        "nested": {"list": [1, None, True, False, {"k": [np.float32(2.5)]}]},
    }


def check(d):
    py = (d / "py.msgpack").read_bytes()
    back = (d / "py_roundtrip.msgpack").read_bytes()
    assert back == py, f"strata re-encoded py.msgpack differently ({len(back)} vs {len(py)} bytes)"
    msg = msgpack_numpy.unpackb((d / "rust.msgpack").read_bytes())
    # strata keys each entry by its numpy dtype string ("|b1", "<f4", ...).
    arrays = {np.dtype(k).name: v for k, v in msg["arrays"].items()}
    scalars = {np.dtype(k).name: v for k, v in msg["scalars"].items()}
    assert sorted(arrays) == sorted(DTYPES) == sorted(scalars), (sorted(arrays), sorted(scalars))
    for d_ in DTYPES:
        want = (np.arange(6) % 2 if d_ == "bool" else np.arange(6)).astype(d_).reshape(2, 3)
        got = arrays[d_]
        assert isinstance(got, np.ndarray) and got.dtype == np.dtype(d_), (d_, type(got), got)
        assert got.shape == (2, 3) and (got == want).all(), (d_, got)
        s = scalars[d_]
        if d_ == "float64":
            # np.float64 subclasses float, so Python's packb sends it as a plain float; strata
            # does the same.
            assert type(s) is float, (d_, type(s))
        else:
            assert isinstance(s, np.generic) and s.dtype == np.dtype(d_), (d_, type(s))
        assert s == want.flat[1], (d_, s)
    assert msg["prompt"] == "pick up the fork", msg["prompt"]
    assert msg["nested"] == {"list": [-1, None]}, msg["nested"]
    print("msgpack interop check passed")


if __name__ == "__main__":
    mode, d = sys.argv[1], pathlib.Path(sys.argv[2])
    if mode == "write":
        (d / "py.msgpack").write_bytes(msgpack_numpy.packb(message()))
    elif mode == "check":
        check(d)
    else:
        sys.exit(f"unknown mode {mode!r} (write | check)")
