"""Checks of the installed fare-client package that need no server: it is the installed
copy, its committed stubs match the proto, its PNGs decode exactly, and bad arguments fail
with a ValueError that names them before anything is sent."""

import os
import subprocess
import sys
import zlib
from io import BytesIO
from pathlib import Path

import fare_client
import grpc
import numpy as np
import pytest
from conftest import CLIENT_DIR
from fare_client import FareClient, FareError, Session, fare_overrides
from fare_client import fare_pb2 as pb

STUBS = ("fare_pb2.py", "fare_pb2.pyi", "fare_pb2_grpc.py")


def test_package_is_the_installed_one():
    installed = Path(fare_client.__file__).parent
    assert "site-packages" in installed.parts, installed
    for name in STUBS + ("_client.py", "_png.py", "py.typed"):
        assert (installed / name).read_bytes() == (CLIENT_DIR / "src/fare_client" / name).read_bytes(), name


def test_committed_stubs_match_the_proto(tmp_path):
    """Fails when proto/fare/v1/fare.proto changed without clients/python/generate.sh."""
    subprocess.run([str(CLIENT_DIR / "generate.sh"), str(tmp_path)], check=True,
                   env={**os.environ, "PYTHON": sys.executable}, stdout=subprocess.DEVNULL)
    for name in STUBS:
        assert (tmp_path / name).read_bytes() == (CLIENT_DIR / "src/fare_client" / name).read_bytes(), (
            f"{name} is stale: run clients/python/generate.sh and commit")


def test_stubs_are_built_in():
    assert hasattr(fare_client.fare_pb2_grpc, "WorldActionServiceStub")
    methods = pb.DESCRIPTOR.services_by_name["WorldActionService"].methods_by_name
    assert {"GetServerInfo", "CreateSession", "StreamSession", "Step", "GetSession",
            "CloseSession"} <= set(methods)
    assert pb.DESCRIPTOR.name == "fare/v1/fare.proto"


@pytest.mark.parametrize("shape", [(1, 1, 3), (7, 5, 3), (128, 160, 3), (256, 320, 3)])
def test_png_decodes_to_the_same_pixels(shape):
    from PIL import Image

    rng = np.random.default_rng(sum(shape))
    view = rng.integers(0, 256, size=shape, dtype=np.uint8)
    for level in (0, 1, 9):
        data = fare_client.encode_png(view, level)
        img = Image.open(BytesIO(data))
        assert (img.format, img.mode, img.size) == ("PNG", "RGB", (shape[1], shape[0]))
        assert np.array_equal(np.asarray(img), view)


def test_png_of_a_strided_view_encodes_its_pixels():
    from PIL import Image

    big = np.arange(20 * 30 * 3, dtype=np.uint32).astype(np.uint8).reshape(20, 30, 3)
    view = big[::2, 1::3]  # not contiguous
    assert np.array_equal(np.asarray(Image.open(BytesIO(fare_client.encode_png(view)))), view)


def test_png_uses_the_sub_filter_and_compresses_flat_views():
    flat = np.full((256, 320, 3), 77, np.uint8)
    data = fare_client.encode_png(flat)
    assert len(data) < 2000  # 245 760 raw bytes
    idat = data[data.index(b"IDAT") + 4:data.index(b"IEND") - 8]
    raw = zlib.decompress(idat)
    assert len(raw) == 256 * (1 + 320 * 3) and raw[0] == 1


@pytest.mark.parametrize("view, what", [
    (np.zeros((4, 4, 3), np.float32), "dtype=float32"),
    (np.zeros((4, 4), np.uint8), "shape=(4, 4)"),
    (np.zeros((4, 4, 4), np.uint8), "shape=(4, 4, 4)"),
    (np.zeros((0, 4, 3), np.uint8), "shape=(0, 4, 3)"),
])
def test_a_bad_view_is_refused_naming_it(view, what):
    session = Session(FareClient("127.0.0.1:1"), pb.SessionInfo(session_id="s", next_keyframes=1))
    ok = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError) as e:
        session.step([[ok, view]], None)
    assert str(e.value).startswith("keyframes[0][1]: expected an HxWx3 uint8 array") and what in str(e.value)


def test_bad_step_arguments_are_refused_before_sending():
    # Port 1: nothing listens; a request that got that far would fail with UNAVAILABLE.
    session = Session(FareClient("127.0.0.1:1", reconnect_timeout_s=0), pb.SessionInfo(session_id="s"))
    view = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError, match=r"^keyframes: expected a list of instants.*wrap one instant"):
        session.step([view, view], None)
    with pytest.raises(ValueError, match=r"^executed_actions: expected a float array \[steps, channels\]"):
        session.step([[view]], np.zeros(16))
    with pytest.raises(ValueError, match=r"^capture_times: 1 times for 2 keyframes"):
        session.step([[view], [view]], np.zeros((2, 2)), capture_times=[0.0])
    with pytest.raises(FareError) as e:
        session.step([[view]], None)
    assert e.value.code == grpc.StatusCode.UNAVAILABLE and e.value.method == "Step"
    assert session.next_chunk_index == 0


def test_fare_overrides_map_onto_the_proto():
    s, enabled = fare_overrides({
        "trigger": False, "epsilon_p": 0.05, "n_s": 3, "hypotheses": ["continue", "RESET"],
        "counter_policy": "keep", "displacement": "max-excursion",
        "gripper": "GRIPPER_MEASURE_NET", "peak_policy": pb.PEAK_POLICY_KEEP, "enabled": True})
    assert enabled is True
    assert s.HasField("trigger") and s.trigger is False and not s.HasField("prefix")
    assert abs(s.epsilon_p - 0.05) < 1e-7 and s.n_s == 3
    assert list(s.hypotheses) == [pb.HYPOTHESIS_CONTINUE, pb.HYPOTHESIS_RESET]
    assert s.counter_policy == pb.COUNTER_POLICY_KEEP
    assert s.displacement == pb.DISPLACEMENT_MEASURE_MAX_EXCURSION
    assert s.gripper == pb.GRIPPER_MEASURE_NET and s.peak_policy == pb.PEAK_POLICY_KEEP
    assert fare_overrides({}) == (pb.FareSettings(), None)


@pytest.mark.parametrize("overrides, message", [
    ({"epsilon": 0.1}, r"^fare\['epsilon'\]: unknown FaRe setting \(known: enabled, trigger,"),
    ({"n_s": -1}, r"^fare\['n_s'\]: .*out of range"),
    ({"n_s": 1.5}, r"^fare\['n_s'\]: expected an integer"),
    ({"trigger": 1}, r"^fare\['trigger'\]: expected a bool"),
    ({"epsilon_p": "0.1"}, r"^fare\['epsilon_p'\]: expected a number"),
    ({"counter_policy": "sometimes"}, r"^fare\['counter_policy'\]: unknown value 'sometimes' \(one of: reset, keep\)"),
    ({"hypotheses": "continue"}, r"^fare\['hypotheses'\]: expected a list"),
    ({"hypotheses": ["continue", "undo"]}, r"^fare\['hypotheses'\]\[1\]: unknown value 'undo'"),
    ({"enabled": "yes"}, r"^fare\['enabled'\]: expected a bool"),
])
def test_bad_fare_overrides_name_the_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        fare_overrides(overrides)


def test_fare_error_names_the_field():
    e = FareError("Step", grpc.StatusCode.INVALID_ARGUMENT,
                  "observation.keyframes[0].views[1].height: expected 128, got 100")
    assert e.field == "observation.keyframes[0].views[1].height"
    assert str(e) == "Step: INVALID_ARGUMENT: observation.keyframes[0].views[1].height: expected 128, got 100"
    assert FareError("Step", grpc.StatusCode.INVALID_ARGUMENT, "bad request: no").field is None
    assert FareError("Step", grpc.StatusCode.NOT_FOUND, "session_id: x").field is None


def test_views_by_camera_name_follow_the_camera_order():
    from PIL import Image

    client = FareClient("127.0.0.1:1")
    client._info = pb.ServerInfo(cameras=[pb.CameraInfo(name="top", height=4, width=6),
                                          pb.CameraInfo(name="wrist", height=2, width=3)])
    top, wrist = np.full((4, 6, 3), 9, np.uint8), np.full((2, 3, 3), 200, np.uint8)
    kf = client._keyframe({"wrist": wrist, "top": top}, "goal", 1.5)
    assert [(v.height, v.width, v.encoding) for v in kf.views] == [(4, 6, pb.IMAGE_ENCODING_PNG),
                                                                  (2, 3, pb.IMAGE_ENCODING_PNG)]
    assert np.array_equal(np.asarray(Image.open(BytesIO(kf.views[1].data))), wrist)
    assert kf.capture_time_s == 1.5
    with pytest.raises(ValueError, match=r"^goal: no view for camera 'wrist'"):
        client._keyframe({"top": top}, "goal", 0.0)
    with pytest.raises(ValueError, match=r"^goal: unknown camera 'side' \(cameras: top, wrist\)"):
        client._keyframe({"top": top, "wrist": wrist, "side": top}, "goal", 0.0)
    stacked = client._keyframe(np.stack([top, top]), "keyframes[0]", 0.0)
    assert len(stacked.views) == 2
