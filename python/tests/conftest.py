import os
import pathlib
import socket
import subprocess
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def binary(name):
    d = pathlib.Path(os.environ.get("SKYDROP_BIN_DIR", ROOT / "target" / "release"))
    p = d / name
    if not p.exists():
        pytest.fail(f"{p} is missing: build it (cargo build --release) or set SKYDROP_BIN_DIR")
    return p


@pytest.fixture
def skydrop_bin():
    return binary("skydrop")


@pytest.fixture
def lockstep_sitl():
    """A `skydrop-sitl --lockstep` on a free loopback UDP port; yields its udpout conn."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    p = subprocess.Popen(
        [str(binary("skydrop-sitl")), "--preset", "small", "--lockstep", "--udpin", f"127.0.0.1:{port}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "RUST_LOG": "warn"},
    )
    time.sleep(0.3)
    try:
        yield f"udpout:127.0.0.1:{port}"
    finally:
        p.kill()
        p.wait()
