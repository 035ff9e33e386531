"""common.viz: .rrd round trip through rerun.chunk.RrdReader, NullViz without rerun, sink dispatch.

No viewer is ever launched: ``spawn`` is tested with rerun_bindings.spawn and connect_grpc replaced
by recorders.
"""

from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common.cli import RerunTarget, UserError, parse_rerun_target
from common.viz import (
    APP_ID,
    FALLBACK_COLOR,
    NAMED_COLORS,
    NullViz,
    RerunViz,
    Viz,
    latency_path,
    parse_color,
)

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(30)

DT_S = 0.05
N_STEPS = 50
TRAIL_LEN = 20
CARS = (("c1", "red", 0.0), ("c2", "#00ff00", math.pi))


def ring(radius_m: float, n: int = 120) -> np.ndarray:
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return radius_m * np.c_[np.cos(th), np.sin(th)]


def u32(c: tuple[int, int, int, int]) -> int:
    """Rerun's packed 0xRRGGBBAA colour."""
    return (c[0] << 24) | (c[1] << 16) | (c[2] << 8) | c[3]


def pose(i: int, phase: float) -> tuple[float, float, float]:
    a = 0.3 * i * DT_S + phase
    return math.cos(a), math.sin(a), a + math.pi / 2


def h_min_of(i: int) -> float:
    return float("inf") if i % 5 == 0 else 0.01 * i  # inf: no active constraint -> not logged


def write_synthetic(path: Path, recording_id: str = "test-rec") -> None:
    """A ring track, one obstacle, 2 cars over N_STEPS steps, 2 latency rows."""
    with Viz.from_target(RerunTarget("save", path=str(path)), recording_id=recording_id, trail_len=TRAIL_LEN) as v:
        assert isinstance(v, RerunViz) and v.enabled
        v.log_world(ring(1.2), ring(0.8), ring(1.0), [(1.0, 0.0, 0.035)], safety_radius_extra_m=0.06)
        for i in range(N_STEPS):
            t = i * DT_S
            for k, (cid, color, phase) in enumerate(CARS):
                x, y, th = pose(i, phase)
                look = None if i == N_STEPS - 1 else (x + 0.1, y)
                v.log_car(t, cid, x, y, th, 0.05, look, color)
                v.log_control(
                    t, cid,
                    v_mps=0.01 * i + k, v_nom_mps=0.5 + k, omega_radps=0.1, omega_nom_radps=0.2,
                    h_min=h_min_of(i), slack=0.0,
                    status="solved" if i < 30 else "infeasible_stop",
                    active_points_xy=np.full((i % 3, 2), 0.5),
                )  # fmt: skip
            v.log_latency(t, "solve", 0.5 + 0.001 * i)
            v.log_latency(t, "state->cmd", 2.0)
    # after close, calls are ignored rather than raising (a late bus callback must not crash)
    v.log_latency(99.0, "solve", 1.0)
    v.close()


def chunk_rows(ch: Any) -> list[dict[str, Any]]:
    """Rows of one rerun chunk as dicts (row ids left out); timestamp/duration columns as int ns."""
    import pyarrow as pa

    rb = ch.to_record_batch()
    cols = {}
    for name in rb.schema.names:
        if name == "rerun.controls.RowId":
            continue
        col = rb.column(name)
        temporal = pa.types.is_timestamp(col.type) or pa.types.is_duration(col.type)
        cols[name] = col.cast(pa.int64()).to_pylist() if temporal else col.to_pylist()
    return [{n: c[j] for n, c in cols.items()} for j in range(rb.num_rows)]


def read_back(path: Path) -> tuple[Any, dict[tuple[str, bool], list[dict[str, Any]]]]:
    """(reader, {(entity_path, is_static): [row dicts]}) of the file's recording store."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    rows: dict[tuple[str, bool], list[dict[str, Any]]] = defaultdict(list)
    for ch in reader.stream():
        rows[(ch.entity_path, ch.is_static)].extend(chunk_rows(ch))
    return reader, rows


@pytest.fixture(scope="module")
def recording(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Any, dict[tuple[str, bool], list[dict[str, Any]]]]:
    path = tmp_path_factory.mktemp("viz") / "run.rrd"
    write_synthetic(path)
    return read_back(path)


def test_rrd_has_one_recording_with_app_id_and_a_complete_footer(recording: Any) -> None:
    reader, _ = recording
    recs = reader.recordings()
    assert [(r.application_id, r.recording_id) for r in recs] == [(APP_ID, "test-rec")]
    # store() needs the footer/manifest: it raises for a file that was not finalised
    assert len(reader.store()) > 0


def test_static_world_and_per_car_entities_exist(recording: Any) -> None:
    _, rows = recording
    for p in ("/world/track/left", "/world/track/right", "/world/track/centre", "/world/obstacles",
              "/world/obstacles/safety"):  # fmt: skip
        assert len(rows[(p, True)]) == 1, p
        assert (p, False) not in rows, f"{p} must be static only"
    (left,) = rows[("/world/track/left", True)]
    strip = left["LineStrips2D:strips"][0]
    assert len(strip) == 121 and strip[0] == pytest.approx(strip[-1])  # closed loop: first point appended
    assert rows[("/world/obstacles", True)][0]["Points2D:radii"] == [pytest.approx(0.035)]
    safety = rows[("/world/obstacles/safety", True)][0]["Ellipses2D:half_sizes"]
    assert safety == [[pytest.approx(0.095), pytest.approx(0.095)]]
    for cid, color, phase in CARS:
        for part in ("body", "heading", "lookahead", "constraints"):
            assert len(rows[(f"/world/cars/{cid}/{part}", False)]) == N_STEPS, (cid, part)
        assert len(rows[(f"/world/cars/{cid}/trail", False)]) == N_STEPS - 1  # needs 2 points
        # colours, labels and radii are logged once per car (static), each step only what moves
        (style,) = rows[(f"/world/cars/{cid}/body", True)]
        assert style["Ellipses2D:colors"] == [u32(parse_color(color))] and style["Ellipses2D:labels"] == [cid]
        body = rows[(f"/world/cars/{cid}/body", False)][-1]
        assert "Ellipses2D:colors" not in body
        assert body["Ellipses2D:centers"] == [pytest.approx(pose(N_STEPS - 1, phase)[:2], abs=1e-6)]
        assert body["Ellipses2D:half_sizes"] == [pytest.approx([0.05, 0.05])]
        for q in ("v", "omega"):
            for s in ("nominal", "safe"):
                assert len(rows[(f"/plots/{q}/{cid}/{s}", True)]) == 1  # series style (name, colour)
        assert rows[(f"/plots/v/{cid}/safe", True)][0]["SeriesLines:names"] == [f"{cid} safe (QP)"]


def test_time_series_samples_and_times_match_what_was_logged(recording: Any) -> None:
    _, rows = recording
    for k, (cid, _, _) in enumerate(CARS):
        safe = sorted(rows[(f"/plots/v/{cid}/safe", False)], key=lambda r: r["sim_time"])
        assert len(safe) == N_STEPS
        assert [r["sim_time"] for r in safe] == [round(i * DT_S * 1e9) for i in range(N_STEPS)]
        assert [r["Scalars:scalars"][0] for r in safe] == pytest.approx([0.01 * i + k for i in range(N_STEPS)])
        assert all(r["log_time"] > 1_600_000_000 * 10**9 for r in safe)  # wall-clock log_time too
        nominal = rows[(f"/plots/v/{cid}/nominal", False)]
        assert [r["Scalars:scalars"][0] for r in nominal] == pytest.approx([0.5 + k] * N_STEPS)
        h = rows[(f"/plots/h_min/{cid}", False)]
        assert len(h) == sum(math.isfinite(h_min_of(i)) for i in range(N_STEPS)) == 40
        status = rows[(f"/status/{cid}", False)]
        assert [(r["TextLog:text"][0], r["TextLog:level"][0]) for r in status] == [
            (f"{cid}: solved", "INFO"),
            (f"{cid}: infeasible_stop", "WARN"),
        ]
        cons = sorted(rows[(f"/world/cars/{cid}/constraints", False)], key=lambda r: r["sim_time"])
        assert [len(r["Points2D:positions"] or []) for r in cons] == [i % 3 for i in range(N_STEPS)]
    solve = rows[("/latency/solve", False)]
    assert len(solve) == N_STEPS  # the call after close() was ignored
    assert max(r["Scalars:scalars"][0] for r in solve) == pytest.approx(0.5 + 0.001 * (N_STEPS - 1))
    assert latency_path("state->cmd") == r"latency/state-\>cmd"  # '>' escaped as one path part
    assert len(rows[(r"/latency/state-\>cmd", False)]) == N_STEPS


def test_trail_is_bounded_and_holds_the_latest_positions(recording: Any) -> None:
    _, rows = recording
    for cid, _, phase in CARS:
        trails = sorted(rows[(f"/world/cars/{cid}/trail", False)], key=lambda r: r["sim_time"])
        lengths = [len(r["LineStrips2D:strips"][0]) for r in trails]
        assert lengths == [min(i + 1, TRAIL_LEN) for i in range(1, N_STEPS)]
        last = np.array(trails[-1]["LineStrips2D:strips"][0])
        want = np.array([pose(i, phase)[:2] for i in range(N_STEPS - TRAIL_LEN, N_STEPS)])
        np.testing.assert_allclose(last, want, atol=1e-6)  # float32 storage
        looks = sorted(rows[(f"/world/cars/{cid}/lookahead", False)], key=lambda r: r["sim_time"])
        assert looks[0].get("Points2D:positions") is not None
        assert looks[-1].get("Points2D:positions") in (None, [])  # None lookahead cleared the point


def test_blueprint_puts_track_next_to_a_column_of_plots(recording: Any) -> None:
    reader, _ = recording
    (bp,) = reader.blueprints()
    assert bp.application_id == APP_ID
    views: dict[str, tuple[str, str]] = {}
    containers: dict[str, dict[str, Any]] = {}
    for ch in reader.stream(store=bp):
        (row,) = chunk_rows(ch)
        path = ch.entity_path.lstrip("/")
        if "ViewBlueprint:class_identifier" in row:
            views[path] = (row["ViewBlueprint:class_identifier"][0], row["ViewBlueprint:space_origin"][0])
        if "ContainerBlueprint:contents" in row:
            containers[path] = row
    assert sorted(views.values()) == sorted([
        ("2D", "/"), ("TimeSeries", "plots/v"), ("TimeSeries", "plots/omega"),
        ("TimeSeries", "plots/h_min"), ("TimeSeries", "plots/barriers"), ("TimeSeries", "plots/slack"),
        ("TimeSeries", "latency"), ("TextLog", "status"),
    ])  # fmt: skip
    (root,) = [c for c in containers.values() if c.get("ContainerBlueprint:col_shares") == [3.0, 2.0]]
    left, right = root["ContainerBlueprint:contents"]
    assert views[left] == ("2D", "/")
    column = containers[right]["ContainerBlueprint:contents"]
    assert [views[v] for v in column][:6] == [
        ("TimeSeries", o) for o in ("plots/v", "plots/omega", "plots/h_min", "plots/barriers", "plots/slack", "latency")
    ]


def test_two_vizs_in_one_process_write_separate_files(tmp_path: Path) -> None:
    a = Viz.from_target(RerunTarget("save", path=str(tmp_path / "a.rrd")), recording_id="a")
    b = Viz.from_target(RerunTarget("save", path=str(tmp_path / "b.rrd")), recording_id="b")
    for i in range(5):
        a.log_latency(i * 0.1, "solve", 1.0)
        b.log_latency(i * 0.1, "publish", 2.0)
        b.log_latency(i * 0.1 + 0.05, "publish", 2.0)
    a.close()
    b.close()
    _, ra = read_back(tmp_path / "a.rrd")
    _, rb = read_back(tmp_path / "b.rrd")
    assert len(ra[("/latency/solve", False)]) == 5 and ("/latency/publish", False) not in ra
    assert len(rb[("/latency/publish", False)]) == 10 and ("/latency/solve", False) not in rb


def test_null_viz_does_nothing_and_never_imports_rerun() -> None:
    script = """
import sys
import numpy as np
import common.viz
from common.cli import RerunTarget
assert 'rerun' not in sys.modules and 'rerun_bindings' not in sys.modules
v = common.viz.Viz.from_target(RerunTarget('off'))
assert type(v) is common.viz.NullViz and not v.enabled
v.log_world(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)), [], 0.0)
v.log_car(0.0, 'c1', 0.0, 0.0, 0.0, 0.05, None, 'red')
v.log_control(0.0, 'c1', 0.1, 0.2, 0.0, 0.0, 1.0, 0.0, 'solved', np.zeros((0, 2)))
v.log_latency(0.0, 'solve', 1.0)
v.log_barriers(0.0, 'c1', ['obstacle'], [0.5])
v.log_metadata({'name': 'lab', 'controller': {'alpha_p': 3.0}})
v.close()
assert 'rerun' not in sys.modules and 'rerun_bindings' not in sys.modules
print('ok')
"""
    out = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
    assert isinstance(Viz.from_target(parse_rerun_target("off")), NullViz)


class _Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[Any, ...], dict[str, Any]]] = []

    def __call__(self, name: str) -> Any:
        def record(*args: Any, **kwargs: Any) -> None:
            self.calls.append((name, args, kwargs))

        return record


def test_spawn_binds_viewer_to_loopback_and_connect_passes_the_url(monkeypatch: pytest.MonkeyPatch) -> None:
    import rerun
    import rerun_bindings

    rec = _Recorder()
    monkeypatch.delenv("_RERUN_TEST_FORCE_SAVE", raising=False)
    monkeypatch.setattr(rerun_bindings, "spawn", rec("spawn"))  # no viewer is launched
    monkeypatch.setattr(rerun.RecordingStream, "connect_grpc", lambda self, url=None, **kw: rec("connect")(url, **kw))
    monkeypatch.setattr(rerun.RecordingStream, "disconnect", lambda self: None)
    monkeypatch.setattr(rerun.RecordingStream, "flush", lambda self, **kw: None)

    Viz.from_target(parse_rerun_target("spawn")).close()
    (spawn, connect) = rec.calls
    assert spawn[0] == "spawn"
    assert spawn[2]["port"] == 9876 and spawn[2]["extra_args"] == ["--bind", "127.0.0.1"]
    assert Path(spawn[2]["executable_path"]).is_file()  # the viewer shipped in the wheel
    assert connect[0] == "connect" and connect[1] == ("rerun+http://127.0.0.1:9876/proxy",)
    assert connect[2]["default_blueprint"] is not None

    rec.calls.clear()
    Viz.from_target(parse_rerun_target("spawn"), viewer_port=9999, viewer_bind="0.0.0.0").close()
    assert rec.calls[0][2]["extra_args"] == ["--bind", "0.0.0.0"] and rec.calls[0][2]["port"] == 9999
    assert rec.calls[1][1] == ("rerun+http://127.0.0.1:9999/proxy",)

    rec.calls.clear()
    Viz.from_target(parse_rerun_target("connect:rerun+http://10.0.0.5:9876/proxy")).close()
    Viz.from_target(parse_rerun_target("connect")).close()
    assert [(c[0], c[1]) for c in rec.calls] == [
        ("connect", ("rerun+http://10.0.0.5:9876/proxy",)),
        ("connect", (None,)),  # the SDK default, rerun+http://127.0.0.1:9876/proxy
    ]


def test_unusable_targets_raise_user_errors_naming_them(tmp_path: Path) -> None:
    # a missing directory is created (save:out/run.rrd in a fresh checkout) ...
    nested = tmp_path / "no" / "such" / "dir" / "x.rrd"
    with Viz.from_target(RerunTarget("save", path=str(nested))) as v:
        v.log_latency(0.0, "solve", 1.0)
    _, rows = read_back(nested)
    assert len(rows[("/latency/solve", False)]) == 1
    # ... but a path that cannot be a directory is an error naming the target
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    bad = blocker / "x.rrd"
    with pytest.raises(UserError, match=rf"--rerun save:{bad}: "):
        Viz.from_target(RerunTarget("save", path=str(bad)))
    with pytest.raises(UserError, match=r"--rerun connect:http://host:9876: .*scheme"):
        Viz.from_target(RerunTarget("connect", url="http://host:9876"))


def test_bad_arguments_raise_value_errors_naming_them(tmp_path: Path) -> None:
    with Viz.from_target(RerunTarget("save", path=str(tmp_path / "x.rrd"))) as v:
        with pytest.raises(ValueError, match=r"track_left_xy must be an \(N, 2\) array"):
            v.log_world(np.zeros((5, 3)), np.zeros((5, 2)), np.zeros((5, 2)), [], 0.1)
        with pytest.raises(ValueError, match="centre_xy contains NaN"):
            v.log_world(np.zeros((5, 2)), np.zeros((5, 2)), np.full((5, 2), np.nan), [], 0.1)
        with pytest.raises(ValueError, match="radius_m > 0"):
            v.log_world(np.zeros((5, 2)), np.zeros((5, 2)), np.zeros((5, 2)), [(0.0, 0.0, -1.0)], 0.1)
        with pytest.raises(ValueError, match="car id 'a/b' contains '/'"):
            v.log_car(0.0, "a/b", 0.0, 0.0, 0.0, 0.05, None, "red")
        with pytest.raises(ValueError, match="t_s must be finite"):
            v.log_latency(float("nan"), "solve", 1.0)
        with pytest.raises(ValueError, match="latency row name must not be empty"):
            v.log_latency(0.0, "", 1.0)
    with pytest.raises(ValueError, match="trail_len must be >= 2"):
        Viz.from_target(RerunTarget("save", path=str(tmp_path / "y.rrd")), trail_len=1)


def test_colours(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    assert parse_color("Red") == NAMED_COLORS["red"]
    assert parse_color("#102030") == (16, 32, 48, 255)
    assert parse_color("#10203040") == (16, 32, 48, 64)
    for bad in ("#12345", "#gg0000", "chartreuse-ish"):
        with pytest.raises(ValueError, match=f"unknown colour '{bad}'"):
            parse_color(bad)
    # an unknown car colour is drawn grey with one warning, not an exception in the service
    path = tmp_path / "c.rrd"
    with caplog.at_level(logging.WARNING, logger="common.viz"):
        with Viz.from_target(RerunTarget("save", path=str(path))) as v:
            for i in range(3):
                v.log_car(i * 0.1, "c9", 0.0, 0.0, 0.0, 0.05, None, "mauve")
    assert [r.getMessage() for r in caplog.records].count(
        "car c9: unknown colour 'mauve'; expected one of "
        + ", ".join(sorted(NAMED_COLORS))
        + " or #rrggbb[aa]; drawing it grey"
    ) == 1
    _, rows = read_back(path)
    assert rows[("/world/cars/c9/body", True)] == [
        {"Ellipses2D:colors": [u32(FALLBACK_COLOR)], "Ellipses2D:labels": ["c9"],
         "Ellipses2D:line_radii": [pytest.approx(0.002)]}
    ]  # fmt: skip


def test_style_follows_a_colour_change_and_plots_take_the_car_colour(tmp_path: Path) -> None:
    path = tmp_path / "s.rrd"
    with Viz.from_target(RerunTarget("save", path=str(path))) as v:
        # the monitor may log control data before any pose: plots get a palette colour first...
        v.log_control(0.0, "c1", 0.1, 0.2, 0.0, 0.0, 1.0, 0.0, "solved", np.zeros((0, 2)))
        for i in range(3):
            v.log_car(0.1 * i, "c1", 0.0, 0.0, 0.0, 0.05, None, "red")  # ...then the car's own colour
        v.log_car(0.5, "c1", 0.0, 0.0, 0.0, 0.05, None, "blue")
    _, rows = read_back(path)
    body = rows[("/world/cars/c1/body", True)]
    assert [r["Ellipses2D:colors"] for r in body] == [[u32(NAMED_COLORS["red"])], [u32(NAMED_COLORS["blue"])]]
    safe = rows[("/plots/v/c1/safe", True)]
    assert [r["SeriesLines:colors"] for r in safe] == [
        [u32(NAMED_COLORS["blue"])],  # palette colour 0 happens to be blue
        [u32(NAMED_COLORS["red"])],
        [u32(NAMED_COLORS["blue"])],
    ]


def test_world_is_drawn_with_y_up(recording: Any) -> None:
    """Rerun's 2D view puts screen y down; the static transform on /world mirrors y, so a point further
    up the world (larger y) is drawn higher on screen, and a counter-clockwise lap stays counter-clockwise."""
    reader, rows = recording
    (tf,) = rows[("/world", True)]
    m = np.array(tf["Transform3D:mat3x3"]).reshape(3, 3).T  # Rerun stores mat3x3 column-major
    np.testing.assert_array_equal(m, np.diag([1.0, -1.0, 1.0]))

    def screen(xy: np.ndarray) -> np.ndarray:
        p = m @ np.r_[xy, 0.0]
        return np.array([p[0], p[1]])  # screen coordinates: x right, y down

    top, bottom = screen(np.array([0.0, 1.2])), screen(np.array([0.0, -1.2]))
    assert top[1] < bottom[1]  # the point with the larger world y is higher on screen
    # orientation: the signed area of the ring in screen coordinates with y flipped back (y up) is
    # positive, the same as in the world: the mirror of the view and of the transform cancel
    ring_xy = ring(1.0)
    scr = np.array([screen(p) for p in ring_xy])
    up = np.c_[scr[:, 0], -scr[:, 1]]
    area = 0.5 * np.sum(up[:, 0] * np.roll(up[:, 1], -1) - np.roll(up[:, 0], -1) * up[:, 1])
    assert area > 0
    # the track view is rooted above /world so that the transform applies, and shows only the world
    (bp,) = reader.blueprints()
    for ch in reader.stream(store=bp):
        (row,) = chunk_rows(ch)
        if row.get("ViewBlueprint:class_identifier") == ["2D"]:
            assert row["ViewBlueprint:space_origin"] == ["/"]
    contents = [
        r for ch in reader.stream(store=bp) for r in chunk_rows(ch) if any("+ /world/**" in str(v) for v in r.values())
    ]
    assert contents, "the 2D view's contents must include /world/**"


def test_per_barrier_values_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "b.rrd"
    kinds = ["obstacle", "obstacle", "car", "boundary", "boundary", "boundary"]
    with Viz.from_target(RerunTarget("save", path=str(path))) as v:
        for i in range(10):
            h = [0.1 * i, 0.2, float("inf"), 0.3 + i, 0.01 * i, -0.001]
            v.log_barriers(i * 0.1, "c1", kinds, h)
        with pytest.raises(ValueError, match="differ in length"):
            v.log_barriers(0.0, "c1", ["obstacle"], [1.0, 2.0])
        with pytest.raises(ValueError, match=r"unknown barrier kind\(s\) \['wall'\]"):
            v.log_barriers(0.0, "c1", ["wall"], [1.0])
    _, rows = read_back(path)

    def series(p: str) -> list[float]:
        got = sorted(rows[(p, False)], key=lambda r: r["sim_time"])
        return [r["Scalars:scalars"][0] for r in got]

    assert series("/plots/barriers/c1/obstacle/0") == pytest.approx([0.1 * i for i in range(10)])
    assert series("/plots/barriers/c1/obstacle/1") == pytest.approx([0.2] * 10)
    assert series("/plots/barriers/c1/boundary/0") == pytest.approx([0.3 + i for i in range(10)])
    assert series("/plots/barriers/c1/boundary/2") == pytest.approx([-0.001] * 10)
    assert ("/plots/barriers/c1/car/0", False) not in rows  # inf: an inert row is not plotted
    assert rows[("/plots/barriers/c1/boundary/1", True)][0]["SeriesLines:names"] == ["c1 boundary 1"]


def test_scenario_and_parameters_are_recording_properties(tmp_path: Path) -> None:
    import msgspec

    from common.config import load_scenario

    sc = msgspec.to_builtins(load_scenario("lab", ["controller.alpha_p=4.5"]))
    path = tmp_path / "m.rrd"
    with Viz.from_target(RerunTarget("save", path=str(path))) as v:
        v.log_metadata(sc, {"tool": "services.sim", "cars": 1})
    _, rows = read_back(path)
    (scen,) = rows[("/__properties/scenario", True)]
    assert scen["name"] == ["lab"] and json.loads(scen["json"][0]) == json.loads(json.dumps(sc))
    (ctrl,) = rows[("/__properties/controller", True)]
    assert ctrl["alpha_p"] == [4.5] and ctrl["mode"] == [sc["controller"]["mode"]]
    assert set(sc["controller"]) <= set(ctrl)
    (run,) = rows[("/__properties/run", True)]
    assert run["tool"] == ["services.sim"] and run["cars"] == [1]
    names = [r["RecordingInfo:name"] for r in rows[("/__properties", True)] if "RecordingInfo:name" in r]
    assert names == [["up2speed lab"]]


@pytest.mark.timeout(60)
def test_file_recordings_are_batched_into_few_large_chunks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A 30 s real-time run of 2 cars logged at 20 Hz, time-compressed 10x (3 s of wall time, 200 Hz, both
    flush ticks divided by 10): with the file batcher the file is >= 3x smaller than with Rerun's default
    200 ms tick, and holds the same rows. (7.8-8.2x alone; the default batcher's ticks are wall time, so on a
    loaded machine it writes fewer, larger chunks: 4.9x once in a full suite run.)"""
    import time

    import common.viz as viz_mod

    speedup = 10.0
    monkeypatch.setattr(viz_mod, "FILE_FLUSH_TICK_S", viz_mod.FILE_FLUSH_TICK_S / speedup)
    ours = Viz.from_target(RerunTarget("save", path=str(tmp_path / "ours.rrd")), recording_id="r")
    monkeypatch.setattr(viz_mod, "FILE_FLUSH_TICK_S", 0.2 / speedup)  # the SDK default tick and size
    monkeypatch.setattr(viz_mod, "FILE_FLUSH_BYTES", 2 * 1024 * 1024)
    old = Viz.from_target(RerunTarget("save", path=str(tmp_path / "old.rrd")), recording_id="r")
    period_s = 0.05 / speedup
    t0 = time.monotonic()
    for i in range(600):
        for v in (ours, old):
            for cid, color, phase in CARS:
                x, y, th = pose(i, phase)
                v.log_car(i * 0.05, cid, x, y, th, 0.05, (x + 0.1, y), color)
                v.log_control(i * 0.05, cid, 0.3, 0.4, 0.1, 0.2, 0.5, 0.0, "solved", np.zeros((1, 2)))
                v.log_latency(i * 0.05, f"{cid} total loop", 1.0)
        time.sleep(max(0.0, t0 + (i + 1) * period_s - time.monotonic()))
    ours.close()
    old.close()
    size_ours, size_old = (tmp_path / "ours.rrd").stat().st_size, (tmp_path / "old.rrd").stat().st_size
    print(f"\nrrd size: default batcher {size_old} B, file batcher {size_ours} B ({size_old / size_ours:.1f}x)")
    assert size_old >= 3 * size_ours, (size_old, size_ours)
    r_ours, r_old = read_back(tmp_path / "ours.rrd")[1], read_back(tmp_path / "old.rrd")[1]
    assert {k: len(v) for k, v in r_ours.items() if not k[1]} == {k: len(v) for k, v in r_old.items() if not k[1]}


def test_rerun_hz_flag() -> None:
    import argparse

    from common.cli import DEFAULT_RERUN_HZ, add_rerun_args

    p = argparse.ArgumentParser()
    add_rerun_args(p)
    assert p.parse_args([]).rerun_hz == DEFAULT_RERUN_HZ == 20.0
    assert p.parse_args(["--rerun-hz", "5", "--rerun", "save:x.rrd"]).rerun_hz == 5.0
    for bad in ("0", "nan", "fast", "5000"):
        with pytest.raises(SystemExit) as e:
            p.parse_args(["--rerun-hz", bad])
        assert e.value.code == 2
