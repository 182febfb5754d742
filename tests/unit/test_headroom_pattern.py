"""The headroom search's pattern (rehab.headroom_pattern): the fixed law's command rewritten in
the cake arc's frame — along the arc scaled in time, across it only a wall, vertically scaled."""

import math

import numpy as np
import pytest

from rehab.headroom_pattern import ArcPattern, arc_frame

CENTRE, R = (-0.06, 0.0), 0.06


def _pattern(**kw) -> ArcPattern:
    base = dict(center_m=CENTRE, radius_m=R, tangential_knots_s=(2.0, 3.0), tangential_scale=(0.0, 1.0),
                vertical_knots_s=(0.0, 6.0), vertical_scale=(0.5, 0.5), wall_m=0.007, wall_stiffness_n_m=3000.0)
    return ArcPattern(**{**base, **kw})


def test_the_frame_at_the_arcs_start_and_half_way_round():
    tangent, normal, distance = arc_frame(CENTRE, R, (0.0, 0.0, -0.02))
    assert np.allclose(tangent, (0, 1, 0)) and np.allclose(normal, (1, 0, 0)) and distance == pytest.approx(0)
    half = (CENTRE[0] + (R - 0.004) * math.cos(math.pi / 4), (R - 0.004) * math.sin(math.pi / 4), 0.0)
    tangent, normal, distance = arc_frame(CENTRE, R, half)
    s = math.sqrt(0.5)
    assert np.allclose(tangent, (-s, s, 0)) and np.allclose(normal, (s, s, 0))
    assert distance == pytest.approx(-0.004)  # 4 mm inside the arc


def test_the_wall_pushes_toward_the_arc_only_beyond_its_distance():
    p = _pattern()
    assert p.wall_force_n(0.0) == 0.0 and p.wall_force_n(0.0069) == 0.0 and p.wall_force_n(-0.007) == 0.0
    assert p.wall_force_n(0.009) == pytest.approx(-6.0)   # 2 mm outside the wall: inward, 3000 N/m
    assert p.wall_force_n(-0.008) == pytest.approx(3.0)   # 1 mm inside it: outward


def test_along_the_arc_the_fixed_command_is_scaled_in_time_and_across_it_replaced_by_the_wall():
    p = _pattern()
    at_start = (0.0, 0.0, -0.02)  # tangent +y, normal +x
    fixed = (0.8, 2.0, -1.0)      # 0.8 N outward, 2 N along the arc, 1 N down
    assert p(1.0, fixed, at_start) == pytest.approx((0.0, 0.0, -0.5))  # before the first knot: its scale (0)
    assert p(2.5, fixed, at_start) == pytest.approx((0.0, 1.0, -0.5))  # half-way between the knots
    assert p(9.0, fixed, at_start) == pytest.approx((0.0, 2.0, -0.5))  # after the last: held
    inside = (-0.01, 0.0, -0.02)  # 10 mm inside the arc at its start: the wall's 3 mm
    assert p(9.0, fixed, inside) == pytest.approx((9.0, 2.0, -0.5))


@pytest.mark.parametrize("bad", [
    dict(tangential_knots_s=(), tangential_scale=()),
    dict(tangential_knots_s=(2.0, 3.0), tangential_scale=(1.0,)),
    dict(vertical_knots_s=(3.0, 2.0), vertical_scale=(1.0, 1.0)),
    dict(tangential_scale=(-0.1, 1.0)),
    dict(vertical_scale=(float("nan"), 1.0)),
    dict(wall_m=-0.001),
    dict(radius_m=0.0),
])
def test_a_pattern_that_cannot_be_applied_is_refused(bad):
    with pytest.raises(ValueError):
        _pattern(**bad)
