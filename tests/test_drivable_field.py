"""metrics.drivable_field: the drivable-area SDF agrees with the devkit's 10 px/m mask."""

import numpy as np
import pytest

from common.errors import MetricsError
from metrics import offroad
from metrics.drivable_field import clear_field_cache, drivable_field
from tests.test_metrics_offroad import AREAS, CANVAS, HOLES, write_map


@pytest.fixture(scope="module")
def field_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("field_maps")
    for name in CANVAS:
        write_map(root, name)
    yield root
    clear_field_cache()
    offroad.clear_mask_cache()


@pytest.mark.parametrize("map_name", sorted(CANVAS))
def test_sign_matches_the_devkit_mask(field_root, map_name):
    field = drivable_field(field_root, map_name, resolution=0.5)
    mask = offroad.drivable_mask(field_root, map_name)
    rng = np.random.default_rng(0)
    x0 = min(b[0] for b in AREAS[map_name]) - 20
    x1 = max(b[2] for b in AREAS[map_name]) + 20
    y0 = min(b[1] for b in AREAS[map_name]) - 20
    y1 = max(b[3] for b in AREAS[map_name]) + 20
    pts = np.stack(
        [rng.uniform(max(x0, 0.5), x1, 50_000), rng.uniform(max(y0, 0.5), y1, 50_000)], -1
    )
    sdf = field.sample(pts)
    drivable = mask.lookup((pts[:, 1] * 10).astype(int), (pts[:, 0] * 10).astype(int))
    clear = np.abs(sdf) > 1.0  # cell-sized disagreement at the boundary is expected
    assert clear.mean() > 0.8
    assert np.array_equal(sdf[clear] < 0, drivable[clear])


def test_distances_in_metres(field_root):
    """Inside the onenorth hole (40 m wide) the centre is ~20 m from the drivable ring; far
    outside every area the value grows with the distance up to the margin."""
    field = drivable_field(field_root, "singapore-onenorth", resolution=0.5, margin=30.0)
    hx0, hy0, hx1, hy1 = HOLES["singapore-onenorth"][0]
    centre = np.array([[(hx0 + hx1) / 2, (hy0 + hy1) / 2]])
    assert field.sample(centre)[0] == pytest.approx(20.0, abs=0.6)
    x0, y0, x1, y1 = AREAS["singapore-onenorth"][0]
    assert field.sample(np.array([[(x0 + x1) / 2 - 45, y0 + 5]]))[0] < -4.0  # inside the ring
    assert field.sample(np.array([[x1 + 10.0, (y0 + y1) / 2]]))[0] == pytest.approx(10.0, abs=0.6)
    assert field.sample(np.array([[x1 + 500.0, (y0 + y1) / 2]]))[0] >= 29.0  # edge value


def test_bad_resolution(field_root):
    with pytest.raises(MetricsError, match="resolution"):
        drivable_field(field_root, "boston-seaport", resolution=0.0)
