"""export --format mcap, read back with the `mcap` reader: protobuf messages decoded through the
file's own schemas (FileDescriptorSets, google.protobuf), JSON ones through json; every message
compared with the store."""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("foxglove")
pytest.importorskip("mcap")
pytest.importorskip("google.protobuf")

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402
from mcap.decoder import DecoderFactory  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from geohat_data.cli import main  # noqa: E402
from geohat_data.export import ExportError, export_store  # noqa: E402
from geohat_data.pose import (  # noqa: E402
    matrix_to_quat,  # noqa: E402
    quat_normalize,
    quat_to_matrix,
)
from geohat_data.splits import val_mask  # noqa: E402
from geohat_data.store.reader import open_store  # noqa: E402
from tests.helpers.small_store import LENGTHS, small_store  # noqa: E402

GAP_NS = 1_000_000_000  # the default gap between episodes


class Decoders(DecoderFactory):
    """protobuf from the schema record's FileDescriptorSet; json as json."""

    def decoder_for(self, message_encoding: str, schema: Any):
        if message_encoding == "json":
            return lambda data: json.loads(data)
        if message_encoding != "protobuf" or schema is None or schema.encoding != "protobuf":
            return None
        files = {f.name: f for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file}
        pool, added = descriptor_pool.DescriptorPool(), set()

        def add(name: str) -> None:  # dependencies first
            if name not in added:
                for dep in files[name].dependency:
                    add(dep)
                pool.Add(files[name])
                added.add(name)

        for name in files:
            add(name)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        return cls.FromString


def read_mcap(path: Path) -> tuple[Any, dict[str, list[tuple[int, int, Any]]], dict, Any]:
    """(summary, topic -> [(log_time, publish_time, decoded)], metadata, header)."""
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[Decoders()])
        summary = reader.get_summary()
        header = reader.get_header()
        by_topic: dict[str, list[tuple[int, int, Any]]] = defaultdict(list)
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            by_topic[channel.topic].append((message.log_time, message.publish_time, decoded))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return summary, dict(by_topic), metadata, header


def expected_times_ns(lengths: list[int], hz: float) -> list[list[int]]:
    """Step t of the k-th exported episode at sum(previous lengths) / hz + k gaps + t / hz."""
    out, done = [], 0
    for k, n in enumerate(lengths):
        out.append([round((done + t) * 1e9 / hz) + k * GAP_NS for t in range(n)])
        done += n
    return out


def stamp_ns(msg: Any) -> int:
    return msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos


def decode_cloud(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float32 xyz and (N, 4) uint8 rgba from the message's own field table."""
    kinds = {"FLOAT32": "<f4", "UINT8": "u1"}
    fields = {f.name: (f.offset, kinds[type(f).NumericType.Name(f.type)]) for f in msg.fields}
    dtype = np.dtype(
        {
            "names": list(fields),
            "formats": [k for _, k in fields.values()],
            "offsets": [o for o, _ in fields.values()],
            "itemsize": msg.point_stride,
        }
    )
    pts = np.frombuffer(msg.data, dtype=dtype)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], -1)
    rgba = np.stack([pts["red"], pts["green"], pts["blue"], pts["alpha"]], -1)
    return xyz, rgba


def random_poses(n: int, seed: int) -> np.ndarray:
    """(n, 4, 4) float32 camera-to-base transforms; the first ones rotate by pi about an axis
    (the quaternion's w is 0 there: the branches of matrix_to_quat that do not divide by w)."""
    rng = np.random.default_rng(seed)
    q = quat_normalize(rng.normal(size=(n, 4)))
    q[0], q[1], q[2] = [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]
    t = np.eye(4)[None].repeat(n, 0)
    t[:, :3, :3] = quat_to_matrix(q)
    t[:, :3, 3] = rng.uniform(-1, 1, size=(n, 3))
    return t.astype(np.float32)


@pytest.fixture(scope="module")
def plain_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return small_store(tmp_path_factory.mktemp("mcap") / "s.zarr")


@pytest.fixture(scope="module")
def posed_store(plain_store: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small store's episodes with data/<cam>/cam_pose_wrt_base for both cameras, written
    through the store writer."""
    from geohat_data.store.reader import open_store
    from geohat_data.store.writer import EpisodeWriter

    src = open_store(plain_store)
    path = tmp_path_factory.mktemp("mcap_posed") / "s.zarr"
    steps = sum(LENGTHS)
    poses = {cam: random_poses(steps, i) for i, cam in enumerate(("head", "wrist"))}
    cams = {
        c: {k: v for k, v in i.items() if k in ("height", "width")}
        for c, i in src.attrs["cameras"].items()
    }
    with EpisodeWriter(
        path, embodiment=src.embodiment, cameras=cams, task="t", source="sim", camera_poses=True
    ) as w:
        for i in range(src.num_episodes):
            ep, sl = src.load_episode(i), src.episode_slice(i)
            for cam, pose in poses.items():
                ep.cameras[cam].cam_pose_wrt_base = pose[sl]
            w.append(ep)
    return path


@pytest.fixture(scope="module")
def exported(posed_store: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("mcap_out") / "all.mcap"
    report = export_store(posed_store, "mcap", out, progress=False)
    return report, read_mcap(out)


def test_matrix_to_quat_inverts_quat_to_matrix() -> None:
    q = quat_normalize(np.random.default_rng(0).normal(size=(200, 4)))
    q[:3] = [[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    back = matrix_to_quat(quat_to_matrix(q))
    q = np.where(q[:, :1] < 0, -q, q)
    np.testing.assert_allclose(back, q, atol=1e-12)


def test_channels_counts_and_clock(exported, posed_store: Path) -> None:
    report, (summary, topics, metadata, header) = exported
    store = open_store(posed_store)
    cams = ["head", "wrist"]
    per_step = [f"/{c}/{k}" for c in cams for k in ("image_raw", "camera_info", "points")]
    per_step += ["/tf", "/joint_states", "/geohat/state", "/geohat/action"]
    schemas = {s.id: (s.name, s.encoding) for s in summary.schemas.values()}
    channels = {
        c.topic: (c.message_encoding, schemas[c.schema_id]) for c in summary.channels.values()
    }
    assert channels == {
        **{f"/{c}/image_raw": ("protobuf", ("foxglove.RawImage", "protobuf")) for c in cams},
        **{
            f"/{c}/camera_info": ("protobuf", ("foxglove.CameraCalibration", "protobuf"))
            for c in cams
        },
        **{f"/{c}/points": ("protobuf", ("foxglove.PointCloud", "protobuf")) for c in cams},
        "/tf": ("protobuf", ("foxglove.FrameTransforms", "protobuf")),
        "/joint_states": ("protobuf", ("foxglove.JointStates", "protobuf")),
        "/geohat/state": ("json", ("geohat.State", "jsonschema")),
        "/geohat/action": ("json", ("geohat.Action", "jsonschema")),
        "/geohat/episode": ("json", ("geohat.Episode", "jsonschema")),
    }
    steps = sum(LENGTHS)
    counts = {
        summary.channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()
    }
    assert counts == {**dict.fromkeys(per_step, steps), "/geohat/episode": len(LENGTHS)}
    assert {t: len(m) for t, m in topics.items()} == counts
    times = expected_times_ns(list(LENGTHS), store.embodiment.control_hz)
    flat = [t for ep in times for t in ep]
    for topic in per_step:
        assert [lt for lt, _, _ in topics[topic]] == flat, topic
        assert [pt for _, pt, _ in topics[topic]] == flat, topic
    for topic in [*per_step[:6], "/joint_states"]:  # the messages with a header stamp
        assert [stamp_ns(m) for _, _, m in topics[topic]] == flat, topic
    assert [stamp_ns(tr) for _, _, m in topics["/tf"] for tr in m.transforms[:1]] == flat
    assert [lt for lt, _, _ in topics["/geohat/episode"]] == [ep[0] for ep in times]
    # 20 Hz: 5 steps -> 0.2 s, then 1 s gap: episode 1 starts at 1.25 s.
    assert topics["/geohat/episode"][1][0] == 1_250_000_000
    attrs = {k: json.loads(v) for k, v in metadata["geohat_export"].items()}
    assert attrs["state_names"] == store.embodiment.state_names
    assert attrs["camera_poses"] == {"head": True, "wrist": True}
    assert attrs["clock"]["control_hz"] == store.embodiment.control_hz
    assert header.library.startswith("foxglove-sdk")
    assert report.steps == steps and "/tf" in report.keys
    assert not any("camera pose" in what for what, _ in report.left_out)


def test_messages_equal_the_store(exported, posed_store: Path) -> None:
    _, (_, topics, _, _) = exported
    store = open_store(posed_store)
    emb = store.embodiment
    scale = float(store.attrs["pointmap"]["scale"])
    val = val_mask(store.num_episodes)
    rgb = {c: store.read(f"{c}/rgb") for c in ("head", "wrist")}
    for cam in ("head", "wrist"):
        pm = store.read(f"{cam}/pointmap")
        valid = store.read(f"{cam}/pointmap_valid")
        ks = store.read(f"{cam}/intrinsic_cv")
        poses = store.read(f"{cam}/cam_pose_wrt_base")
        for t, (_, _, img) in enumerate(topics[f"/{cam}/image_raw"]):
            assert (img.encoding, img.width, img.height, img.step) == ("rgb8", 32, 32, 96)
            assert img.frame_id == f"{cam}_optical_frame"
            got = np.frombuffer(img.data, np.uint8).reshape(32, 32, 3)
            np.testing.assert_array_equal(got, rgb[cam][t])
        for t, (_, _, info) in enumerate(topics[f"/{cam}/camera_info"]):
            np.testing.assert_allclose(np.reshape(info.K, (3, 3)), ks[t], rtol=1e-7)
            np.testing.assert_allclose(np.reshape(info.P, (3, 4))[:, :3], ks[t], rtol=1e-7)
            assert (info.width, info.height, info.frame_id) == (32, 32, f"{cam}_optical_frame")
        for t, (_, _, cloud) in enumerate(topics[f"/{cam}/points"]):
            xyz, rgba = decode_cloud(cloud)
            assert cloud.frame_id == f"{cam}_optical_frame"
            assert cloud.pose.orientation.w == 1.0
            np.testing.assert_allclose(xyz, pm[t][valid[t]] / scale, rtol=1e-6)
            np.testing.assert_array_equal(rgba[:, :3], rgb[cam][t][valid[t]])
            assert (rgba[:, 3] == 255).all()
        for t, (_, _, msg) in enumerate(topics["/tf"]):
            (tr,) = [x for x in msg.transforms if x.child_frame_id == f"{cam}_optical_frame"]
            assert tr.parent_frame_id == "base_link"
            q = np.array([tr.rotation.w, tr.rotation.x, tr.rotation.y, tr.rotation.z])
            np.testing.assert_allclose(quat_to_matrix(q), poses[t, :3, :3], atol=1e-6)
            trans = [tr.translation.x, tr.translation.y, tr.translation.z]
            np.testing.assert_array_equal(np.float32(trans), poses[t, :3, 3])
    state, action = store.read("state"), store.read("action")
    names = emb.state_names
    for t, (_, _, msg) in enumerate(topics["/joint_states"]):
        joints = {j.name: (j.position, j.velocity) for j in msg.joints}
        assert set(joints) == {n[5:] for n in names if n.startswith("qpos_")}
        for j, (p, v) in joints.items():
            assert np.float32(p) == state[t, names.index(f"qpos_{j}")]
            assert np.float32(v) == state[t, names.index(f"qvel_{j}")]
    for topic, arr, dim_names in (
        ("/geohat/state", state, names),
        ("/geohat/action", action, emb.action_names),
    ):
        got = np.array([list(m["values"].values()) for _, _, m in topics[topic]], np.float32)
        assert list(topics[topic][0][2]["values"]) == dim_names
        np.testing.assert_array_equal(got, arr)
        assert [(m["episode"], m["step"]) for _, _, m in topics[topic]] == [
            (k, t) for k, n in enumerate(LENGTHS) for t in range(n)
        ]
    markers = [m for _, _, m in topics["/geohat/episode"]]
    for k, m in enumerate(markers):
        meta = store.episode_meta(k)
        assert (m["episode"], m["store_index"], m["length"]) == (k, k, LENGTHS[k])
        assert (m["seed"], m["success_step"]) == (meta["seed"], meta["success_step"])
        assert m["split"] == ("val" if val[k] else "train")
        assert m["meta"]["env_id"] == "Synthetic-v0"
    assert markers[2]["success_step"] is None


def test_cli_selection_stride_and_no_poses(plain_store: Path, tmp_path: Path) -> None:
    out = tmp_path / "sel.mcap"
    args = ["export", str(plain_store), "--format", "mcap", "-o", str(out), "--no-progress"]
    result = CliRunner().invoke(
        main, [*args, "--episodes", "3,1", "--cameras", "wrist", "--point-stride", "2"]
    )
    assert result.exit_code == 0, result.output
    assert "camera pose of wrist: the store has no data/wrist/cam_pose_wrt_base" in result.output
    assert "point_stride 2: one pixel in 2 per axis" in result.output
    summary, topics, metadata, _ = read_mcap(out)
    assert set(topics) == {
        "/wrist/image_raw",
        "/wrist/camera_info",
        "/wrist/points",
        "/joint_states",
        "/geohat/state",
        "/geohat/action",
        "/geohat/episode",
    }
    store = open_store(plain_store)
    lengths = [LENGTHS[3], LENGTHS[1]]
    flat = [t for ep in expected_times_ns(lengths, store.embodiment.control_hz) for t in ep]
    assert [lt for lt, _, _ in topics["/wrist/points"]] == flat
    assert [m["store_index"] for _, _, m in topics["/geohat/episode"]] == [3, 1]
    rows = np.r_[store.episode_slice(3), store.episode_slice(1)]
    pm, valid = store.read("wrist/pointmap")[rows], store.read("wrist/pointmap_valid")[rows]
    scale = float(store.attrs["pointmap"]["scale"])
    for t, (_, _, cloud) in enumerate(topics["/wrist/points"]):
        xyz, _ = decode_cloud(cloud)
        sub, ok = pm[t, ::2, ::2], valid[t, ::2, ::2]
        np.testing.assert_allclose(xyz, sub[ok] / scale, rtol=1e-6)
    np.testing.assert_array_equal(
        np.array([list(m["values"].values()) for _, _, m in topics["/geohat/action"]], np.float32),
        store.read("action")[rows],
    )
    assert json.loads(metadata["geohat_export"]["camera_poses"]) == {"wrist": False}


def test_refusals_leave_nothing(plain_store: Path, tmp_path: Path, monkeypatch) -> None:
    with pytest.raises(ExportError, match="point_stride must be an integer >= 1"):
        export_store(plain_store, "mcap", tmp_path / "a.mcap", options={"point_stride": 0})
    monkeypatch.setitem(sys.modules, "foxglove", None)  # as if the extra were not installed
    with pytest.raises(ExportError, match=r"pip install 'geohat-data\[viz\]'"):
        export_store(plain_store, "mcap", tmp_path / "b.mcap", progress=False)
    assert list(tmp_path.iterdir()) == []
