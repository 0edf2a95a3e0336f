"""Fixtures of the Python client tests: a real `fare serve` process and the package's example.

The server command is ``FARE_SERVE_CMD`` (default ``target/debug/fare serve``, the embedded
default: the small preset on the RoboTwin layout), started on 127.0.0.1:0. Tests that step
wait until it is SERVING (at most FARE_WARM_TIMEOUT_S seconds).
"""

import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import grpc
import pytest

REPO = Path(__file__).resolve().parents[2]
CLIENT_DIR = REPO / "clients" / "python"
sys.path.insert(0, str(CLIENT_DIR / "examples"))

START_TIMEOUT_S = 60
WARM_TIMEOUT_S = float(os.environ.get("FARE_WARM_TIMEOUT_S", "900"))


def start_server(extra_env=None, extra_args=(), pattern=r"listening on ([0-9.]+:[0-9]+)"):
    """Starts `fare serve` on a free port with `extra_args`; returns (process, the first match
    of `pattern` in its stdout: by default the gRPC "127.0.0.1:PORT")."""
    cmd = shlex.split(os.environ.get("FARE_SERVE_CMD", str(REPO / "target/debug/fare") + " serve"))
    env = {k: v for k, v in os.environ.items() if k != "FARE_API_KEY"}
    env.update(extra_env or {})
    proc = subprocess.Popen(cmd + ["--bind", "127.0.0.1:0", *extra_args], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env)
    addr = None
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline and addr is None:
        line = proc.stdout.readline()
        if not line:
            break
        m = re.search(pattern, line)
        if m:
            addr = m.group(1)
    if addr is None:
        proc.kill()
        pytest.fail(f"server did not start: {cmd}")
    return proc, addr


def stop_server(proc):
    proc.terminate()
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="session")
def server():
    proc, addr = start_server()
    yield addr
    stop_server(proc)


def health_status(addr) -> str:
    """The fare service's grpc.health.v1 status, e.g. "SERVING" or "NOT_SERVING"."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(addr) as ch:
        resp = health_pb2_grpc.HealthStub(ch).Check(
            health_pb2.HealthCheckRequest(service="fare.v1.WorldActionService"), timeout=10)
    return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)


@pytest.fixture(scope="session")
def serving(server):
    """The server's address once its health service says SERVING."""
    deadline = time.monotonic() + WARM_TIMEOUT_S
    status = health_status(server)
    while status != "SERVING" and time.monotonic() < deadline:
        time.sleep(1)
        status = health_status(server)
    assert status == "SERVING", f"server not SERVING within {WARM_TIMEOUT_S}s: {status}"
    return server
