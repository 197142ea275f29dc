"""Occupancy grids from images: thresholds, alpha, cell <-> world convention, wire round trip."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from lmsim_zenoh.planning.occupancy import OccupancyGrid
from lmsim_zenoh.wire.protocol import Grid

REF_MAPS = Path(__file__).resolve().parents[2] / "shared" / "reference" / "maps"
if not REF_MAPS.is_dir():
    REF_MAPS = Path("/work/shared/reference/maps")
OUR_MAPS = Path(__file__).resolve().parents[1] / "configs" / "maps"

needs_ref = pytest.mark.skipif(not REF_MAPS.is_dir(), reason="reference maps not present")


def test_cell_world_round_trip():
    g = OccupancyGrid.blank(10.0, 150)
    res = g.resolution
    assert res == pytest.approx(20.0 / 150)
    assert g.cell_to_world(0, 0) == pytest.approx((-10 + res / 2, 10 - res / 2))  # row 0 is the top
    assert g.cell_to_world(149, 149) == pytest.approx((10 - res / 2, -10 + res / 2))
    rng = np.random.default_rng(0)
    for r, c in rng.integers(0, 150, size=(200, 2)):
        assert g.world_to_cell(*g.cell_to_world(int(r), int(c))) == (r, c)
    for x, y in rng.uniform(-9.99, 9.99, size=(200, 2)):
        cx, cy = g.cell_to_world(*g.world_to_cell(x, y))
        assert abs(cx - x) <= res / 2 + 1e-9 and abs(cy - y) <= res / 2 + 1e-9
    assert not g.in_bounds(*g.world_to_cell(10.01, 0.0))
    assert g.is_occupied(10.5, 0.0)  # off the map counts as occupied
    assert not g.is_occupied(0.0, 0.0)


def test_threshold_orientation_and_inflation():
    img = np.full((300, 300), 255, np.uint8)
    img[0:30, 0:30] = 0  # top-left block -> large y, small x
    g = OccupancyGrid.from_image(img, bound=10.0, size=150, balloon=2)
    assert g.is_occupied(-9.5, 9.5, inflated=False)
    assert not g.is_occupied(-9.5, -9.5, inflated=False)
    assert g.raw.sum() == 15 * 15
    assert g.inflated.sum() > g.raw.sum() and not g.inflated[20:, 20:].any()
    assert g.inflated[:15, 15:17].all() and not g.inflated[:15, 18].any()  # 2 cells of ballooning
    assert OccupancyGrid.from_image(img, balloon=0).inflated.sum() == g.raw.sum()


def test_alpha_counts_as_white(tmp_path):
    rgba = np.zeros((100, 100, 4), np.uint8)  # black everywhere ...
    rgba[:, :50, 3] = 255  # ... but only the left half is opaque
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), rgba)
    g = OccupancyGrid.from_image(p, size=50, balloon=0)
    assert g.raw[:, :25].all() and not g.raw[:, 25:].any()


def test_msg_round_trip():
    g = OccupancyGrid.from_image(OUR_MAPS / "building.png")
    msg = g.to_msg()
    assert isinstance(msg, Grid) and msg.rows == msg.cols == 150
    assert msg.origin == (-10.0, -10.0) and msg.resolution == pytest.approx(20 / 150)
    back = OccupancyGrid.from_msg(Grid.from_wire(msg.to_wire()))
    assert back.bound == pytest.approx(10.0)
    assert np.array_equal(back.raw, g.raw) and np.array_equal(back.inflated, g.inflated)
    assert back.image_png == g.image_png and g.image_png[:4] == b"\x89PNG"


@needs_ref
def test_reference_images():
    blank = OccupancyGrid.from_image(REF_MAPS / "blank.jpg")
    assert blank.occupied_fraction() == 0.0
    b1 = OccupancyGrid.from_image(REF_MAPS / "building1.png")
    assert 0.03 < b1.occupied_fraction() < 0.2  # thin walls
    assert b1.occupied_fraction(inflated=True) > 2 * b1.occupied_fraction()
    igvc = OccupancyGrid.from_image(REF_MAPS / "igvc1.png")
    assert 0.5 < igvc.occupied_fraction() < 0.85  # green outside is occupied, the grey track free
    assert not igvc.is_occupied(0.0, -8.5)  # the reference's start pose is on the track
    # The same image with a transparent outer frame: transparent pixels count as white (free).
    rgba = cv2.imread(str(REF_MAPS / "igvc1.png"), cv2.IMREAD_UNCHANGED)
    assert rgba.shape[2] == 4
    rgba[:20, :, 3] = 0
    g = OccupancyGrid.from_image(rgba, balloon=0)
    assert not g.raw[:8].any() and g.raw[10:].mean() > 0.5


def test_our_maps():
    assert OccupancyGrid.from_image(OUR_MAPS / "blank.png").occupied_fraction() == 0.0
    b = OccupancyGrid.from_image(OUR_MAPS / "building.png")
    assert 0.05 < b.occupied_fraction() < 0.25
    t = OccupancyGrid.from_image(OUR_MAPS / "track.png")
    assert 0.5 < t.occupied_fraction() < 0.85
