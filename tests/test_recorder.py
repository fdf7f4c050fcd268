"""FleetRecorder: write real .rrd files, read them back with rerun.chunk.RrdReader."""

from __future__ import annotations

import dataclasses
import socket
import threading

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
import rrd_cli
from rrd_read import column as _column
from rrd_read import read_rrd as _read

from cobot.so3 import axis_angle_to_rot, quat_to_rot, rot_to_quat
from cobot.vehicle import space_cobot
from observer.recorder import (
    FleetRecorder,
    RecorderParams,
    RerunSink,
    camera_rotation,
    to_rerun_quat,
)

# one worker runs this module: its module-scoped fixture is built once (pytest-xdist)
pytestmark = pytest.mark.xdist_group("test_recorder")

BOX_MIN = (-4.0, -3.0, -1.0)
BOX_MAX = (4.0, 3.0, 5.0)
DT_S = 0.01
N_SAMPLES = 500
ROBOTS = ("r0", "r1", "r2")
# Rerun stores positions, quaternions and vectors as float32: rounding is at most
# 2^-24 relative; allow 2^-23 for the float64 -> float32 cast of derived values.
F32_RTOL = 2.0**-23


@pytest.fixture(autouse=True)
def strict() -> None:
    before = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(before)


def _trajectory(n: int, k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(BOX_MIN, BOX_MAX, size=(n, k, 3))
    quat = rng.normal(size=(n, k, 4))
    quat /= np.linalg.norm(quat, axis=-1, keepdims=True)
    return pos, quat


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """3 robots, a payload and a dock, 500 samples at 100 Hz, as in the observer."""
    rr.set_strict_mode(True)
    path = tmp_path_factory.mktemp("rrd") / "fleet.rrd"
    vehicle = space_cobot()
    ids = (*ROBOTS, "box1", "dock1")
    pos, quat = _trajectory(N_SAMPLES, len(ids))
    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, size=(N_SAMPLES, len(ROBOTS), 6))
    pos_err = rng.normal(size=(N_SAMPLES, len(ROBOTS), 3))
    att_err = rng.normal(size=(N_SAMPLES, len(ROBOTS), 3))
    params = RecorderParams(batch_period_s=0.1, trail_period_s=0.1, trail_points=30)
    with FleetRecorder(
        BOX_MIN, BOX_MAX, RerunSink.save(path), application_id="test_recorder", params=params
    ) as rec:
        for r in ROBOTS:
            rec.add_body(r, "robot", vehicle)
        rec.add_body("box1", "payload", half_sizes_m=(0.2, 0.15, 0.1))
        rec.add_body("dock1", "dock", radius_m=0.3, height_m=0.1)
        for k in range(N_SAMPLES):
            t = k * DT_S
            rec.log_truth(t, ids, pos[k], quat[k])
            for j, r in enumerate(ROBOTS):
                rec.log_commands(t, r, u[k, j])
                rec.log_errors(t, r, pos_err[k, j], att_err[k, j])
            if k % 100 == 0:
                rec.log_event(t, f"tick {k}", "WARN" if k == 200 else "INFO")
                rec.log_goal(t, "r1", (1.0, 2.0, 4.0), quat[k, 1])
        sends = rec.sends
    temporal, static = _read(path)
    return dict(
        path=path,
        vehicle=vehicle,
        ids=ids,
        pos=pos,
        quat=quat,
        u=u,
        pos_err=pos_err,
        att_err=att_err,
        temporal=temporal,
        static=static,
        sends=sends,
        params=params,
    )


def _t_ns(n: int) -> np.ndarray:
    return np.round(np.arange(n) * DT_S * 1e9).astype(np.int64)


def test_expected_entities_exist(recording):
    temporal, static = recording["temporal"], recording["static"]
    expected_temporal = {"/events", "/world/trails", "/world/goals/r1"}
    for r in ROBOTS:
        expected_temporal |= {
            f"/world/robots/{r}",
            f"/world/robots/{r}/envelope",
            f"/world/robots/{r}/rotors",
            f"/world/robots/{r}/ports",
            f"/plots/{r}/pos_err_m",
            f"/plots/{r}/att_err",
            f"/plots/{r}/rotor_u",
        }
    expected_temporal |= {
        "/world/payloads/box1",
        "/world/payloads/box1/envelope",
        "/world/docks/dock1",
        "/world/docks/dock1/envelope",
    }
    assert expected_temporal <= set(temporal)
    assert {"/world", "/world/module"} <= set(static)
    # Nothing is logged on any other timeline.
    for batches in temporal.values():
        for b in batches:
            assert [
                n
                for n in b.schema.names
                if b.schema.field(n).metadata.get(b"rerun:kind") == b"index"
            ] == ["sim_time"]


@pytest.mark.parametrize("body", ["r0", "r1", "r2", "box1", "dock1"])
def test_pose_sample_counts_and_values_round_trip(recording, body):
    kind = {"box1": "payloads", "dock1": "docks"}.get(body, "robots")
    batches = recording["temporal"][f"/world/{kind}/{body}"]
    j = recording["ids"].index(body)
    t, trans = _column(batches, "Transform3D:translation")
    t_q, quat = _column(batches, "Transform3D:quaternion")
    assert len(trans) == len(quat) == N_SAMPLES
    np.testing.assert_array_equal(t, _t_ns(N_SAMPLES))
    np.testing.assert_array_equal(t_q, t)
    np.testing.assert_allclose(np.array(trans)[:, 0], recording["pos"][:, j], rtol=F32_RTOL)
    expected_q = to_rerun_quat(recording["quat"][:, j])
    np.testing.assert_allclose(np.array(quat)[:, 0], expected_q, rtol=F32_RTOL, atol=1e-7)


def test_known_rotation_is_stored_xyzw(tmp_path):
    # 90 deg about world z: (w, x, y, z) = (c, 0, 0, s) must be stored as (0, 0, s, c).
    q_wxyz = rot_to_quat(axis_angle_to_rot([0, 0, 1], np.pi / 2))
    path = tmp_path / "one.rrd"
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        rec.add_body("a", "payload", radius_m=0.1, height_m=0.1)
        rec.log_truth(1.25, ["a"], [[1.0, 2.0, 3.0]], [q_wxyz])
    temporal, _ = _read(path)
    t, quat = _column(temporal["/world/payloads/a"], "Transform3D:quaternion")
    _, trans = _column(temporal["/world/payloads/a"], "Transform3D:translation")
    s = np.sqrt(0.5)
    assert t.tolist() == [1_250_000_000]
    np.testing.assert_allclose(quat[0][0], [0.0, 0.0, s, s], rtol=F32_RTOL, atol=1e-7)
    np.testing.assert_allclose(trans[0][0], [1.0, 2.0, 3.0], rtol=F32_RTOL)


@pytest.mark.parametrize("r", ROBOTS)
@pytest.mark.parametrize("series", ["pos_err_m", "att_err", "rotor_u"])
def test_plot_counts_and_values(recording, r, series):
    j = ROBOTS.index(r)
    expected = {
        "pos_err_m": recording["pos_err"],
        "att_err": recording["att_err"],
        "rotor_u": recording["u"],
    }[series][:, j]
    t, rows = _column(recording["temporal"][f"/plots/{r}/{series}"], "Scalars:scalars")
    assert len(rows) == N_SAMPLES
    np.testing.assert_array_equal(t, _t_ns(N_SAMPLES))
    np.testing.assert_array_equal(np.array(rows), expected)  # float64: exact
    (names,) = _column_static(recording["static"][f"/plots/{r}/{series}"], "SeriesLines:names")
    width = expected.shape[1]
    assert names == (["x", "y", "z"] if series != "rotor_u" else [f"u{i}" for i in range(1, 7)])
    assert len(names) == width


def _column_static(batches: list[pa.RecordBatch], component: str) -> list:
    return [
        v for b in batches if component in b.schema.names for v in b.column(component).to_pylist()
    ]


@pytest.mark.parametrize("rotor", range(6))
def test_thrust_arrow_is_axis_times_thrust(tmp_path, rotor):
    # Command e_i: only rotor i's arrow is non-zero, K1 * scale long along its axis.
    vehicle = space_cobot()
    path = tmp_path / "arrow.rrd"
    params = RecorderParams(thrust_arrow_m_per_n=0.15)
    u = np.zeros(6)
    u[rotor] = -0.5
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path), params=params) as rec:
        rec.add_body("r", "robot", vehicle)
        rec.log_commands(0.0, "r", u)
    temporal, _ = _read(path)
    _, vectors = _column(temporal["/world/robots/r/rotors"], "Arrows3D:vectors")
    got = np.array(vectors[0])
    expected = np.zeros((6, 3))
    rot = vehicle.rotors[rotor]
    expected[rotor] = np.asarray(rot.axis) * rot.k1_n * -0.5 * 0.15
    np.testing.assert_allclose(got, expected, rtol=F32_RTOL, atol=1e-9)
    _, origins = _column(temporal["/world/robots/r/rotors"], "Arrows3D:origins")
    np.testing.assert_allclose(
        origins[0], [r.position_m for r in vehicle.rotors], rtol=F32_RTOL, atol=1e-7
    )


def test_arrows_follow_every_command(recording):
    v = recording["vehicle"]
    basis = np.array([r.axis for r in v.rotors]) * np.array([r.k1_n for r in v.rotors])[:, None]
    basis *= recording["params"].thrust_arrow_m_per_n
    t, vectors = _column(recording["temporal"]["/world/robots/r2/rotors"], "Arrows3D:vectors")
    assert len(vectors) == N_SAMPLES
    np.testing.assert_array_equal(t, _t_ns(N_SAMPLES))
    expected = recording["u"][:, 2, :, None] * basis[None]
    np.testing.assert_allclose(np.array(vectors), expected, rtol=F32_RTOL, atol=1e-8)


def test_static_geometry(recording):
    temporal, static = recording["temporal"], recording["static"]
    (half,) = _column_static(static["/world/module"], "Boxes3D:half_sizes")
    (centre,) = _column_static(static["/world/module"], "Boxes3D:centers")
    np.testing.assert_allclose(half, [[4.0, 3.0, 3.0]])
    np.testing.assert_allclose(centre, [[0.0, 0.0, 2.0]])
    v = recording["vehicle"]
    _, radii = _column(temporal["/world/robots/r0/envelope"], "Cylinders3D:radii")
    _, lengths = _column(temporal["/world/robots/r0/envelope"], "Cylinders3D:lengths")
    np.testing.assert_allclose(radii, [[v.radius_m]], rtol=F32_RTOL)
    np.testing.assert_allclose(lengths, [[v.height_m]], rtol=F32_RTOL)
    _, hs = _column(temporal["/world/payloads/box1/envelope"], "Boxes3D:half_sizes")
    np.testing.assert_allclose(hs, [[[0.2, 0.15, 0.1]]], rtol=F32_RTOL)
    _, ports = _column(temporal["/world/robots/r0/ports"], "Points3D:positions")
    np.testing.assert_allclose(ports[0], [p.position_m for p in v.ports], rtol=F32_RTOL)


def test_trails_are_decimated_and_bounded(recording):
    params = recording["params"]
    t, rows = _column(recording["temporal"]["/world/trails"], "LineStrips3D:strips")
    every = round(params.trail_period_s / DT_S)  # one trail point per 10 samples
    # Docks draw no trail: strips are r0, r1, r2, box1 in that order.
    last = rows[-1]
    assert len(last) == 4
    for j in range(4):
        expected = recording["pos"][::every, j][-params.trail_points :]
        np.testing.assert_allclose(last[j], expected, rtol=F32_RTOL)
    # One trail row per batch that brought a new trail point, never one per sample.
    assert 1 <= len(rows) <= N_SAMPLES // every
    assert np.all(np.diff(t) > 0)


def test_events_and_goals(recording):
    t, text = _column(recording["temporal"]["/events"], "TextLog:text")
    _, level = _column(recording["temporal"]["/events"], "TextLog:level")
    assert [x[0] for x in text] == [f"tick {k}" for k in range(0, N_SAMPLES, 100)]
    assert [x[0] for x in level] == ["INFO", "INFO", "WARN", "INFO", "INFO"]
    np.testing.assert_array_equal(t, _t_ns(N_SAMPLES)[::100])
    tg, goal = _column(recording["temporal"]["/world/goals/r1"], "Transform3D:translation")
    np.testing.assert_array_equal(tg, _t_ns(N_SAMPLES)[::100])
    np.testing.assert_allclose(np.array(goal)[:, 0], [[1.0, 2.0, 4.0]] * 5, rtol=F32_RTOL)


def _row_chunks(batches: list[pa.RecordBatch], component: str) -> list[int]:
    return [b.num_rows for b in batches if component in b.schema.names]


def test_samples_are_batched(recording):
    # 500 samples at 100 Hz = 5 s: scene batches of 0.1 s and plot batches of 0.5 s
    # give about 50 and 10 chunks per entity, not 500.
    params = recording["params"]
    duration_s = N_SAMPLES * DT_S
    for r in ROBOTS:
        scene = _row_chunks(recording["temporal"][f"/world/robots/{r}"], "Transform3D:translation")
        plot = _row_chunks(recording["temporal"][f"/plots/{r}/pos_err_m"], "Scalars:scalars")
        assert sum(scene) == sum(plot) == N_SAMPLES
        assert len(scene) <= duration_s / params.batch_period_s + 1
        assert len(plot) <= duration_s / params.plot_batch_period_s + 1
    assert recording["sends"] < N_SAMPLES * 2


def test_stalled_time_is_bounded_by_max_buffered_rows(tmp_path):
    path = tmp_path / "stall.rrd"
    # The batches as streamed (a live viewer's), so the file is not compacted at close.
    params = RecorderParams(max_buffered_rows=10, compact_on_close=False)
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path), params=params) as rec:
        rec.add_body("a", "payload", radius_m=0.1, height_m=0.1)
        for k in range(25):  # simulation paused: the time does not move
            rec.log_truth(3.0, ["a"], [[0.0, 0.0, k]], [[1.0, 0, 0, 0]])
        rec.log_truth(3.0, [], np.zeros((0, 3)), np.zeros((0, 4)))  # no bodies: fine
    temporal, _ = _read(path)
    chunks = _row_chunks(temporal["/world/payloads/a"], "Transform3D:translation")
    assert sum(chunks) == 25 and max(chunks) <= 10
    _, z = _column(temporal["/world/payloads/a"], "Transform3D:translation")
    assert [row[0][2] for row in z] == list(range(25))  # arrival order kept at equal times


def test_logging_from_several_threads(tmp_path):
    # Zenoh callbacks arrive on their own threads: nothing may be lost or mixed.
    path = tmp_path / "threads.rrd"
    n = 300
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        for r in ROBOTS:
            rec.add_body(r, "robot", space_cobot())

        def worker(j: int, r: str) -> None:
            for k in range(n):
                rec.log_commands(k * DT_S, r, np.full(6, j / 10))
                rec.log_errors(k * DT_S, r, [j, k, 0.0], [0.0, 0.0, j])

        threads = [threading.Thread(target=worker, args=(j, r)) for j, r in enumerate(ROBOTS)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    temporal, _ = _read(path)
    for j, r in enumerate(ROBOTS):
        t, rows = _column(temporal[f"/plots/{r}/pos_err_m"], "Scalars:scalars")
        np.testing.assert_array_equal(t, _t_ns(n))
        np.testing.assert_array_equal(np.array(rows), [[j, k, 0.0] for k in range(n)])
        _, u = _column(temporal[f"/plots/{r}/rotor_u"], "Scalars:scalars")
        np.testing.assert_array_equal(np.array(u), np.full((n, 6), j / 10))


def test_two_recorders_in_one_process_stay_apart(tmp_path):
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    rec_a = FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(a))
    rec_b = FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(b))
    rec_a.add_body("x", "payload", radius_m=0.1, height_m=0.1)
    rec_b.add_body("y", "payload", radius_m=0.1, height_m=0.1)
    for k in range(7):
        rec_a.log_truth(k * DT_S, ["x"], [[0.0, 0.0, k]], [[1.0, 0, 0, 0]])
    for k in range(3):
        rec_b.log_truth(k * DT_S, ["y"], [[0.0, k, 0.0]], [[1.0, 0, 0, 0]])
    rec_a.close()
    rec_b.close()
    assert rec_a.recording_id != rec_b.recording_id
    ta, _ = _read(a)
    tb, _ = _read(b)
    assert "/world/payloads/y" not in ta and "/world/payloads/x" not in tb
    assert len(_column(ta["/world/payloads/x"], "Transform3D:translation")[1]) == 7
    assert len(_column(tb["/world/payloads/y"], "Transform3D:translation")[1]) == 3


def test_remove_body_clears_it(tmp_path):
    path = tmp_path / "rm.rrd"
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        rec.add_body("r", "robot", space_cobot())
        rec.log_truth(0.0, ["r"], [[0.0, 0.0, 1.0]], [[1.0, 0, 0, 0]])
        rec.remove_body(0.5, "r")
        with pytest.raises(ValueError, match="unknown body 'r'"):
            rec.log_truth(0.6, ["r"], [[0.0, 0.0, 1.0]], [[1.0, 0, 0, 0]])
        rec.add_body("r", "robot", space_cobot(), t_s=1.0)  # it may come back
    temporal, _ = _read(path)
    t, clear = _column(temporal["/world/robots/r"], "Clear:is_recursive")
    assert t.tolist() == [500_000_000] and clear == [[True]]
    t, strips = _column(temporal["/world/trails"], "LineStrips3D:strips")
    assert t.tolist() == [0, 500_000_000]
    assert len(strips[0]) == 1 and strips[1] == []  # its trail is gone too


def test_serve_sink_reports_its_uri():
    with socket.socket() as s:  # a free port on loopback
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rec = FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.serve(port=port))
    try:
        assert rec.serve_uri is not None and f":{port}" in rec.serve_uri
    finally:
        rec.close()


@pytest.fixture
def rec(tmp_path):
    r = FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(tmp_path / "bad.rrd"))
    r.add_body("r", "robot", space_cobot())
    r.add_body("p", "payload", half_sizes_m=(0.1, 0.1, 0.1))
    yield r
    r.close()


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda r: r.log_truth(0.0, ["nope"], [[0, 0, 0]], [[1, 0, 0, 0]]), "unknown body 'nope'"),
        (
            lambda r: r.log_truth(0.0, ["r"], [[0, 0]], [[1, 0, 0, 0]]),
            r"positions_m must have shape \(1, 3\)",
        ),
        (
            lambda r: r.log_truth(0.0, ["r"], [[0, 0, np.nan]], [[1, 0, 0, 0]]),
            "positions_m must be finite",
        ),
        (lambda r: r.log_truth(0.0, ["r"], [[0, 0, 0]], [[0, 0, 0, 0]]), "non-zero quaternions"),
        (lambda r: r.log_truth(0.0, ["r", "r"], np.zeros((2, 3)), [[1, 0, 0, 0]] * 2), "repeat"),
        (
            lambda r: r.log_truth(float("nan"), ["r"], [[0, 0, 0]], [[1, 0, 0, 0]]),
            "t_s must be a finite number",
        ),
        (lambda r: r.log_commands(0.0, "r", np.zeros(5)), r"u of 'r' must have shape \(6,\)"),
        (lambda r: r.log_commands(0.0, "p", np.zeros(6)), "'p' has no rotors"),
        (lambda r: r.log_errors(0.0, "r", [0, 0, 0], [0, np.inf, 0]), "att_err must be finite"),
        (lambda r: r.log_event(0.0, "x", "LOUD"), "level must be one of"),
        (lambda r: r.log_goal(0.0, "r", [0, 0]), r"position_m must have shape \(3,\)"),
        (lambda r: r.add_body("r", "robot", space_cobot()), "already added"),
        (lambda r: r.add_body("a/b", "robot", space_cobot()), "body_id must be"),
        (lambda r: r.add_body("q", "rocket", space_cobot()), "kind must be one of"),
        (lambda r: r.add_body("q", "payload"), "give a vehicle, radius_m and height_m"),
        (lambda r: r.add_body("q", "payload", radius_m=-1, height_m=1), "must be finite and > 0"),
        (lambda r: r.add_body("q", "payload", half_sizes_m=(1, 0, 1)), "half_sizes_m must be > 0"),
        (lambda r: r.log_series(0.0, "r", "soc", [1, 2], names=["a"]), "1 names for 2 values"),
        (lambda r: r.log_telepresence(0.0, "a/b", "r", [0, 0, 0], [1, 0, 0]), "task_id must be"),
        (
            lambda r: r.log_telepresence(0.0, "t", "r", [0, 0, 0], [1, np.nan, 0]),
            "target_m must be finite",
        ),
    ],
)
def test_bad_input_names_what_was_wrong(rec, call, message):
    with pytest.raises(ValueError, match=message):
        call(rec)


def test_series_width_is_fixed_and_closed_recorder_refuses(tmp_path):
    rec = FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(tmp_path / "s.rrd"))
    rec.add_body("r", "robot", space_cobot())
    rec.log_series(0.0, "r", "battery_soc", 0.9)
    with pytest.raises(ValueError, match="has 1 values, got 2"):
        rec.log_series(0.1, "r", "battery_soc", [0.9, 0.8])
    rec.close()
    rec.close()  # twice is fine
    with pytest.raises(ValueError, match="closed"):
        rec.log_event(0.0, "late")


# ---------------------------------------------------------------------------
# Camera, screen and telepresence lines
# ---------------------------------------------------------------------------

# Rotations and positions read back are float32: a unit vector through a float32
# quaternion is off by a few 1e-8; 1e-6 is far below any wrong axis (>= 1e-3).
AXIS_ATOL = 1e-6


def _camera_of(temporal: dict, path: str) -> dict:
    batches = temporal[f"{path}/camera"]
    out = {}
    for name in (
        "Transform3D:translation",
        "Transform3D:quaternion",
        "Pinhole:resolution",
        "Pinhole:image_from_camera",
        "Pinhole:image_plane_distance",
        "Pinhole:camera_xyz",
    ):
        t, rows = _column(batches, name)
        assert len(rows) == 1, f"{path}/camera {name}: logged {len(rows)} times, expected once"
        out[name.split(":")[1]] = (t[0], rows[0])
    xyzw = np.array(out["quaternion"][1][0])
    out["R"] = quat_to_rot(xyzw[[3, 0, 1, 2]])
    return out


def test_every_robot_has_a_camera_looking_along_its_axis_and_a_screen_arrow(recording):
    temporal = recording["temporal"]
    v = recording["vehicle"]
    assert v.camera_axis == (1.0, 0.0, 0.0)
    for r in ROBOTS:
        cam = _camera_of(temporal, f"/world/robots/{r}")
        assert cam["translation"][0] == 0  # logged with the body (it was added at 0 s)
        r_cam = cam["R"]
        # The pinhole looks along its +z (RDF): that is the body's +x.
        np.testing.assert_allclose(r_cam @ [0, 0, 1], v.camera_axis, atol=AXIS_ATOL)
        np.testing.assert_allclose(r_cam @ [0, -1, 0], [0, 0, 1], atol=AXIS_ATOL)  # up = body z
        np.testing.assert_allclose(r_cam.T @ r_cam, np.eye(3), atol=AXIS_ATOL)
        # On the hull: the cylinder's side, radius along +x.
        np.testing.assert_allclose(cam["translation"][1], [[v.radius_m, 0, 0]], rtol=F32_RTOL)
        assert cam["resolution"][1] == [[640.0, 480.0]]
        k = np.array(cam["image_from_camera"][1][0]).reshape(3, 3).T  # stored column-major
        # 90 deg across 640 px: f = 320 px, principal point at the centre.
        np.testing.assert_allclose(k, [[320, 0, 320], [0, 320, 240], [0, 0, 1]], rtol=1e-6)
        np.testing.assert_allclose(cam["image_plane_distance"][1], [0.3], rtol=F32_RTOL)
        _, vec = _column(temporal[f"/world/robots/{r}/screen"], "Arrows3D:vectors")
        _, origin = _column(temporal[f"/world/robots/{r}/screen"], "Arrows3D:origins")
        np.testing.assert_allclose(vec, [[[0.25, 0, 0]]], rtol=F32_RTOL)
        np.testing.assert_allclose(origin, [[[v.radius_m, 0, 0]]], rtol=F32_RTOL)
    # Only robots look and show.
    for path in ("/world/payloads/box1", "/world/docks/dock1"):
        assert f"{path}/camera" not in temporal and f"{path}/screen" not in temporal


@pytest.mark.parametrize(
    ("axis", "up"),
    [
        ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),  # along z: image up falls back to +y
        ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
        ((0.0, 0.6, 0.8), (0.0, -0.8, 0.6)),  # z's part square to the axis
        ((-1.0, -2.0, 0.5), None),
        ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    ],
)
def test_a_custom_camera_axis_is_where_the_pinhole_looks(tmp_path, axis, up):
    path = tmp_path / "cam.rrd"
    unit = np.asarray(axis) / np.linalg.norm(axis)
    v = dataclasses.replace(space_cobot(), camera_axis=tuple(unit), screen_axis=(0.0, -1.0, 0.0))
    params = RecorderParams(camera_fov_deg=60.0, camera_resolution_px=(800, 600))
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path), params=params) as rec:
        rec.add_body("c", "robot", v, t_s=2.5)
    temporal, _ = _read(path)
    cam = _camera_of(temporal, "/world/robots/c")
    assert cam["translation"][0] == 2_500_000_000
    r_cam = cam["R"]
    np.testing.assert_allclose(r_cam @ [0, 0, 1], unit, atol=AXIS_ATOL)
    np.testing.assert_allclose(r_cam.T @ r_cam, np.eye(3), atol=AXIS_ATOL)
    assert np.linalg.det(r_cam) == pytest.approx(1.0, abs=AXIS_ATOL)
    image_up = r_cam @ [0, -1, 0]
    if up is None:  # up is z's part square to the axis, normalised
        z_perp = np.array([0, 0, 1.0]) - unit[2] * unit
        up = z_perp / np.linalg.norm(z_perp)
    np.testing.assert_allclose(image_up, up, atol=AXIS_ATOL)
    np.testing.assert_allclose(r_cam, camera_rotation(axis), atol=AXIS_ATOL)
    # On the hull: the nearer of the side (r / |a_xy|) and the cap (h/2 / |a_z|).
    with np.errstate(divide="ignore"):
        d = min(v.radius_m / np.hypot(unit[0], unit[1]), 0.5 * v.height_m / abs(unit[2]))
    np.testing.assert_allclose(cam["translation"][1][0], d * unit, rtol=1e-6, atol=1e-7)
    f = 400 / np.tan(np.radians(30))
    k = np.array(cam["image_from_camera"][1][0]).reshape(3, 3).T
    np.testing.assert_allclose(k, [[f, 0, 400], [0, f, 300], [0, 0, 1]], rtol=1e-6)
    _, vec = _column(temporal["/world/robots/c/screen"], "Arrows3D:vectors")
    np.testing.assert_allclose(vec, [[[0, -0.25, 0]]], rtol=F32_RTOL)


def test_a_degenerate_camera_axis_draws_the_robot_without_it(tmp_path):
    path = tmp_path / "zero.rrd"
    v = dataclasses.replace(space_cobot(), camera_axis=(0.0, 0.0, 0.0))
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        rec.add_body("z", "robot", v)
        rec.log_truth(0.0, ["z"], [[0.0, 0.0, 1.0]], [[1.0, 0, 0, 0]])
    temporal, _ = _read(path)
    assert "/world/robots/z/envelope" in temporal and "/world/robots/z/camera" not in temporal
    with pytest.raises(ValueError, match="camera axis must be 3 finite numbers"):
        camera_rotation((0.0, np.nan, 1.0))


def test_telepresence_line_rows_and_clear(tmp_path):
    path = tmp_path / "tp.rrd"
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        rec.add_body("r", "robot", space_cobot())
        for k in range(40):
            t = k * DT_S
            rec.log_truth(t, ["r"], [[0.01 * k, 0.0, 1.0]], [[1.0, 0, 0, 0]])
            if k >= 10:
                rec.log_telepresence(t, "task-1", "r", (0.01 * k, 0.0, 1.0), (2.0, 1.0, 1.5))
        rec.clear_telepresence(0.35, "task-1")  # rows at 0.35.. were buffered: dropped
        rec.clear_telepresence(0.35, "never")  # unknown: nothing
    temporal, _ = _read(path)
    batches = temporal["/world/telepresence/task-1"]
    t, strips = _column(batches, "LineStrips3D:strips")
    np.testing.assert_array_equal(t, _t_ns(35)[10:])
    expected = [[[[0.01 * k, 0.0, 1.0], [2.0, 1.0, 1.5]]] for k in range(10, 35)]
    np.testing.assert_allclose(np.array(strips), expected, rtol=F32_RTOL)
    _, colours = _column(batches, "LineStrips3D:colors")
    _, labels = _column(batches, "LineStrips3D:labels")
    r, g, b, a = (31, 119, 180, 255)  # the first robot's colour
    assert colours == [[(r << 24) | (g << 16) | (b << 8) | a]] * 25
    assert labels == [["task-1: r"]] * 25
    t_clear, _ = _column(batches, "Clear:is_recursive")
    assert t_clear.tolist() == [350_000_000]
    assert "/world/telepresence/never" not in temporal


def test_a_late_clear_goes_after_the_last_line_sent(tmp_path):
    path = tmp_path / "late.rrd"
    with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path)) as rec:
        rec.log_telepresence(1.0, "t", "nobody", (0, 0, 0), (1, 0, 0))
        rec.flush()
        rec.clear_telepresence(0.5, "t")
    temporal, _ = _read(path)
    t_clear, _ = _column(temporal["/world/telepresence/t"], "Clear:is_recursive")
    assert t_clear.tolist() == [1_000_000_001]


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(batch_period_s=0.0),
        dict(trail_points=0),
        dict(thrust_arrow_m_per_n=-1.0),
        dict(camera_fov_deg=180.0),
        dict(camera_resolution_px=(640,)),
        dict(camera_plane_m=0.0),
    ],
)
def test_bad_params(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        RecorderParams(**kwargs)


def test_bad_sinks_and_box(tmp_path):
    with pytest.raises(ValueError, match="must exceed"):
        FleetRecorder((0, 0, 0), (1, 1, 0), RerunSink.save(tmp_path / "x.rrd"))
    with pytest.raises(ValueError, match="one or more RerunSink"):
        FleetRecorder(BOX_MIN, BOX_MAX, [])
    with pytest.raises(ValueError, match="kind must be"):
        RerunSink("print")


def test_saved_recording_is_compact_and_verifies(recording):
    # 500 samples in 0.1 s / 0.5 s batches stream as about 50 chunks per entity; the
    # file is compacted at close, to within 10x of what `rrd stats` calls the bound.
    done = rrd_cli.verify(recording["path"])
    assert done.returncode == 0, done.stdout + done.stderr
    effective, bound = rrd_cli.chunk_figures(recording["path"])
    assert 1 <= bound <= effective <= 10 * bound


def test_compacting_keeps_the_data(tmp_path):
    kept = {}
    for compact in (False, True):
        path = tmp_path / f"c{compact}.rrd"
        params = RecorderParams(compact_on_close=compact)
        with FleetRecorder(BOX_MIN, BOX_MAX, RerunSink.save(path), params=params) as rec:
            rec.add_body("a", "payload", radius_m=0.1, height_m=0.1)
            for k in range(300):
                rec.log_truth(k * 0.01, ["a"], [[0.0, k * 1e-3, 1.0]], [[1.0, 0, 0, 0]])
        temporal, _ = _read(path)
        kept[compact] = _column(temporal["/world/payloads/a"], "Transform3D:translation")
        chunks = _row_chunks(temporal["/world/payloads/a"], "Transform3D:translation")
        assert (len(chunks) == 1) == compact  # 30 batches streamed, one chunk compacted
    np.testing.assert_array_equal(kept[False][0], kept[True][0])
    assert kept[False][1] == kept[True][1]
