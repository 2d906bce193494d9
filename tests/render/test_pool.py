"""Body pool: bodies are reused, bounded, parked out of sight, and recoloured only on change."""
from __future__ import annotations

import pybullet as p
import pytest

from render.errors import RenderError
from render.pool import PARK_POSITION, BodyPool, PoolConfig, car_parts


@pytest.fixture()
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(physicsClientId=cid)


def test_car_parts_hand_numbers() -> None:
    (chassis_half, chassis_c), (cabin_half, cabin_c) = car_parts(4.0, 2.0, 1.5)
    assert chassis_half == pytest.approx((2.0, 1.0, 0.45)) and chassis_c == pytest.approx((0.0, 0.0, 0.45))
    assert cabin_half == pytest.approx((1.0, 0.9, 0.3)) and cabin_c == pytest.approx((-0.4, 0.0, 1.2))


def test_reuse_by_size_class(client: int) -> None:
    pool = BodyPool(client)
    a = pool.acquire("a", 4.0, 2.0, 1.5)
    assert pool.acquire("a", 4.02, 2.0, 1.5) == a  # same 0.1 m class, same body
    pool.release("a")
    assert p.getBasePositionAndOrientation(a, physicsClientId=client)[0] == pytest.approx(PARK_POSITION)
    assert pool.acquire("b", 4.0, 2.0, 1.5) == a  # a newcomer of the same size takes the parked body
    truck = pool.acquire("t", 7.1, 2.4, 2.4)
    assert truck != a and pool.n_bodies == 2
    # a vehicle that changes size class moves to a new body; the old one is freed
    c = pool.acquire("b", 7.1, 2.4, 2.4)
    assert c not in (a, truck) and pool.n_bodies == 3
    assert pool.acquire("d", 4.0, 2.0, 1.5) == a


def test_cap_and_churn_keep_body_count_constant(client: int) -> None:
    pool = BodyPool(client, PoolConfig(max_bodies=12))
    sizes = [(4.5, 1.8, 1.5), (7.1, 2.4, 2.4), (2.2, 0.9, 1.5)]
    counts = []
    for step in range(600):  # a sliding window of 9 ids: one leaves and one enters every step
        window = range(step, step + 9)
        pool.release_all_except({f"v{i}" for i in window})
        for i in window:
            assert pool.acquire(f"v{i}", *sizes[i % 3]) is not None
        counts.append(p.getNumBodies(physicsClientId=client))
    assert counts[0] == 9 and max(counts) <= 12
    assert counts[-1] == counts[20]  # bounded and flat: nothing created after the first steps
    assert pool.n_bodies == counts[-1]


def test_exhausted_pool_returns_none(client: int) -> None:
    pool = BodyPool(client, PoolConfig(max_bodies=2))
    assert pool.acquire("a", 4, 2, 1.5) is not None and pool.acquire("b", 4, 2, 1.5) is not None
    assert pool.acquire("c", 4, 2, 1.5) is None
    assert p.getNumBodies(physicsClientId=client) == 2


def test_colour_changes_both_parts(client: int) -> None:
    """Seen from above, the chassis shows the colour and the cabin 0.7 of it (getVisualShapeData
    misreports per-part colours, so the rendered pixels are the ground truth)."""
    import numpy as np

    pool = BodyPool(client)
    body = pool.acquire("a", 4.0, 2.0, 1.5)
    pool.place(body, 0.0, 0.0, 0.0, 0.0)
    pool.set_colour(body, (1.0, 0.0, 0.0, 1.0))
    view = p.computeViewMatrix([0.01, 0.0, 20.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    proj = p.computeProjectionMatrixFOV(30.0, 1.0, 0.1, 100.0)

    def reds() -> list[int]:
        rgba = p.getCameraImage(32, 32, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=client)[2]
        pixels = np.asarray(rgba, dtype=np.uint8).reshape(-1, 4)[:, :3]
        return sorted({int(px[0]) for px in pixels if px[0] > 0 and px[1] == 0 and px[2] == 0})

    assert reds() == [], "an acquired body stays switched off until shown"
    pool.show(body, True)
    got = reds()
    assert len(got) == 2 and got[0] / got[1] == pytest.approx(0.7, abs=0.01)
    pool.show(body, False)  # alpha 0: not drawn at all, though in full view
    assert reds() == []
    pool.set_colour(body, (0.0, 1.0, 0.0, 1.0))  # recoloured while off: stays off ...
    assert reds() == [] and not pool.is_shown(body)
    pool.show(body, True)  # ... and comes back in red's place as green
    assert reds() == []
    pool.set_colour(body, (1.0, 0.0, 0.0, 1.0))
    assert len(reds()) == 2
    pool.release("a")  # parked: off as well
    assert not pool.is_shown(body)


@pytest.mark.parametrize("kwargs", [{"max_bodies": 0}, {"resolution_m": 0.0}])
def test_bad_pool_config(kwargs: dict) -> None:
    with pytest.raises(RenderError):
        PoolConfig(**kwargs)


def test_bad_dimensions(client: int) -> None:
    with pytest.raises(RenderError, match="positive"):
        BodyPool(client).acquire("a", 0.0, 2.0, 1.5)
