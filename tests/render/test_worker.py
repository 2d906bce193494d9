"""The bridge in its own process: the in-process bridge's pixels, in order, and its errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from render.bridge import Bridge, BridgeConfig
from render.camera import CameraConfig
from render.errors import RenderError
from render.worker import BridgeWorker
from risk_plugin.sim.net import read_net_layout

SMALL = BridgeConfig(camera=CameraConfig(width_px=32, height_px=32))


def _traffic(make_vehicle, k: int) -> list:
    """Frame k of a little traffic: an ego and a foe driving east and north towards the junction."""
    return [make_vehicle("ego", 120.0 + 0.5 * k, 148.25, 90.0, color=(255, 255, 0, 255)),
            make_vehicle("foe", 151.75, 125.0 + 0.6 * k, 0.0),
            make_vehicle("third", 160.0 - 0.4 * k, 151.75, 270.0, color=(0, 0, 255, 255))]


@pytest.fixture(scope="module")
def worker(net_path: Path):
    with BridgeWorker(read_net_layout(net_path), SMALL) as w:
        yield w


def test_frames_in_flight_come_back_in_order_with_the_in_process_pixels(worker, net_path, make_vehicle) -> None:
    frames = [_traffic(make_vehicle, k) for k in range(6)]
    with Bridge(read_net_layout(net_path), SMALL) as local:
        expected = [local.tick(f, ["ego", "foe"]) for f in frames]
    assert worker.origin_xy == local.origin_xy
    tickets = [worker.submit(f, ["ego", "foe"]) for f in frames]  # all in flight before the first is read
    got = {t: worker.collect(t) for t in reversed(tickets)}  # the last asked first: it waits for all
    for t, want in zip(tickets, expected, strict=True):
        assert set(got[t]) == {"ego", "foe"} and set(got[t]["ego"]) == {"left", "dash", "right"}
        for vid in want:
            for cam in want[vid]:
                assert got[t][vid][cam].dtype == np.uint8 and np.array_equal(got[t][vid][cam], want[vid][cam])
    # something was drawn: the foe is in the ego's view, and the frames differ as the cars move
    assert not np.array_equal(got[tickets[0]]["ego"]["right"], got[tickets[-1]]["ego"]["right"])


def test_the_bridge_verbs_answer_after_the_frames_in_flight(worker, make_vehicle) -> None:
    t = worker.submit(_traffic(make_vehicle, 0), ["ego"])
    assert worker.sync(_traffic(make_vehicle, 1), ["ego"]) == {"ego", "foe", "third"}
    direct = worker.render("ego")
    assert set(direct) == {"left", "dash", "right"}
    assert set(worker.collect(t)) == {"ego"}  # the frame sent before is still there
    assert worker.tick(_traffic(make_vehicle, 1), ["ego"])["ego"]["dash"].shape == (32, 32, 3)


def test_an_error_in_the_worker_is_a_render_error_and_the_worker_goes_on(worker, make_vehicle) -> None:
    worker.sync(_traffic(make_vehicle, 0), ["ego"])
    with pytest.raises(RenderError, match="vehicle 'nobody' is not mirrored"):
        worker.render("nobody")
    with pytest.raises(RenderError, match="ticket 999 was never submitted"):
        worker.collect(999)
    assert set(worker.tick(_traffic(make_vehicle, 2), ["ego"])) == {"ego"}


def test_a_closed_worker_refuses_and_a_net_it_cannot_draw_is_one_error(net_path, tmp_path) -> None:
    w = BridgeWorker(read_net_layout(net_path), SMALL)
    pid = w._proc.pid
    w.close()
    w.close()  # idempotent
    with pytest.raises(RenderError, match="bridge is closed"):
        w.submit([], [])
    import os

    with pytest.raises(OSError):
        os.kill(pid, 0)  # the process is gone
    from render.scene import NetLayout

    with pytest.raises(RenderError, match="has no lane geometry"):
        BridgeWorker(NetLayout(path=str(tmp_path / "empty.net.xml"), lanes=(), junctions=()), SMALL)


def test_many_big_frames_in_flight_do_not_deadlock_and_only_the_states_in_range_are_sent(worker, make_vehicle) -> None:
    """Fifty frames of 600 vehicles submitted before any is fetched: the requests and the pictures
    (20 vehicles x 3 cameras a frame) outgrow the socket's buffers; the replies are read as they come,
    so neither side waits for the other. Vehicles beyond range_m of every drawn one are not sent."""
    import threading

    cars = [make_vehicle(f"v{i}", 100.0 + 2.5 * (i % 40), 140.0 + 2.5 * (i // 40), 90.0) for i in range(600)]
    far = [make_vehicle(f"far{i}", 5000.0 + i, 5000.0, 0.0) for i in range(200)]
    egos = [f"v{i}" for i in range(0, 600, 30)]
    sent: list[int] = []
    original = worker._send

    def counting(request):
        if request[0] == "frame":
            sent.append(len(request[1]))
        original(request)

    worker._send = counting
    got: dict = {}

    def go() -> None:
        tickets = [worker.submit(cars + far, egos) for _ in range(50)]
        got.update({t: worker.collect(t) for t in tickets})

    try:
        t = threading.Thread(target=go, daemon=True)
        t.start()
        t.join(timeout=120)
        assert not t.is_alive(), "the worker and its caller waited for each other"
    finally:
        worker._send = original
    assert len(got) == 50 and all(set(frame) == set(egos) for frame in got.values())
    assert sent == [600] * 50  # the 200 far away stay home
