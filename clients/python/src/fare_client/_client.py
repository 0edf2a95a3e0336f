"""The typed client: FareClient, Session, StepResult, FareError."""

from __future__ import annotations

import dataclasses
import re
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import grpc
import numpy as np
from google.protobuf import json_format

from . import fare_pb2 as pb
from . import fare_pb2_grpc as pb_grpc
from ._png import check_view, encode_png

#: Largest message either way (a keyframe set at RoboTwin sizes is a few MB as PNG).
MAX_MESSAGE_BYTES = 64 << 20

_FIELD_PATH = re.compile(r"^[A-Za-z_]\w*(\[\d+\])*(\.[A-Za-z_]\w*(\[\d+\])*)*$")


class FareError(Exception):
    """A failed call: the RPC, the gRPC status code and the server's message.

    For INVALID_ARGUMENT the server's message starts with the field path
    (``observation.keyframes[0].views[1].height: expected 128, got 100``): ``field`` is it.
    """

    def __init__(self, method: str, code: grpc.StatusCode, details: str):
        self.method = method
        self.code = code
        self.details = details
        super().__init__(f"{method}: {code.name}: {details}")

    @property
    def field(self) -> str | None:
        """The request field the server named, for INVALID_ARGUMENT; else None."""
        if self.code != grpc.StatusCode.INVALID_ARGUMENT:
            return None
        head, sep, _ = self.details.partition(": ")
        return head if sep and _FIELD_PATH.match(head) else None

    @classmethod
    def from_rpc(cls, method: str, e: grpc.RpcError) -> FareError:
        code = e.code() if callable(getattr(e, "code", None)) else grpc.StatusCode.UNKNOWN
        details = e.details() if callable(getattr(e, "details", None)) else str(e)
        return cls(method, code or grpc.StatusCode.UNKNOWN, details or "")


class ResponseLostError(FareError):
    """A step was committed while the connection was down and the server does not replay
    lost responses, so its actions cannot be fetched again. ``session_info`` is where the
    session stands now (its ``next_chunk_index`` is one past the lost chunk)."""

    def __init__(self, method: str, details: str, session_info: pb.SessionInfo):
        super().__init__(method, grpc.StatusCode.FAILED_PRECONDITION, details)
        self.session_info = session_info


@dataclasses.dataclass(frozen=True)
class Timing:
    """Where the server's time of one step went, in milliseconds (the parts add up to total)."""

    encode_ms: float
    model_ms: float
    progress_ms: float
    queue_ms: float
    total_ms: float


@dataclasses.dataclass(frozen=True)
class StepResult:
    """One action chunk with its decision record."""

    session_id: str
    #: Index of this chunk in the episode (0 answers the initial frame).
    chunk_index: int
    #: float32 [steps, channels], robot units, time-major. Execute every step.
    actions: np.ndarray
    #: Steps of a pinned latent frame left out of ``actions`` (chunk 0 and the first chunk
    #: after a Prefix or Reset), 0 otherwise.
    pinned_steps: int
    #: Keyframes the next observation must carry.
    next_keyframes: int
    #: Steps the next observation's executed_actions must have (= actions.shape[0]).
    next_action_steps: int
    #: The FaRe decision record (proto field names; enums as names; unset optionals absent).
    decision: dict[str, Any]
    timing: Timing
    #: Chunk segments and bytes in the committed KV cache after this step.
    cache_chunks: int
    cache_bytes: int
    #: True when the server answered a repeated chunk index by replaying its last response.
    replayed: bool
    #: Calls it took (more than 1 after a dropped connection).
    attempts: int
    #: The response as received.
    raw: pb.StepResponse = dataclasses.field(repr=False, compare=False)

    @classmethod
    def from_proto(cls, r: pb.StepResponse, attempts: int = 1) -> StepResult:
        steps, channels = r.actions.steps, r.actions.channels
        data = np.asarray(r.actions.data, dtype=np.float32)
        if data.size != steps * channels:
            raise ValueError(f"StepResponse.actions: {data.size} values for shape [{steps}, {channels}]")
        t = r.timing
        return cls(
            session_id=r.session_id,
            chunk_index=r.chunk_index,
            actions=data.reshape(steps, channels),
            pinned_steps=r.pinned_steps,
            next_keyframes=r.next_keyframes,
            next_action_steps=r.next_action_steps,
            decision=json_format.MessageToDict(
                r.decision, preserving_proto_field_name=True,
                always_print_fields_with_no_presence=True, unquote_int64_if_possible=True),
            timing=Timing(t.encode_ms, t.model_ms, t.progress_ms, t.queue_ms, t.total_ms),
            cache_chunks=r.cache_chunks,
            cache_bytes=r.cache_bytes,
            replayed=r.replayed,
            attempts=attempts,
            raw=r,
        )


def _enum_value(enum: Any, value: Any, field: str) -> int:
    """An enum value from its number, its full name (COUNTER_POLICY_KEEP) or its short name
    (keep, "max-excursion")."""
    names = {v.name: v.number for v in enum.values}
    prefix = next((v.name[: -len("UNSPECIFIED")] for v in enum.values if v.name.endswith("UNSPECIFIED")), "")
    if isinstance(value, bool):
        pass
    elif isinstance(value, (int, np.integer)) and int(value) in names.values():
        return int(value)
    elif isinstance(value, str):
        key = value.strip().upper().replace("-", "_")
        for candidate in (key, prefix + key):
            if candidate in names:
                return names[candidate]
    choices = ", ".join(n[len(prefix):].lower() for n in names if not n.endswith("UNSPECIFIED"))
    raise ValueError(f"{field}: unknown value {value!r} (one of: {choices})")


def fare_overrides(fare: Mapping[str, Any]) -> tuple[pb.FareSettings, bool | None]:
    """Maps a dict of per-session FaRe overrides onto ``FareSettings`` (the proto's field
    names: ``{"epsilon_p": 0.05, "hypotheses": ["continue", "reset"], "counter_policy":
    "keep"}``). The key ``enabled`` maps to CreateSessionRequest.fare_enabled. Returns the
    settings and fare_enabled (None when not given). Raises ValueError naming the key."""
    settings = pb.FareSettings()
    enabled = None
    if not isinstance(fare, Mapping):
        raise ValueError(f"fare: expected a dict of FaRe overrides, got {type(fare).__name__}")
    fields = pb.FareSettings.DESCRIPTOR.fields_by_name
    for key, value in fare.items():
        name = f"fare[{key!r}]"
        if key == "enabled":
            if not isinstance(value, bool):
                raise ValueError(f"{name}: expected a bool, got {value!r}")
            enabled = value
            continue
        fd = fields.get(key)
        if fd is None:
            known = ", ".join(["enabled", *fields])
            raise ValueError(f"{name}: unknown FaRe setting (known: {known})")
        if fd.type == fd.TYPE_ENUM:
            if fd.is_repeated:
                if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
                    raise ValueError(f"{name}: expected a list, got {value!r}")
                getattr(settings, key).extend(
                    _enum_value(fd.enum_type, v, f"{name}[{i}]") for i, v in enumerate(value))
            else:
                setattr(settings, key, _enum_value(fd.enum_type, value, name))
        elif fd.type == fd.TYPE_BOOL:
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{name}: expected a bool, got {value!r}")
            setattr(settings, key, bool(value))
        elif fd.type in (fd.TYPE_FLOAT, fd.TYPE_DOUBLE):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name}: expected a number, got {value!r}")
            setattr(settings, key, float(value))
        else:  # the unsigned integers
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name}: expected an integer, got {value!r}")
            try:
                setattr(settings, key, int(value))
            except ValueError as e:
                raise ValueError(f"{name}: {e}") from None
    return settings, enabled


class FareClient:
    """A connection to a ``fare serve`` (``host:port``), with the API key when one is needed.

    Use it as a context manager, or call ``close()``. Calls take ``timeout_s`` as the gRPC
    deadline (None: no deadline). ``Session.step`` reconnects after a dropped connection
    for up to ``reconnect_timeout_s`` seconds and resends the same observation with the same
    expected_chunk_index.

        with FareClient("127.0.0.1:50051") as client:
            info = client.server_info()
            with client.session("lift the cup", seed=7) as s:
                r = s.step([initial_views], None)
    """

    def __init__(
        self,
        addr: str,
        api_key: str | None = None,
        *,
        timeout_s: float | None = None,
        reconnect_timeout_s: float = 30.0,
        png_level: int = 1,
        credentials: grpc.ChannelCredentials | None = None,
        options: Sequence[tuple[str, Any]] = (),
    ):
        for scheme in ("http://", "grpc://"):
            addr = addr.removeprefix(scheme)
        self.addr = addr
        self.timeout_s = timeout_s
        self.reconnect_timeout_s = reconnect_timeout_s
        self.png_level = png_level
        self._metadata: tuple[tuple[str, str], ...] = (
            (("authorization", f"Bearer {api_key}"),) if api_key else ())
        self._credentials = credentials
        self._options = [
            ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
            ("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
            # Come back quickly after a dropped connection (the default backoff grows to 120 s).
            ("grpc.initial_reconnect_backoff_ms", 200),
            ("grpc.min_reconnect_backoff_ms", 200),
            ("grpc.max_reconnect_backoff_ms", 2000),
            *options,
        ]
        self._lock = threading.Lock()
        self._info: pb.ServerInfo | None = None
        self._channel: grpc.Channel | None = None
        self._stub: pb_grpc.WorldActionServiceStub | None = None
        self._connect()

    # -- connection -------------------------------------------------------------------------

    def _connect(self) -> None:
        if self._credentials is not None:
            channel = grpc.secure_channel(self.addr, self._credentials, options=self._options)
        else:
            channel = grpc.insecure_channel(self.addr, options=self._options)
        with self._lock:
            self._channel, self._stub = channel, pb_grpc.WorldActionServiceStub(channel)

    def reconnect(self) -> None:
        """Closes the channel and opens a new one. Sessions carry on on the new channel."""
        with self._lock:
            old, self._channel, self._stub = self._channel, None, None
        if old is not None:
            old.close()
        self._connect()

    def close(self) -> None:
        """Closes the channel (sessions stay open on the server: close them first)."""
        with self._lock:
            old, self._channel, self._stub = self._channel, None, None
        if old is not None:
            old.close()

    def __enter__(self) -> FareClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def channel(self) -> grpc.Channel:
        """The current gRPC channel (replaced by ``reconnect``)."""
        with self._lock:
            if self._channel is None:
                raise RuntimeError("FareClient is closed")
            return self._channel

    @property
    def stub(self) -> pb_grpc.WorldActionServiceStub:
        """The raw generated stub on the current channel (for StreamSession and the like);
        pass ``metadata=client.metadata`` with each call when the server needs a key."""
        with self._lock:
            if self._stub is None:
                raise RuntimeError("FareClient is closed")
            return self._stub

    @property
    def metadata(self) -> tuple[tuple[str, str], ...]:
        """The call metadata (the API key) this client sends."""
        return self._metadata

    def _call(self, method: str, request: Any, timeout: float | None = None) -> Any:
        try:
            return getattr(self.stub, method)(
                request, timeout=self.timeout_s if timeout is None else timeout, metadata=self._metadata)
        except grpc.RpcError as e:
            raise FareError.from_rpc(method, e) from e

    def _wait_connected(self, deadline: float) -> bool:
        try:
            grpc.channel_ready_future(self.channel).result(timeout=max(0.0, deadline - time.monotonic()))
            return True
        except grpc.FutureTimeoutError:
            return False

    # -- calls ------------------------------------------------------------------------------

    def server_info(self) -> pb.ServerInfo:
        """Cameras (in camera order) and their sizes, the action and chunk layouts, the model
        and the FaRe configuration."""
        info = self._call("GetServerInfo", pb.GetServerInfoRequest())
        self._info = info
        return info

    def wait_ready(self, timeout_s: float = 900.0, poll_s: float = 1.0) -> pb.ServerInfo:
        """Waits until the model is warmed up (ServerInfo.model.ready); returns the info.
        Raises TimeoutError when it is not ready within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                info = self.server_info()
                if info.model.ready:
                    return info
            except FareError as e:
                if e.code != grpc.StatusCode.UNAVAILABLE:
                    raise
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{self.addr}: model not ready within {timeout_s} s")
            time.sleep(poll_s)

    def cameras(self) -> list[pb.CameraInfo]:
        """The server's cameras in camera order (from a cached server_info)."""
        if self._info is None:
            self.server_info()
        assert self._info is not None
        return list(self._info.cameras)

    def session(
        self,
        instruction: str,
        seed: int,
        goal: Mapping[str, np.ndarray] | Sequence[np.ndarray] | None = None,
        fare: Mapping[str, Any] | None = None,
    ) -> Session:
        """Opens a session (one episode). ``goal``: one view per camera, a list in camera order
        or a dict by camera name (HxWx3 uint8). ``fare``: per-session FaRe overrides (see
        ``fare_overrides``). Not retried: a lost answer would leave a session open until the
        server's idle timeout."""
        if not isinstance(instruction, str):
            raise ValueError(f"instruction: expected a str, got {type(instruction).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 1 << 64:
            raise ValueError(f"seed: expected an integer in [0, 2^64), got {seed!r}")
        req = pb.CreateSessionRequest(instruction=instruction, seed=int(seed))
        if goal is not None:
            req.goal.CopyFrom(self._keyframe(goal, "goal", 0.0))
        if fare is not None:
            settings, enabled = fare_overrides(fare)
            req.fare.CopyFrom(settings)
            if enabled is not None:
                req.fare_enabled = enabled
        return Session(self, self._call("CreateSession", req))

    def resume(self, session_id: str) -> Session:
        """A Session object for a session that is already open (after a restart of the client,
        or on a new connection): it continues at the chunk GetSession reports."""
        return Session(self, self.get_session(session_id))

    def get_session(self, session_id: str) -> pb.SessionInfo:
        """Where a session stands (next_chunk_index, next_keyframes, cache, interventions)."""
        return self._call("GetSession", pb.GetSessionRequest(session_id=session_id))

    # -- encoding ---------------------------------------------------------------------------

    def _keyframe(self, views: Any, field: str, capture_time_s: float) -> pb.Keyframe:
        if isinstance(views, Mapping):
            names = [c.name for c in self.cameras()]
            unknown = [k for k in views if k not in names]
            if unknown:
                raise ValueError(f"{field}: unknown camera {unknown[0]!r} (cameras: {', '.join(names)})")
            missing = [n for n in names if n not in views]
            if missing:
                raise ValueError(f"{field}: no view for camera {missing[0]!r}")
            views = [views[n] for n in names]
        elif isinstance(views, np.ndarray) and views.ndim == 4:
            views = list(views)  # cameras of one size stacked: [camera, H, W, 3]
        elif isinstance(views, (np.ndarray, str, bytes)) or not isinstance(views, Sequence):
            raise ValueError(f"{field}: expected a list of views in camera order or a dict by camera name")
        images = []
        for i, v in enumerate(views):
            a = check_view(v, f"{field}[{i}]")
            images.append(pb.Image(width=a.shape[1], height=a.shape[0], encoding=pb.IMAGE_ENCODING_PNG,
                                   data=encode_png(a, self.png_level)))
        return pb.Keyframe(views=images, capture_time_s=float(capture_time_s))


def _action_chunk(actions: Any, field: str = "executed_actions") -> pb.ActionChunk:
    a = np.asarray(actions)
    if a.ndim != 2 or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{field}: expected a float array [steps, channels], got dtype={a.dtype} "
                         f"shape={a.shape}")
    a = a.astype(np.float32, copy=False)
    return pb.ActionChunk(data=a.ravel().tolist(), steps=a.shape[0], channels=a.shape[1])


class Session:
    """One open episode on the server. Not thread-safe: one step at a time.

    ``next_chunk_index``, ``next_keyframes`` and ``next_action_steps`` say what the next
    ``step`` sends and expects; they follow every response (or GetSession, for ``resume``).
    """

    def __init__(self, client: FareClient, info: pb.SessionInfo):
        self.client = client
        self.id: str = info.session_id
        self.info = info
        self.next_chunk_index: int = info.next_chunk_index
        self.next_keyframes: int = info.next_keyframes
        self.next_action_steps: int = info.next_action_steps
        self.closed = False

    def __repr__(self) -> str:
        return f"Session({self.id!r}, next_chunk_index={self.next_chunk_index})"

    def __enter__(self) -> Session:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if self.closed:
            return
        try:
            self.close()
        except (FareError, RuntimeError):
            if exc_type is None:
                raise  # do not hide an exception already on its way out

    def step(
        self,
        keyframes: Sequence[Sequence[np.ndarray] | Mapping[str, np.ndarray]],
        executed_actions: Any = None,
        client_progress: float | None = None,
        *,
        capture_times: Sequence[float] | None = None,
        robot_state: Any = None,
    ) -> StepResult:
        """Sends one observation and returns the next action chunk.

        ``keyframes``: the instants captured while the previous chunk ran, oldest first (one
        for the initial frame), each a list of HxWx3 uint8 views in the server's camera order
        (or a dict by camera name). ``executed_actions``: what the robot executed for the
        previous chunk, [steps, channels] (None for the initial frame). ``client_progress``:
        optional p_t in [-1, 1]. ``capture_times``: optional seconds per keyframe (default 0).
        ``robot_state``: optional measured state after each executed step (end-effector pose
        and gripper opening in the action layout), the shape of ``executed_actions``; FaRe's
        motion gate reads it instead of the commands when given.

        The request always carries ``expected_chunk_index``. After a dropped connection
        (UNAVAILABLE) it reconnects and sends the same request again: a server that replays
        answers with the chunk it committed (``StepResult.replayed``); one that does not
        raises ``ResponseLostError`` if the step had been committed.
        """
        if self.closed:
            raise RuntimeError(f"session {self.id} is closed")
        if isinstance(keyframes, np.ndarray) and keyframes.ndim == 5:
            keyframes = [list(k) for k in keyframes]
        if isinstance(keyframes, (str, bytes, Mapping)) or not isinstance(keyframes, Sequence):
            raise ValueError("keyframes: expected a list of instants, each a list of views")
        if keyframes and isinstance(keyframes[0], np.ndarray) and keyframes[0].ndim == 3:
            raise ValueError("keyframes: expected a list of instants, each a list of views; got a list of "
                             "images (wrap one instant's views as [views])")
        if capture_times is not None and len(capture_times) != len(keyframes):
            raise ValueError(f"capture_times: {len(capture_times)} times for {len(keyframes)} keyframes")
        times = capture_times if capture_times is not None else [0.0] * len(keyframes)
        obs = pb.Observation(
            keyframes=[self.client._keyframe(k, f"keyframes[{i}]", t) for i, (k, t) in enumerate(zip(keyframes, times))],
            expected_chunk_index=self.next_chunk_index,
        )
        if executed_actions is not None:
            obs.executed_actions.CopyFrom(_action_chunk(executed_actions))
        if robot_state is not None:
            obs.robot_state.CopyFrom(_action_chunk(robot_state, "robot_state"))
        if client_progress is not None:
            obs.client_progress = float(client_progress)
        resp, attempts = self._send(pb.StepRequest(session_id=self.id, observation=obs))
        result = StepResult.from_proto(resp, attempts)
        self.next_chunk_index = result.chunk_index + 1
        self.next_keyframes = result.next_keyframes
        self.next_action_steps = result.next_action_steps
        return result

    def _send(self, req: pb.StepRequest) -> tuple[pb.StepResponse, int]:
        client = self.client
        deadline = time.monotonic() + client.reconnect_timeout_s
        backoff, attempts = 0.1, 0
        while True:
            attempts += 1
            try:
                return client._call("Step", req), attempts
            except FareError as e:
                if attempts > 1 and e.code == grpc.StatusCode.FAILED_PRECONDITION:
                    self._raise_if_lost(e)
                if e.code != grpc.StatusCode.UNAVAILABLE:
                    raise
                if time.monotonic() + backoff >= deadline:
                    raise FareError("Step", e.code, (
                        f"{e.details} (gave up after {attempts} attempts in {client.reconnect_timeout_s} s; "
                        f"chunk {self.next_chunk_index} may have been committed: Session.refresh() tells)")) from e
            time.sleep(backoff)
            backoff = min(2 * backoff, 2.0)
            client._wait_connected(deadline)

    def _raise_if_lost(self, e: FareError) -> None:
        """After a retry, FAILED_PRECONDITION with the session one chunk further means the
        first attempt was committed and this server did not replay it."""
        try:
            info = self.client.get_session(self.id)
        except FareError:
            return
        if info.next_chunk_index == self.next_chunk_index + 1:
            raise ResponseLostError("Step", (
                f"chunk {self.next_chunk_index} of session {self.id} was committed while the connection "
                f"was down, and the server did not replay it ({e.details}); its actions are lost: "
                f"Session.refresh() moves on to chunk {info.next_chunk_index}"), info) from e

    def refresh(self) -> pb.SessionInfo:
        """Asks the server where the session stands and continues from there (the chunk index,
        keyframes and action steps of the next observation)."""
        info = self.client.get_session(self.id)
        self.info = info
        self.next_chunk_index = info.next_chunk_index
        self.next_keyframes = info.next_keyframes
        self.next_action_steps = info.next_action_steps
        return info

    def close(self) -> pb.SessionInfo:
        """Ends the session on the server and returns its final state."""
        resp = self.client._call("CloseSession", pb.CloseSessionRequest(session_id=self.id))
        self.closed = True
        return resp.session
