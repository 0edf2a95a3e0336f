"""The fare-client package against a real `fare serve` (see conftest.py): server info, the
typed session API over Step, the raw stubs over StreamSession, field-named errors, API keys,
and resuming after a new channel or a dropped connection."""

import contextlib
import queue
import socket
import threading
import time

import grpc
import numpy as np
import pytest
from conftest import CLIENT_DIR, start_server, stop_server
from episode import SyntheticRobot, run_episode
from fare_client import FareClient, FareError, StepResult, fare_pb2_grpc
from fare_client import fare_pb2 as pb

SEED = 3
CHUNKS = 4


@pytest.fixture
def client(server):
    with FareClient(server) as c:
        yield c


@pytest.fixture(scope="session")
def reference(serving):
    """An episode of CHUNKS chunks with seed SEED through the typed API: what every other
    episode with that seed and the same synthetic robot must reproduce."""
    with FareClient(serving) as c:
        return run_episode(c, CHUNKS, seed=SEED)


def drive(session, robot, last, n):
    """Runs n more chunks after the StepResult `last`; returns their results."""
    out = []
    for _ in range(n):
        keyframes, times, executed = robot.execute(last.actions, last.next_keyframes)
        last = session.step(keyframes, executed, capture_times=times)
        out.append(last)
    return out


def assert_same_chunks(got, want):
    assert [r.chunk_index for r in got] == [r.chunk_index for r in want]
    for g, w in zip(got, want):
        assert np.array_equal(g.actions, w.actions), f"chunk {g.chunk_index} differs"


def test_server_info(client):
    info = client.server_info()
    assert [c.name for c in info.cameras] == ["cam_high", "cam_left_wrist", "cam_right_wrist"]
    assert (info.cameras[0].height, info.cameras[0].width) == (256, 320)
    assert info.chunk.actions_per_chunk == 32
    assert (info.chunk.keyframes_per_chunk, info.chunk.keyframes_after_pinned_chunk) == (8, 4)
    assert info.chunk.pinned_action_steps == 16
    assert len(info.action_layout.channels) == 16
    assert abs(info.fare.settings.epsilon_p - 0.03) < 1e-6
    assert info.model.source == "preset:small" and info.model.layers == 4
    assert not info.auth_required


def test_invalid_request_names_the_field(client):
    # The raw stubs raise grpc.RpcError ...
    with pytest.raises(grpc.RpcError) as e:
        client.stub.Step(pb.StepRequest(session_id="", observation=pb.Observation()))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert e.value.details() == "session_id: must not be empty"
    # ... the typed API a FareError with the code, the message and the field.
    with pytest.raises(FareError) as e:
        client.resume("")
    assert (e.value.method, e.value.code) == ("GetSession", grpc.StatusCode.INVALID_ARGUMENT)
    assert e.value.details == "session_id: must not be empty" and e.value.field == "session_id"
    with pytest.raises(FareError) as e:
        client.resume("no-such-session")
    assert e.value.code == grpc.StatusCode.NOT_FOUND and "no-such-session" in e.value.details


def test_steps_an_episode(reference):
    rs = reference
    assert all(isinstance(r, StepResult) for r in rs)
    assert [r.chunk_index for r in rs] == list(range(CHUNKS))
    # Chunk 0 is pinned on the initial frame: its pinned latent frame's 16 steps are left out.
    assert (rs[0].pinned_steps, rs[0].actions.shape) == (16, (16, 16))
    assert (rs[0].next_keyframes, rs[0].next_action_steps) == (4, 16)
    for k, r in enumerate(rs):
        if k > 0:
            assert (r.pinned_steps, r.actions.shape, r.next_keyframes) == (0, (32, 16), 8)
        assert r.actions.dtype == np.float32 and np.all(np.abs(r.actions) < 1e6)
        assert r.next_action_steps == r.actions.shape[0]
        assert r.timing.total_ms > 0 and r.timing.total_ms >= r.timing.model_ms
        assert r.cache_chunks == k + 1 and r.cache_bytes > 0
        assert r.decision["step"] == k and isinstance(r.decision["step"], int)
        assert r.decision["choice"] == "HYPOTHESIS_CONTINUE"
        assert (r.replayed, r.attempts) == (False, 1)
    assert rs[0].decision["skip_reasons"] == ["SKIP_REASON_FIRST_OBSERVATION"]
    assert rs[0].decision["triggered"] is False


def stream_episode(client, chunks, seed):
    """The same episode over StreamSession with the package's raw stubs (one stream, the
    requests fed from a queue as the responses come)."""
    info = client.server_info()
    robot = SyntheticRobot(info.cameras, seed)
    rgb8 = lambda views: pb.Keyframe(views=[
        pb.Image(width=v.shape[1], height=v.shape[0], encoding=pb.IMAGE_ENCODING_RGB8, data=v.tobytes())
        for v in views])
    session = client.stub.CreateSession(pb.CreateSessionRequest(instruction="lift the cup", seed=seed))
    requests: queue.Queue = queue.Queue()
    requests.put(pb.StreamSessionRequest(session_id=session.session_id, observation=pb.Observation(
        keyframes=[rgb8(robot.capture())], expected_chunk_index=0)))
    responses = []
    stream = client.stub.StreamSession(iter(requests.get, None))
    try:
        for k, resp in enumerate(stream):
            assert resp.chunk_index == k
            responses.append(resp)
            if k + 1 == chunks:
                break
            actions = np.asarray(resp.actions.data, np.float32).reshape(resp.actions.steps, resp.actions.channels)
            keyframes, times, executed = robot.execute(actions, resp.next_keyframes)
            kfs = [rgb8(v) for v in keyframes]
            for kf, t in zip(kfs, times):
                kf.capture_time_s = t
            requests.put(pb.StreamSessionRequest(observation=pb.Observation(
                keyframes=kfs, expected_chunk_index=k + 1, executed_actions=pb.ActionChunk(
                    data=executed.ravel().tolist(), steps=executed.shape[0], channels=executed.shape[1]))))
    finally:
        requests.put(None)
    client.stub.CloseSession(pb.CloseSessionRequest(session_id=session.session_id))
    return responses


def test_streamed_episode_matches_the_stepped_one(serving, reference):
    """StreamSession with raw RGB8 views gives what Step with PNG views gave: same seed,
    same inputs, same actions (the PNGs decode to the same pixels)."""
    with FareClient(serving) as c:
        streamed = stream_episode(c, CHUNKS, SEED)
    assert [(r.pinned_steps, r.actions.steps, r.next_keyframes) for r in streamed] == [
        (16, 16, 4)] + [(0, 32, 8)] * (CHUNKS - 1)
    for k, (s, r) in enumerate(zip(streamed, reference)):
        assert s.actions.channels == 16 and len(s.actions.data) == s.actions.steps * 16
        assert s.cache_chunks == k + 1 and s.decision.step == k and s.timing.total_ms > 0
        assert np.array_equal(np.asarray(s.actions.data, np.float32), r.actions.ravel())
    assert list(streamed[0].decision.skip_reasons) == [pb.SKIP_REASON_FIRST_OBSERVATION]


def test_example_script_runs(serving):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, str(CLIENT_DIR / "examples/episode.py"), "--server", serving,
                          "--chunks", "2", "--seed", str(SEED)], check=True, capture_output=True,
                         text=True, timeout=600).stdout.splitlines()
    assert out[0].startswith("chunk 0: 16x16 actions (16 pinned steps left out), ")
    assert out[1].startswith("chunk 1: 32x16 actions (0 pinned steps left out), ")
    assert out[1].endswith("triggered=False, choice=HYPOTHESIS_CONTINUE") and len(out) == 2


def test_goal_and_fare_overrides_reach_the_session(serving):
    with FareClient(serving) as c:
        cams = c.cameras()
        goal = {cam.name: np.full((cam.height, cam.width, 3), 200, np.uint8) for cam in reversed(cams)}
        with c.session("stack the cups", 11, goal=goal, fare={
                "epsilon_p": 0.05, "hypotheses": ["continue", "reset"], "counter_policy": "keep"}) as s:
            assert s.info.has_goal and s.info.seed == 11 and s.info.instruction == "stack the cups"
            assert abs(s.info.fare.settings.epsilon_p - 0.05) < 1e-6
            assert list(s.info.fare.settings.hypotheses) == [pb.HYPOTHESIS_CONTINUE, pb.HYPOTHESIS_RESET]
            assert s.info.fare.settings.counter_policy == pb.COUNTER_POLICY_KEEP
            assert s.info.fare.enabled and s.next_chunk_index == 0 and s.next_keyframes == 1
            sid = s.id
        # The context manager closed it.
        with pytest.raises(FareError) as e:
            c.get_session(sid)
        assert e.value.code == grpc.StatusCode.NOT_FOUND
        with c.session("lift", 1, fare={"enabled": False}) as s:
            assert not s.info.fare.enabled and not s.info.has_goal
            final = s.close()
            assert final.session_id == s.id and s.closed
        # The server's own check names the field; nothing is created.
        with pytest.raises(FareError) as e:
            c.session("lift", 1, fare={"hypotheses": ["reset"]})
        assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT and e.value.field == "fare.hypotheses"
        with pytest.raises(ValueError, match=r"^goal: no view for camera 'cam_high'"):
            c.session("lift", 1, goal={"cam_left_wrist": goal["cam_left_wrist"]})


def test_a_wrong_view_size_names_the_field_and_changes_nothing(serving):
    with FareClient(serving) as c:
        cams = c.cameras()
        views = [np.zeros((cam.height, cam.width, 3), np.uint8) for cam in cams]
        with c.session("lift", 5) as s:
            bad = list(views)
            bad[1] = np.zeros((cams[1].height - 1, cams[1].width, 3), np.uint8)
            with pytest.raises(FareError) as e:
                s.step([bad], None)
            assert e.value.code == grpc.StatusCode.INVALID_ARGUMENT
            assert e.value.field == "observation.keyframes[0].views[1].height", e.value.details
            assert s.refresh().next_chunk_index == 0 and s.next_chunk_index == 0
            # Actions on the initial frame are refused by the server, naming them.
            with pytest.raises(FareError) as e:
                s.step([views], np.zeros((16, 16)))
            assert e.value.field == "observation.executed_actions", e.value.details
            r = s.step([views], None)
            assert r.chunk_index == 0 and s.next_chunk_index == 1
            # The measured robot state must have the executed actions' shape.
            keyframes = [views] * r.next_keyframes
            executed = r.actions
            with pytest.raises(FareError) as e:
                s.step(keyframes, executed, robot_state=executed[:-1])
            assert e.value.field == "observation.robot_state.steps", e.value.details
            assert s.refresh().next_chunk_index == 1
            with pytest.raises(ValueError, match=r"^robot_state: expected a float array"):
                s.step(keyframes, executed, robot_state=executed[0])
            assert s.step(keyframes, executed, robot_state=executed).chunk_index == 1


def test_api_key_is_sent_as_bearer():
    proc, addr = start_server({"FARE_API_KEY": "s3cret-key"})
    try:
        with FareClient(addr) as c, pytest.raises(FareError) as e:
            c.server_info()
        assert e.value.code == grpc.StatusCode.UNAUTHENTICATED and "authorization: Bearer" in e.value.details
        with FareClient(addr, api_key="wrong") as c, pytest.raises(FareError) as e:
            c.server_info()
        assert e.value.code == grpc.StatusCode.UNAUTHENTICATED
        with FareClient(addr, api_key="s3cret-key") as c:
            assert c.server_info().auth_required
    finally:
        stop_server(proc)


def test_resume_on_a_new_channel(serving, reference):
    """Half an episode, then the channel is closed and replaced, and a second client picks the
    session up from GetSession: the rest is what an uninterrupted episode gives."""
    c = FareClient(serving)
    robot = SyntheticRobot(c.cameras(), SEED)
    s = c.session("lift the cup", SEED)
    first = [s.step([robot.capture()], None)]
    first += drive(s, robot, first[0], 1)
    old = c.channel
    c.reconnect()
    with pytest.raises(ValueError):  # the old channel is really closed
        fare_pb2_grpc.WorldActionServiceStub(old).GetServerInfo(pb.GetServerInfoRequest())
    assert c.channel is not old
    c.close()
    with FareClient(serving) as c2:
        s2 = c2.resume(s.id)
        assert (s2.next_chunk_index, s2.next_keyframes, s2.next_action_steps) == (2, 8, 32)
        rest = drive(s2, robot, first[-1], 1)
        # The first Session object still expects chunk 2: refused, changing nothing.
        s.client = c2
        keyframes, _, executed = robot.execute(rest[-1].actions, rest[-1].next_keyframes)
        with pytest.raises(FareError) as e:
            s.step(keyframes, executed)
        assert e.value.code == grpc.StatusCode.FAILED_PRECONDITION and "expected_chunk_index is 2" in e.value.details
        assert s2.refresh().next_chunk_index == 3
        s2.close()
    assert_same_chunks(first + rest, reference[:3])


class Proxy:
    """A TCP proxy in front of the server whose connections the test can cut.

    hold(): from now on, what the server sends on the open connections is swallowed (the
    client sees nothing, as on a dead link). drop(): closes every open connection.
    refuse(n): closes new connections at once until `n` were refused, then accepts again."""

    def __init__(self, upstream):
        host, port = upstream.rsplit(":", 1)
        self.upstream = (host, int(port))
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.addr = f"127.0.0.1:{self.sock.getsockname()[1]}"
        self.lock = threading.Lock()
        self.conns = []  # [client socket, server socket, hold flag]
        self.to_refuse = 0
        self.refused = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            with self.lock:
                if self.to_refuse > 0:
                    self.to_refuse -= 1
                    self.refused += 1
                    c.close()
                    continue
                u = socket.create_connection(self.upstream)
                conn = [c, u, False]
                self.conns.append(conn)
            threading.Thread(target=self._pump, args=(c, u, conn, False), daemon=True).start()
            threading.Thread(target=self._pump, args=(u, c, conn, True), daemon=True).start()

    def _pump(self, src, dst, conn, downstream):
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                break
            if not data:
                break
            if downstream and conn[2]:
                continue
            try:
                dst.sendall(data)
            except OSError:
                break
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def hold(self):
        with self.lock:
            for conn in self.conns:
                conn[2] = True

    def drop(self, refuse=0):
        with self.lock:
            self.to_refuse = refuse
            conns, self.conns = self.conns, []
        for c, u, _ in conns:
            for s in (c, u):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    def close(self):
        self.sock.close()
        self.drop()


def in_thread(fn):
    """Runs fn() in a thread; returns a function that waits for its result (or exception)."""
    box = {}

    def run():
        try:
            box["ok"] = fn()
        except BaseException as e:  # noqa: BLE001 - handed to the test
            box["err"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()

    def wait(timeout=900):
        t.join(timeout)
        assert not t.is_alive(), "step did not return"
        if "err" in box:
            raise box["err"]
        return box["ok"]

    return wait


def wait_until(pred, timeout=900, what="condition"):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


@contextlib.contextmanager
def episode_through_a_proxy(serving):
    """A client of ``serving`` through a ``Proxy`` and a session of its SyntheticRobot with
    chunk 0 stepped: yields ``(proxy, session, robot, [chunk 0's result])``."""
    proxy = Proxy(serving)
    try:
        with FareClient(proxy.addr) as c:
            robot = SyntheticRobot(c.cameras(), SEED)
            with c.session("lift the cup", SEED) as s:
                yield proxy, s, robot, [s.step([robot.capture()], None)]
    finally:
        proxy.close()


def test_step_retries_after_the_connection_drops_before_the_request(serving, reference):
    """The connection is gone and the next two connection attempts are refused: the step
    fails with UNAVAILABLE, reconnects, sends the same observation, and the episode goes on
    exactly as an uninterrupted one."""
    with episode_through_a_proxy(serving) as (proxy, s, robot, got):
        proxy.drop(refuse=2)
        got += drive(s, robot, got[0], 1)
        assert proxy.refused == 2
        assert got[1].attempts >= 2 and not got[1].replayed
        assert s.refresh().next_chunk_index == 2
    assert_same_chunks(got, reference[:2])


def lose_the_response_of_chunk_1(serving, check):
    """Chunk 0 goes through a proxy; then the link goes dead while chunk 1 is stepped, the
    server commits chunk 1 (GetSession on a direct channel shows it), and the connection
    drops. The step reconnects and sends the same observation with the same
    expected_chunk_index. ``check(session, robot, got, wait)`` judges the outcome."""
    direct = FareClient(serving)
    try:
        with episode_through_a_proxy(serving) as (proxy, s, robot, got):
            proxy.hold()
            keyframes, times, executed = robot.execute(got[-1].actions, got[-1].next_keyframes)
            wait = in_thread(lambda: s.step(keyframes, executed, capture_times=times))
            wait_until(lambda: direct.get_session(s.id).next_chunk_index == 2, what="chunk 1's commit")
            proxy.drop()
            check(s, robot, got, wait)
    finally:
        direct.close()


def test_a_response_lost_after_the_commit_is_replayed(serving, reference):
    """A server that keeps its last response answers the retry with chunk 1, marked as a
    replay, and the episode goes on as an uninterrupted one."""

    def check(s, robot, got, wait):
        r = wait()
        assert (r.chunk_index, r.replayed) == (1, True) and r.attempts >= 2
        got.append(r)
        got += drive(s, robot, r, 1)
        assert [x.replayed for x in got] == [False, True, False]
        assert_same_chunks(got, reference[:3])

    lose_the_response_of_chunk_1(serving, check)
