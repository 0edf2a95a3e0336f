"""A Python robot client for fare (the example for Python users).

It generates the gRPC stubs from ``proto/fare/v1/fare.proto`` with grpcio-tools, asks the
server for its cameras and action layout, opens a session and streams an episode: the
initial frame, then per chunk the keyframes captured while the chunk ran and the actions
the robot executed. Replace ``SyntheticRobot`` with your robot (or simulator).

    python tests/python/fare_client.py --server 127.0.0.1:50051 --chunks 5
"""

from __future__ import annotations

import argparse
import importlib
import os
import queue
import sys
import tempfile
from pathlib import Path

import grpc

REPO = Path(__file__).resolve().parents[2]
PROTO_ROOT = REPO / "proto"
PROTO_FILE = "fare/v1/fare.proto"


def generate_stubs(out_dir: str | os.PathLike) -> tuple:
    """Compiles fare.proto into ``out_dir`` and returns the (messages, services) modules."""
    from grpc_tools import protoc

    out_dir = str(out_dir)
    include = Path(importlib.import_module("grpc_tools").__file__).parent / "_proto"
    rc = protoc.main([
        "grpc_tools.protoc",
        f"-I{PROTO_ROOT}",
        f"-I{include}",
        f"--python_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        PROTO_FILE,
    ])
    if rc != 0:
        raise RuntimeError(f"protoc failed with {rc}")
    if out_dir not in sys.path:
        sys.path.insert(0, out_dir)
    pb = importlib.import_module("fare.v1.fare_pb2")
    pb_grpc = importlib.import_module("fare.v1.fare_pb2_grpc")
    return pb, pb_grpc


class SyntheticRobot:
    """Stands in for a robot: flat-colour views that brighten as the executed actions grow."""

    def __init__(self, pb, info, seed: int = 0):
        self.pb = pb
        self.cameras = [(c.name, c.height, c.width) for c in info.cameras]
        self.channels = len(info.action_layout.channels)
        self.t = 0.0
        self.level = 40 + seed % 50

    def capture(self):
        """One keyframe: an RGB8 image per camera, in the server's camera order."""
        views = []
        for i, (_, h, w) in enumerate(self.cameras):
            colour = bytes([self.level % 256, (self.level + 40 * i) % 256, 90])
            views.append(self.pb.Image(width=w, height=h, encoding=self.pb.IMAGE_ENCODING_RGB8,
                                       data=colour * (h * w)))
        return self.pb.Keyframe(views=views, capture_time_s=self.t)

    def execute(self, chunk, keyframes: int):
        """Runs an action chunk ([steps, channels], time-major), capturing ``keyframes``
        keyframes evenly while it runs; returns them and the actions that ran.

        Execute every step you receive: a pinned chunk (chunk 0, and the first after a Prefix
        or Reset) arrives without its pinned frame's steps (``StepResponse.pinned_steps``)."""
        steps, channels = chunk.steps, chunk.channels
        assert channels == self.channels and len(chunk.data) == steps * channels
        every = max(1, steps // keyframes)
        captured = []
        for t in range(steps):
            row = chunk.data[t * channels:(t + 1) * channels]
            self.level += int(sum(abs(v) for v in row) * 10) % 3 + 1
            self.t += 0.04
            if (t + 1) % every == 0 and len(captured) < keyframes:
                captured.append(self.capture())
        executed = self.pb.ActionChunk(data=list(chunk.data), steps=steps, channels=channels)
        return captured, executed


def run_episode(pb, pb_grpc, server: str, chunks: int, seed: int = 0, instruction: str = "lift the cup"):
    """Streams ``chunks`` chunks and returns the StepResponses."""
    channel = grpc.insecure_channel(server, options=[
        ("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)])
    stub = pb_grpc.WorldActionServiceStub(channel)
    info = stub.GetServerInfo(pb.GetServerInfoRequest())
    robot = SyntheticRobot(pb, info, seed)
    session = stub.CreateSession(pb.CreateSessionRequest(instruction=instruction, seed=seed))
    requests: queue.Queue = queue.Queue()

    def request_iter():
        while True:
            item = requests.get()
            if item is None:
                return
            yield item

    requests.put(pb.StreamSessionRequest(
        session_id=session.session_id,
        observation=pb.Observation(keyframes=[robot.capture()], expected_chunk_index=0)))
    responses = []
    stream = stub.StreamSession(request_iter())
    try:
        for k, resp in enumerate(stream):
            if resp.chunk_index != k:
                raise RuntimeError(f"expected chunk {k}, got {resp.chunk_index}")
            responses.append(resp)
            if k + 1 == chunks:
                break
            # The response says what the next observation carries (fewer keyframes after a
            # pinned chunk).
            keyframes, executed = robot.execute(resp.actions, resp.next_keyframes)
            requests.put(pb.StreamSessionRequest(observation=pb.Observation(
                keyframes=keyframes, executed_actions=executed, expected_chunk_index=k + 1)))
    finally:
        requests.put(None)
    stub.CloseSession(pb.CloseSessionRequest(session_id=session.session_id))
    channel.close()
    return responses


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--chunks", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        pb, pb_grpc = generate_stubs(d)
        for r in run_episode(pb, pb_grpc, args.server, args.chunks, args.seed):
            d_ = r.decision
            print(f"chunk {r.chunk_index}: {r.actions.steps}x{r.actions.channels} actions "
                  f"({r.pinned_steps} pinned steps left out), {r.timing.total_ms:.1f} ms, "
                  f"triggered={d_.triggered}, choice={pb.Hypothesis.Name(d_.choice)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
