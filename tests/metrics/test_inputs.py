"""Input validation: wrong shapes, NaN, mismatched lengths and unknown types are refused, naming the field."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from metric_helpers import T, const_ego, objects_from, straight_map
from simdrive.metrics import EgoStates, FrameInputs, InputError, MapGeometry, Objects, Reference


def test_ego_refuses_mismatched_lengths():
    with pytest.raises(InputError) as info:
        EgoStates(x=np.zeros(41), y=np.zeros(40), heading=np.zeros(41), v_lon=np.zeros(41))
    assert info.value.field == "ego.y"


def test_ego_refuses_nan():
    y = np.zeros(41)
    y[3] = np.nan
    with pytest.raises(InputError) as info:
        EgoStates(x=np.zeros(41), y=y, heading=np.zeros(41), v_lon=np.zeros(41))
    assert info.value.field == "ego.y" and "NaN" in str(info.value)


def test_ego_refuses_wrong_shape():
    with pytest.raises(InputError) as info:
        EgoStates(x=np.zeros((41, 2)), y=np.zeros(41), heading=np.zeros(41), v_lon=np.zeros(41))
    assert info.value.field == "ego.x"


def test_ego_defaults_and_geometry():
    e = EgoStates(x=[0.0], y=[0.0], heading=[np.pi / 2], v_lon=[3.0])
    assert e.a_lon.tolist() == [0.0] and e.yaw_acc.tolist() == [0.0]
    # box centre 1.5 m ahead of the rear axle, front bumper 4.0 m ahead
    assert np.allclose(e.center[0], [0.0, 1.5])
    corners = e.corners()[0]
    assert np.allclose(corners[0], [-1.0, 4.0]) and np.allclose(corners[2], [1.0, -1.0])


def test_ego_dimensions_are_parameters():
    e = EgoStates(x=[0.0], y=[0.0], heading=[0.0], v_lon=[0.0], length=4.0, width=1.8, rear_axle_to_center=1.2)
    assert np.allclose(e.corners()[0][0], [3.2, 0.9])


def test_objects_refuse_unknown_type():
    with pytest.raises(InputError) as info:
        objects_from([("a", "truck", 0, 0, 0, 0, 0, 4, 2)])
    assert info.value.field == "objects.types[0]"


def test_objects_refuse_mismatched_valid_mask():
    o = objects_from([("a", "vehicle", 0, 0, 0, 0, 0, 4, 2)])
    with pytest.raises(InputError) as info:
        Objects(o.x, o.y, o.heading, o.length, o.width, o.vx, o.vy, np.ones((T, 2), bool), o.ids, o.types)
    assert info.value.field == "objects.valid"


def test_frame_refuses_object_steps_mismatch():
    with pytest.raises(InputError) as info:
        FrameInputs(ego=const_ego(n=40), objects=Objects.empty(T), map=straight_map())
    assert info.value.field == "objects.x"


def test_frame_refuses_red_shape():
    m = straight_map(connectors=[[[0, 0], [1, 0], [1, 1]]], connector_on_route=[True])
    with pytest.raises(InputError) as info:
        FrameInputs(ego=const_ego(), objects=Objects.empty(T), map=m, red=np.zeros((T, 2), bool))
    assert info.value.field == "red"


def test_map_refuses_centerline_count():
    with pytest.raises(InputError) as info:
        MapGeometry(
            lanes=[[[0, 0], [1, 0], [1, 1]]],
            centerlines=[],
            lane_on_route=[True],
            route_centerline=[[0, 0], [1, 0]],
        )
    assert info.value.field == "map.centerlines"


def test_reference_refuses_bad_values():
    with pytest.raises(InputError):
        Reference(progress=-1.0, multiplicative=1.0)
    with pytest.raises(InputError):
        Reference(progress=1.0, multiplicative=float("nan"))


def test_default_drivable_area_is_the_lanes_and_intersections_each_on_its_own():
    """DAC tests each polygon separately, as NAVSIM does (a corner on a shared edge is in none of them)."""
    m = straight_map(n_lanes=1, intersections=[[[10, 2], [20, 2], [20, 8], [10, 8]]])
    polygons = m.geometry["drivable_polygons"]
    assert len(polygons) == 2
    assert shapely.union_all(polygons).area == pytest.approx(500 * 4 + 10 * 6)
