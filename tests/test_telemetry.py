"""Telemetry: published without blocking, newest-first, scan decimated."""

import time

import numpy as np

from conftest import realtime_bars
from shared.keys import CarKeys
from shared.messages import Telemetry, decode_telemetry
from vehicle.telemetry import TelemetryPublisher

from wire_util import sessions, wait_until

CAR = CarKeys("lab", "car1")


def record(step, scan=None):
    return Telemetry("car1", step, time.time(), (1.0, 2.0, 0.1), 2.0, 0.2, 0.1, step % 2 == 0, 4,
                     scan=np.arange(1080, dtype=np.float32) if scan is None else scan,
                     scan_angle_min=-2.35, scan_angle_increment=0.00436)


@realtime_bars
def test_telemetry_reaches_a_viewer_with_the_scan_decimated(tmp_path, bars):
    got = []
    with sessions(tmp_path) as (viewer_s, actor_s):
        sub = viewer_s.declare_subscriber(CAR.telemetry, lambda s: got.append(decode_telemetry(s.payload.to_bytes())))
        with TelemetryPublisher(actor_s, CAR, scan_decimation=4) as tel:
            wait_until(lambda: tel.listening, what="the viewer")
            worst = 0.0
            for step in range(20):
                start = time.perf_counter()
                tel.publish(record(step))
                worst = max(worst, time.perf_counter() - start)
                time.sleep(0.02)
            wait_until(lambda: got and got[-1].step == 19, what="the last record")
        sub.undeclare()
    assert worst < (0.005 if bars else 0.5), f"publish took {worst * 1e3:.2f} ms"   # DROP-congested: never waits
    t = got[-1]
    assert len(t.scan) == 270 and t.scan[1] == 4.0 and abs(t.scan_angle_increment - 4 * 0.00436) < 1e-12
    assert [r.step for r in got] == sorted(r.step for r in got)


@realtime_bars
def test_publish_without_viewers_costs_nothing_and_never_blocks(tmp_path, bars):
    with sessions(tmp_path) as (_, actor_s):
        records = [record(step) for step in range(2000)]
        with TelemetryPublisher(actor_s, CAR) as tel:
            start = time.perf_counter()
            for r in records:
                tel.publish(r)
            per_record = (time.perf_counter() - start) / len(records)
            assert per_record < (20e-6 if bars else 200e-6), per_record     # a deque append; a network put: ms
            wait_until(lambda: tel.published > 0, what="the publisher thread to run")
            assert tel.errors == 0
