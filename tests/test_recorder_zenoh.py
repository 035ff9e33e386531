"""Record and replay over real Zenoh on loopback: a real-time 2-car run recorded to MCAP, replayed into a
fresh controller (which solves the replayed states and publishes commands) and converted to Rerun."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _helpers import free_port

from common import keys
from common.bus import open_bus
from common.messages import CarCommand, CarState, Decoder, TimingRecord
from services.controller.service import ControllerNode, ControllerServiceConfig
from services.recorder.mcap_log import read_session

pytestmark = pytest.mark.zenoh
REPO = Path(__file__).resolve().parent.parent


def py(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, *args], cwd=REPO, env=env, text=True, **kw)


def wait_for_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> None:
    """Read ``proc``'s stdout until a line contains ``needle`` (the process is then ready)."""
    end = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if needle in line:
            return
        if not line and proc.poll() is not None:
            break
    pytest.fail(f"{needle!r} not printed within {timeout_s} s (exit {proc.poll()})")


@pytest.mark.timeout(150)
def test_record_a_real_time_run_replay_it_into_a_fresh_controller_and_into_rerun(tmp_path: Path) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    mcap = tmp_path / "run.mcap"
    procs: list[subprocess.Popen] = []
    try:
        # 1. record a real-time 2-car run (the sim spawns both controllers)
        rec = py("-m", "services.recorder", "record", "--out", str(mcap), "--connect", ep, "--listen",
                 "tcp/127.0.0.1:0", stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
        procs.append(rec)
        wait_for_line(rec, "recording up2speed/**", 20)
        s_json = tmp_path / "s.json"
        sim = py("-m", "services.sim", "--cars", "2", "--duration", "5", "--listen", ep, "--connect", ep,
                 "--summary", str(s_json), "--quiet", stderr=subprocess.PIPE)  # fmt: skip
        procs.append(sim)
        _, err = sim.communicate(timeout=80)
        assert sim.returncode == 3, err  # 5 s: the lap is not done
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)
        out, err = rec.communicate(timeout=20)
        assert rec.returncode == 130, err  # Ctrl-C, and the file is complete
        summary = json.loads(s_json.read_text())
        msgs = list(read_session(mcap))
        states = {c: [m.message for m in msgs if m.key == keys.car_state(c)] for c in ("car1", "car2")}
        cmds = {c: [m.message for m in msgs if m.key == keys.car_cmd(c)] for c in ("car1", "car2")}
        timings = [m for m in msgs if isinstance(m.message, TimingRecord)]
        for c in ("car1", "car2"):
            applied = summary["cars"][c]["commands_applied"]
            assert applied > 300 and len(states[c]) > 400  # 5 s at 100 Hz
            assert all(isinstance(s, CarState) for s in states[c]) and all(isinstance(m, CarCommand) for m in cmds[c])
            assert len(cmds[c]) >= 0.98 * applied  # what the sim applied, the recorder saw
            assert [s.seq for s in states[c]] == sorted(s.seq for s in states[c])  # in receive order
        assert len(timings) >= 0.98 * sum(summary["cars"][c]["commands_applied"] for c in ("car1", "car2"))
        assert any(m.key == keys.world_scenario() for m in msgs)
        recv = np.array([m.log_time_ns for m in msgs])
        assert np.all(np.diff(recv) >= 0) and (recv[-1] - recv[0]) / 1e9 > 4.5

        # 2. replay the states and the scenario into a fresh controller for car1 on another bus, 2x speed
        ep2 = f"tcp/127.0.0.1:{free_port()}"
        got: list[CarCommand] = []
        dec = Decoder(CarCommand)
        with open_bus(listen=[ep2], connect=[], name="fresh") as bus:
            node = ControllerNode(bus, ControllerServiceConfig("car1"))
            node.start()
            bus.subscribe(keys.car_cmd("car1"), lambda k, p: (c := dec.decode(p)) is not None and got.append(c))
            stop = threading.Event()

            def tick() -> None:
                while not stop.wait(0.005):
                    node.tick()

            ticker = threading.Thread(target=tick, daemon=True)
            ticker.start()
            rep = py("-m", "services.recorder", "replay", str(mcap), "--speed", "2", "--keys", "up2speed/car/*/state",
                     "--keys", "up2speed/world/scenario", "--connect", ep2, "--listen", "tcp/127.0.0.1:0",
                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
            procs.append(rep)
            out, err = rep.communicate(timeout=60)
            assert rep.returncode == 0, err
            time.sleep(0.3)
            stop.set()
            ticker.join(2)
            node.close()
        n_states = len(states["car1"])
        n_scen = sum(m.key == keys.world_scenario() for m in msgs)
        assert f"replayed {n_states + len(states['car2']) + n_scen} messages" in out
        solved = [c for c in got if c.status == "solved"]
        # The re-stamped states are fresh to the new controller: from its first answer on (it builds its
        # controller from the replayed scenario meanwhile, the states queued behind that arriving stale), it
        # solves (nearly) every one of them.
        first = min(c.state_seq for c in solved)
        n_after = sum(s.seq >= first for s in states["car1"])
        assert n_after >= 0.7 * n_states, (n_after, n_states)
        assert len({c.state_seq for c in solved}) >= 0.95 * n_after, (len(solved), n_after, node.stale_stops)
        # and it commands what the session's controller commanded for the same states (the same logic;
        # only the timing of the prediction differs, replayed at 2x on another bus)
        orig = {c.state_seq: c for c in cmds["car1"] if c.status == "solved"}
        pairs = [(orig[c.state_seq], c) for c in solved if c.state_seq in orig]
        assert len(pairs) >= 0.8 * n_after
        dv = np.array([abs(a.v_mps - b.v_mps) for a, b in pairs])
        dd = np.array([abs(a.delta_rad - b.delta_rad) for a, b in pairs])
        assert np.median(dv) < 0.01 and np.median(dd) < 0.01, (np.median(dv), np.median(dd))

        # 3. the same file as a Rerun recording
        from rerun.chunk import RrdReader

        rrd = tmp_path / "run.rrd"
        conv = subprocess.run([sys.executable, "-m", "services.recorder", "to-rerun", str(mcap), "--out", str(rrd)],
                              cwd=REPO, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert conv.returncode == 0, conv.stderr
        rows: dict[str, int] = {}
        for ch in RrdReader(rrd).stream():
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + (0 if ch.is_static else ch.num_rows)
        assert {"/world/track/left", "/world/obstacles", "/__properties/scenario"} <= set(rows)
        for c in ("car1", "car2"):
            assert rows[f"/world/cars/{c}/body"] >= 90 and rows[f"/plots/v/{c}/safe"] >= 90  # 20 Hz over 5 s
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
