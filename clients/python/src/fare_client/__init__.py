"""A Python client for fare, the world-action model server (gRPC, fare.v1).

    import numpy as np
    from fare_client import FareClient

    with FareClient("127.0.0.1:50051", api_key=None) as client:
        info = client.server_info()          # cameras, action and chunk layouts
        with client.session("lift the cup", seed=7) as session:
            r = session.step([views], None)  # the initial frame: one keyframe
            while running:
                keyframes, executed = robot.execute(r.actions, r.next_keyframes)
                r = session.step(keyframes, executed)

The generated stubs are ``fare_client.fare_pb2`` and ``fare_client.fare_pb2_grpc``
(regenerate them with ``clients/python/generate.sh``).
"""

from . import fare_pb2, fare_pb2_grpc
from ._client import (
    MAX_MESSAGE_BYTES,
    FareClient,
    FareError,
    ResponseLostError,
    Session,
    StepResult,
    Timing,
    fare_overrides,
)
from ._png import encode_png

__version__ = "0.1.0"

__all__ = [
    "MAX_MESSAGE_BYTES",
    "FareClient",
    "FareError",
    "ResponseLostError",
    "Session",
    "StepResult",
    "Timing",
    "encode_png",
    "fare_overrides",
    "fare_pb2",
    "fare_pb2_grpc",
]
