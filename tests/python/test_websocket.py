"""fare's websocket front end against a client written here from LingBot-VA's protocol.

The client replays LingBot-VA's RoboTwin evaluation loop (``eval_polict_client_openpi.py``):
reset; infer with the first observation; execute the chunk, skipping latent frame 0 of the
first chunk only, capturing a keyframe every 4 steps; ``compute_kv_cache`` with those
keyframes and the action array echoed as ``state``; infer again; and so on. msgpack-numpy is
written here too (bin keys, as openpi's ``msgpack_numpy.py``). The server is the real
``fare serve --ws-bind`` on the committed bench checkpoint.
"""

import threading
import time
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from conftest import REPO, WARM_TIMEOUT_S, start_server, stop_server

PROMPT = "pick up the red block and place it on the green pad"
CAMS = ["cam_high", "cam_left_wrist", "cam_right_wrist"]
CHUNKS = 6


def pack_array(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"unsupported dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str,
                b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(x):
    return msgpack.packb(x, default=pack_array)


def unpackb(b):
    return msgpack.unpackb(b, object_hook=unpack_array)


def start_ws_server():
    return start_server(
        extra_args=["--ws-bind", "127.0.0.1:0", "--model-dir", str(REPO / "models/bench-v3")],
        pattern=r"websocket \(LingBot-VA protocol\) on ([0-9.]+:[0-9]+)")


def healthz(addr):
    try:
        with urllib.request.urlopen(f"http://{addr}/healthz", timeout=10) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode()


@pytest.fixture(scope="module")
def ws_server():
    proc, addr = start_ws_server()
    deadline = time.monotonic() + WARM_TIMEOUT_S
    status, _ = healthz(addr)
    while status != 200 and time.monotonic() < deadline:
        assert status == 503, status
        time.sleep(0.5)
        status, _ = healthz(addr)
    assert status == 200
    yield addr
    stop_server(proc)


def observation(rng, h=240, w=320):
    """One OBS as RoboTwin sends it: uint8 (H, W, 3) per camera, plus keys to ignore."""
    obs = {f"observation.images.{c}": rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in CAMS}
    obs["observation.state"] = rng.random(14).astype(np.float64)
    return obs


class Client:
    def __init__(self, addr):
        # A connection held across calls and closed by close(): websockets' direct
        # ("legacy") form of connect(), which does not warn that it wants a `with`.
        self.ws = connect(f"ws://{addr}/", compression=None, max_size=None, ping_interval=None,
                          legacy=True)
        self.metadata = unpackb(self.ws.recv())

    def infer(self, msg):
        self.ws.send(packb(msg))
        r = self.ws.recv()
        if isinstance(r, str):
            raise RuntimeError(f"server error: {r}")
        return unpackb(r)

    def close(self):
        self.ws.close()


def episode(addr, fare=None, progress=None, seed_images=0, robot_state=False):
    """LingBot-VA's evaluation loop for CHUNKS chunks; returns (reset reply, replies, frames).
    ``robot_state``: also send fare's ``robot_state`` extension (here the executed array)."""
    rng = np.random.default_rng(seed_images)
    c = Client(addr)
    reset = {"reset": True, "prompt": PROMPT}
    if fare is not None:
        reset["fare"] = fare
    ret = c.infer(reset)
    assert "server_timing" in ret and "infer_ms" in ret["server_timing"]
    first = True
    first_obs = observation(rng)
    replies, frames_seen = [], []
    for k in range(CHUNKS):
        r = c.infer({"obs": first_obs, "prompt": PROMPT, "video_guidance_scale": 5.0,
                     "action_guidance_scale": 1.0})
        action = r["action"]
        assert action.dtype == np.float32 and action.ndim == 3
        assert action.shape[0] == 16 and action.shape[2] == 16, action.shape
        assert np.isfinite(action).all()
        assert "infer_ms" in r["server_timing"]
        if k > 0:
            assert "prev_total_ms" in r["server_timing"]
        assert "fare" in r and "timing" in r
        frames_seen.append(action.shape[1])
        replies.append(r)
        key_frames = []
        start = 1 if first else 0
        for i in range(start, action.shape[1]):
            for j in range(action.shape[2]):
                _ = action[:, i, j]  # the robot executes it
                if (j + 1) % 4 == 0:
                    key_frames.append(observation(rng))
        first = False
        msg = {"obs": key_frames, "compute_kv_cache": True, "imagine": False, "state": action}
        if progress is not None:
            msg["client_progress"] = progress
        if robot_state:
            msg["robot_state"] = action
        kv = c.infer(msg)
        assert set(kv) == {"server_timing"}, kv
    c.close()
    return ret, replies, frames_seen


def test_metadata_and_the_evaluation_loop(ws_server):
    c = Client(ws_server)
    md = c.metadata
    assert md["server"] == "fare" and md["one_session_per_connection"] is True
    assert [x["key"] for x in md["cameras"]] == [f"observation.images.{n}" for n in CAMS]
    assert md["action_frame"] == "absolute"  # the bench model; LingBot-VA: offset_from_initial_pose
    c.close()
    ret, replies, frames = episode(ws_server)
    assert isinstance(ret["seed"], int) and ret["session_id"]
    # Chunk 0: frame 0 is the pinned frame (the client skips it); FaRe never committed a
    # revision without a progress signal, so every later chunk has F = 2.
    assert frames == [2] * CHUNKS, frames
    assert [r["chunk_index"] for r in replies] == list(range(CHUNKS))
    assert replies[0]["pinned_steps"] == 16


def test_same_prompt_same_actions_concurrently(ws_server):
    out = [None, None]

    def run(i):
        out[i] = episode(ws_server)

    threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    (ra, a, _), (rb, b, _) = out
    assert ra["seed"] == rb["seed"]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["action"], y["action"])


def test_a_committed_revision_returns_one_frame(ws_server):
    # Recovery at every step (no trigger), committed without verification (Prefix where an
    # anchor exists, else Reset), any motion admissible; zero progress from the client.
    fare = {"trigger": False, "verification": False, "tau_g": 10.0, "tau_a": 0.0}
    _, replies, frames = episode(ws_server, fare=fare, progress=0.0)
    # `fare` is the step's decision: fare-controller's record under `record` (absent on a
    # step the controller did not run), its committed revision tagged by `kind`.
    chosen = [(r["fare"]["record"] or {}).get("choice", {}).get("kind") for r in replies[1:]]
    assert any(c in ("prefix", "reset") for c in chosen), chosen
    # After a committed Prefix/Reset the chunk is pinned and its pinned frame left out.
    for r, f in zip(replies[1:], frames[1:]):
        if r["pinned_steps"]:
            assert f == 1 and r["action"].shape == (16, 1, 16)
    assert 1 in frames[1:], frames


def expect_error(c, payload, raw=False):
    c.ws.send(payload if raw else packb(payload))
    msg = c.ws.recv()
    assert isinstance(msg, str), msg
    with pytest.raises(ConnectionClosed) as e:
        c.ws.recv()
    assert e.value.rcvd is not None and e.value.rcvd.code == 1011
    return msg


def test_bad_frames_get_a_message_and_close_1011(ws_server):
    rng = np.random.default_rng(5)
    good = {}

    def good_episode():
        good["r"] = episode(ws_server, seed_images=9)

    t = threading.Thread(target=good_episode)
    t.start()
    cases = []
    c = Client(ws_server)
    cases.append(expect_error(c, b"\xc1\x00", raw=True))
    c = Client(ws_server)
    cases.append(expect_error(c, {"obs": observation(rng)}))  # infer before reset
    c = Client(ws_server)
    c.infer({"reset": True, "prompt": PROMPT})
    obs = observation(rng)
    obs["observation.images.cam_high"] = np.zeros((0, 0, 3), np.uint8)
    cases.append(expect_error(c, {"obs": obs}))
    c = Client(ws_server)
    c.infer({"reset": True, "prompt": PROMPT})
    c.infer({"obs": observation(rng)})
    cases.append(expect_error(c, {"obs": [observation(rng)] * 8, "compute_kv_cache": True,
                                  "state": np.zeros((16, 3), np.float32)}))
    c = Client(ws_server)
    cases.append(expect_error(c, {"reset": True}))  # no prompt
    c = Client(ws_server)
    c.infer({"reset": True, "prompt": PROMPT})
    obs = observation(rng)
    del obs["observation.images.cam_left_wrist"]
    cases.append(expect_error(c, {"obs": obs}))
    c = Client(ws_server)
    c.infer({"reset": True, "prompt": PROMPT})
    complex_array = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<c8", b"shape": [1]}
    cases.append(expect_error(c, msgpack.packb({"obs": complex_array}), raw=True))
    # An oversized frame: over websocket.max_message_bytes (32 MiB).
    c = Client(ws_server)
    try:
        c.ws.send(packb({"reset": True, "prompt": "x" * (33 << 20)}))
        closed = c.ws.recv(timeout=60)
        assert isinstance(closed, str), closed
        cases.append(closed)
    except ConnectionClosed as e:
        cases.append(f"closed {e.rcvd.code if e.rcvd else None}")
    t.join()
    for msg in cases[:-1]:
        assert "Traceback" not in msg and len(msg) < 2000, msg
    assert "message" in cases[0], cases[0]
    assert "reset" in cases[1], cases[1]
    assert "0x0" in cases[2] and "cam_high" in cases[2], cases[2]
    assert "state" in cases[3], cases[3]
    assert "prompt" in cases[4], cases[4]
    assert "cam_left_wrist" in cases[5], cases[5]
    assert "dtype" in cases[6] and "<c8" in cases[6], cases[6]
    assert "too large" in cases[7] or "1009" in cases[7] or "1011" in cases[7], cases[7]
    # The other connection's episode ran through.
    _, replies, frames = good["r"]
    assert len(replies) == CHUNKS and frames[0] == 2


def test_robot_state_is_taken_and_checked(ws_server):
    _, replies, _ = episode(ws_server, robot_state=True)
    assert len(replies) == CHUNKS
    rng = np.random.default_rng(3)
    c = Client(ws_server)
    c.infer({"reset": True, "prompt": PROMPT})
    action = c.infer({"obs": observation(rng)})["action"]
    msg = expect_error(c, {"obs": [observation(rng)] * 4, "compute_kv_cache": True,
                           "state": action, "robot_state": np.zeros((16, 3), np.float32)})
    assert "robot_state: must be [16, F, 16]" in msg, msg


def test_healthz(ws_server):
    assert healthz(ws_server) == (200, "OK\n")
