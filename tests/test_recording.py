"""Recordings made by the commands, read back with rerun's own reader: `viable view`
against a telemetry publisher, `viable kernel show --rrd`, and a real `viable train
--sim` run whose recording holds one intervention marker per intervention."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

pytest.importorskip("rerun")

from rerun.chunk import RrdReader  # noqa: E402

from kernels import KernelParams, build_kernel, save_kernel  # noqa: E402
from learner.distributed import DistributedConfig, LocalRun  # noqa: E402
from shared.builtin_track import builtin_track  # noqa: E402
from shared.keys import CarKeys, FleetKeys  # noqa: E402
from shared.messages import (LearnerReport, MessageError, decode_learner_stats, encode_learner_stats,  # noqa: E402
                             encode_telemetry)
from conftest import SMALL_RACE  # noqa: E402
from tests.test_recorder import telemetry, temporal_rows  # noqa: E402
from tests.processes import terminate  # noqa: E402
from tests.wire_util import endpoint, listen_config, sessions, wait_until  # noqa: E402
from learner.recorder import FleetSubscription, Recorder  # noqa: E402
from shared.presence import Presence  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def viable(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "viable", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_view_records_every_car_of_a_fleet_from_a_telemetry_publisher(tmp_path):
    rrd = tmp_path / "view.rrd"
    interventions = {"car0": 0, "car1": 0}
    with zenoh.open(listen_config(tmp_path)) as s:
        proc = viable("view", "--connect", endpoint(tmp_path), "--fleet", "lab", "--rrd", str(rrd), "--json")
        try:
            pubs = {car: s.declare_publisher(CarKeys("lab", car).telemetry) for car in interventions}
            learner = s.declare_publisher(FleetKeys("lab").learner_stats)
            wait_until(lambda: all(p.matching_status.matching for p in [*pubs.values(), learner]), timeout=30,
                       what="viable view to subscribe")
            for step in range(40):
                for car, pub in pubs.items():
                    hit = (step + len(car) * (car == "car1")) % 6 == 0
                    interventions[car] += hit
                    pub.put(encode_telemetry(telemetry(car, step, hit)))
                if step % 10 == 0:
                    learner.put(encode_learner_stats(LearnerReport(time.time(), step * 8, 900.0, step * 2, step * 2,
                                                                   step // 10, None if step == 0 else 0.5, -0.2, -1.5)))
                time.sleep(0.002)
            pubs["car0"].put(b"\x93not telemetry")
            time.sleep(0.5)
        finally:
            out, err = terminate(proc, timeout=30)
    assert proc.returncode == 0, err[-2000:]
    result = json.loads(out)
    assert result["frames"] == 80 and result["log_errors"] == 0
    assert result["interventions"] == sum(interventions.values())
    assert sum(result["rejected"].values()) == 1 and result["learner_rows"] == 4
    assert temporal_rows(rrd, "/learner/q") == 4 and temporal_rows(rrd, "/learner/critic_loss") == 3
    for car, n in interventions.items():
        assert temporal_rows(rrd, f"/map/cars/{car}/pose") == 40
        assert temporal_rows(rrd, f"/map/history/{car}/interventions") == n
    entities = {c.entity_path for c in RrdReader(str(rrd)).stream()}
    assert {"/map/occupancy", "/map/centerline"} <= entities


def test_a_recorder_announces_itself_to_the_cars_it_records(tmp_path):
    """A recorded run's car waits for the recorder's liveliness token, not for any
    subscriber of its telemetry (the learner's matches too): the token is there while the
    subscription is, for every car of the fleet, or for the cars named."""
    with sessions(tmp_path) as (rec_s, car_s), Recorder(builtin_track()) as rec:
        seen = {car: Presence(car_s, CarKeys("lab", car).alive_recorder) for car in ("car0", "car1")}
        feed = FleetSubscription(rec_s, FleetKeys("lab"), rec)
        wait_until(lambda: all(seen.values()), what="the recorder's token")
        feed.close()
        wait_until(lambda: not any(seen.values()), what="the token to go")
        only = FleetSubscription(rec_s, FleetKeys("lab"), rec, cars=["car1"])
        wait_until(lambda: bool(seen["car1"]), what="car1's recorder token")
        assert not seen["car0"]
        only.close()
        for p in seen.values():
            p.close()


def test_learner_stats_round_trip_and_refuse_bad_fields():
    report = LearnerReport(1.5, 800, 1234.5, 2000, 1990, 17, float("nan"), -0.25, -3.0)
    back = decode_learner_stats(encode_learner_stats(report))
    assert back.critic_loss is None and back.q == -3.0 and back.updates == 800 and back.policy_version == 17
    import msgpack
    good = msgpack.unpackb(encode_learner_stats(report))
    for change, reason in (({"updates": -1}, "range"), ({"q": float("inf")}, "non-finite"),
                           ({"time": "now"}, "type"), ({"extra": 1}, "field"), ({"kind": "telemetry"}, "kind")):
        with pytest.raises(MessageError) as e:
            decode_learner_stats(msgpack.packb({**good, **change}))
        assert e.value.reason == reason
    with pytest.raises(MessageError):
        decode_learner_stats(b"x" * 1000)


def test_view_refuses_bad_input_in_one_line(tmp_path):
    (tmp_path / "a-file").write_text("")
    for args in (("--rrd", str(tmp_path / "x.rrd")),                                      # no Zenoh
                 ("--connect", endpoint(tmp_path)),                                      # no sink
                 ("--connect", endpoint(tmp_path), "--rrd", "x.rrd", "--fleet", "a/b"),  # bad fleet
                 ("--connect", endpoint(tmp_path), "--rrd", "x.rrd", "--map", str(tmp_path / "no.yaml")),
                 ("--connect", endpoint(tmp_path), "--rrd", str(tmp_path / "a-file" / "x.rrd"))):    # not a folder
        proc = viable("view", *args)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, (args, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("viable view: error"), err


def test_kernel_show_rrd_logs_every_heading(tmp_path):
    kernel = build_kernel(builtin_track(), KernelParams.paper(cells_per_m=10, headings=16, modes=5))
    path, rrd = tmp_path / "k.kernel", tmp_path / "k.rrd"
    save_kernel(kernel, path)
    proc = viable("kernel", "show", str(path), "--rrd", str(rrd), "--json")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    result = json.loads(out)
    assert result["stride"] == 1 and result["points"] == kernel.safe_states      # one point per safe (cell, heading)
    chunks = list(RrdReader(str(rrd)).stream())
    cloud = [c for c in chunks if c.entity_path == "/kernel/safe_set"]
    assert cloud and cloud[0].is_static
    slices = [c for c in chunks if c.entity_path == "/kernel/slice"]
    assert sum(c.num_rows for c in slices) == 16 and all("heading_bin" in c.timeline_names for c in slices)


def test_a_racing_training_run_records_one_marker_per_intervention_its_speeds_and_the_envelope(tmp_path):
    """A distributed racing run (`viable train --sim --race`'s) under a small racing
    kernel: the policy takes the kernel's speed range, and the recording has the car's
    speeds and the kernel's speed envelope beside everything a steering run records.
    The car starts once the learner and the recorder are up, and drives once its telemetry
    reaches the recorder (LocalRun's cars wait for it), so every step it drives is in the
    recording."""
    kernel = tmp_path / "race.kernel"
    save_kernel(build_kernel(builtin_track(), SMALL_RACE), kernel)
    run = LocalRun(DistributedConfig.from_recipe("race", steps=200, speedup=4.0, clean_laps=0, eval_laps=0,
                                                 kernel=str(kernel)), tmp_path / "run")
    assert run.cfg.train.td3.speeds == (2.0, 3.5), "the policy's speed range is the kernel's"
    tmp_path = tmp_path / "run"
    try:
        run.start_learner()
        run.start_recorder()
        deadline = time.monotonic() + 120
        up: set = set()
        while up != {"learner", "recorder"}:
            up |= {who for who, _ in run.poll(0.2)}
            assert run.process("learner").is_alive() and run.process("recorder").is_alive()
            assert time.monotonic() < deadline, f"only {up} started"
        run.start_actor(0)
        while run.cars_running() and time.monotonic() < deadline + 60:
            run.poll(0.2)
        assert run.stop("learner") == 0 and run.stop("recorder") == 0
    finally:
        run.close()
    actor = json.loads((tmp_path / "actors" / "car0.json").read_text())
    recording = json.loads((tmp_path / "recording.json").read_text())
    rrd = tmp_path / "recording.rrd"
    chunks = list(RrdReader(str(rrd)).stream())
    entities = {c.entity_path for c in chunks}
    for entity in ("/map/occupancy", "/map/centerline", "/map/cars/car0/pose", "/map/cars/car0/scan",
                   "/map/cars/car0/trail", "/map/history/car0/path", "/plots/steering/car0/agent",
                   "/plots/steering/car0/applied", "/plots/reward_per_20/car0", "/plots/policy_version/car0",
                   "/plots/policy_lag/car0", "/learner/buffer_size", "/learner/updates_per_s", "/learner/q",
                   "/plots/speed/car0/agent", "/plots/speed/car0/applied", "/map/speed_envelope"):
        assert entity in entities, entity
    timelines = set().union(*(c.timeline_names for c in chunks if c.entity_path == "/map/cars/car0/pose"))
    assert {"step", "wall"} <= timelines
    assert recording["missed"] == 0 and recording["errors"] == 0 and not recording["rejected"]
    assert temporal_rows(rrd, "/map/cars/car0/pose") == actor["steps"]      # every step arrived
    assert actor["interventions"] > 0
    assert temporal_rows(rrd, "/map/history/car0/interventions") == actor["interventions"]
    assert temporal_rows(rrd, "/plots/policy_lag/car0") > 0 and temporal_rows(rrd, "/learner/q") > 0
