"""Tests of the Python robot client against a real server process.

The server command is ``FARE_SERVE_CMD`` (default ``target/debug/fare serve``, the embedded
default: the small preset on the RoboTwin layout), started on 127.0.0.1:0. The episode test
waits until the server is SERVING (at most FARE_WARM_TIMEOUT_S seconds) and streams an
episode through the real model engine.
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

sys.path.insert(0, str(Path(__file__).parent))
import fare_client  # noqa: E402

START_TIMEOUT_S = 60
WARM_TIMEOUT_S = float(os.environ.get("FARE_WARM_TIMEOUT_S", "900"))


@pytest.fixture(scope="session")
def stubs(tmp_path_factory):
    return fare_client.generate_stubs(tmp_path_factory.mktemp("stubs"))


@pytest.fixture(scope="session")
def server():
    cmd = shlex.split(os.environ.get("FARE_SERVE_CMD", str(fare_client.REPO / "target/debug/fare") + " serve"))
    proc = subprocess.Popen(cmd + ["--bind", "127.0.0.1:0"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    addr = None
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline and addr is None:
        line = proc.stdout.readline()
        if not line:
            break
        m = re.search(r"listening on ([0-9.]+:[0-9]+)", line)
        if m:
            addr = m.group(1)
    if addr is None:
        proc.kill()
        pytest.fail(f"server did not start: {cmd}")
    yield addr
    proc.terminate()
    proc.wait(timeout=30)


def health_status(addr) -> str:
    """The fare service's grpc.health.v1 status, e.g. "SERVING" or "NOT_SERVING"."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    with grpc.insecure_channel(addr) as ch:
        resp = health_pb2_grpc.HealthStub(ch).Check(
            health_pb2.HealthCheckRequest(service="fare.v1.WorldActionService"), timeout=10)
    return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)


def test_stubs_are_generated_from_the_proto(stubs):
    pb, pb_grpc = stubs
    assert hasattr(pb_grpc, "WorldActionServiceStub")
    assert pb.DESCRIPTOR.services_by_name["WorldActionService"].methods_by_name["StreamSession"]


def test_server_info(stubs, server):
    pb, pb_grpc = stubs
    with grpc.insecure_channel(server) as ch:
        info = pb_grpc.WorldActionServiceStub(ch).GetServerInfo(pb.GetServerInfoRequest())
    assert [c.name for c in info.cameras] == ["cam_high", "cam_left_wrist", "cam_right_wrist"]
    assert (info.cameras[0].height, info.cameras[0].width) == (256, 320)
    assert info.chunk.actions_per_chunk == 32
    assert (info.chunk.keyframes_per_chunk, info.chunk.keyframes_after_pinned_chunk) == (8, 4)
    assert info.chunk.pinned_action_steps == 16
    assert len(info.action_layout.channels) == 16
    assert abs(info.fare.settings.epsilon_p - 0.03) < 1e-6
    assert info.model.source == "preset:small" and info.model.layers == 4


def test_invalid_request_names_the_field(stubs, server):
    pb, pb_grpc = stubs
    with grpc.insecure_channel(server) as ch:
        with pytest.raises(grpc.RpcError) as e:
            pb_grpc.WorldActionServiceStub(ch).Step(pb.StepRequest(session_id="", observation=pb.Observation()))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.details() == "session_id: must not be empty"


def wait_serving(server):
    deadline = time.monotonic() + WARM_TIMEOUT_S
    status = health_status(server)
    while status != "SERVING" and time.monotonic() < deadline:
        time.sleep(1)
        status = health_status(server)
    assert status == "SERVING", f"server not SERVING within {WARM_TIMEOUT_S}s: {status}"


def test_streams_an_episode(stubs, server):
    pb, pb_grpc = stubs
    wait_serving(server)
    responses = fare_client.run_episode(pb, pb_grpc, server, chunks=4, seed=3)
    assert [r.chunk_index for r in responses] == [0, 1, 2, 3]
    # Chunk 0 is pinned on the initial frame: its pinned latent frame's 16 steps are left out.
    assert (responses[0].pinned_steps, responses[0].actions.steps) == (16, 16)
    assert responses[0].next_keyframes == 4
    for k, r in enumerate(responses):
        if k > 0:
            assert (r.pinned_steps, r.actions.steps, r.next_keyframes) == (0, 32, 8)
        assert r.actions.channels == 16
        assert len(r.actions.data) == r.actions.steps * 16
        assert all(abs(v) < 1e6 for v in r.actions.data)
        assert r.timing.total_ms > 0
        assert r.cache_chunks == k + 1
        assert r.decision.step == k
    assert responses[0].decision.skip_reasons == [pb.SKIP_REASON_FIRST_OBSERVATION]


def test_same_seed_same_actions(stubs, server):
    pb, pb_grpc = stubs
    wait_serving(server)
    a = fare_client.run_episode(pb, pb_grpc, server, chunks=2, seed=8)
    b = fare_client.run_episode(pb, pb_grpc, server, chunks=2, seed=8)
    assert [list(r.actions.data) for r in a] == [list(r.actions.data) for r in b]
