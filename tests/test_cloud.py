"""mapping.cloud and mapping.frame: a cloud always knows its frame, and algorithms see metres."""

import numpy as np
import pyproj
import pytest

from mapping.cloud import ATTRIBUTE_DTYPES, CloudError, PointCloud, Units, crs_units
from mapping.frame import MetricFrame
from mapping.geo import LonLatAlt, enu_crs

US_FOOT = 1200 / 3937
# Two points at UTM 33N eastings, where float32 alone would keep only ~6 cm.
UTM_XYZ = np.array([[512_204.137, 6_480_000.251, 101.25], [512_210.002, 6_480_003.5, 99.0]])


# --- units ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "crs, horizontal_m, vertical_m",
    [
        ("EPSG:32633", 1.0, 1.0),  # UTM: metres
        ("EPSG:2992", 0.3048, 0.3048),  # Oregon Lambert, international feet: heights in feet too
        ("EPSG:2264", US_FOOT, US_FOOT),  # North Carolina, US survey feet
        ("EPSG:2264+5703", US_FOOT, 1.0),  # the same with NAVD88 heights in metres
        ("EPSG:4978", 1.0, 1.0),  # ECEF
    ],
)
def test_crs_units_are_metres_per_axis_unit(crs, horizontal_m, vertical_m):
    units = crs_units(pyproj.CRS(crs))
    assert np.isclose(units.horizontal_m, horizontal_m, rtol=1e-12) and np.isclose(units.vertical_m, vertical_m)


def test_a_local_enu_frame_is_in_metres():
    assert crs_units(enu_crs(LonLatAlt(15.0, 58.5, 100.0))) == Units(1.0, 1.0)


def test_a_geographic_crs_has_no_metric_unit():
    with pytest.raises(CloudError, match="geographic .*project it first"):
        crs_units(pyproj.CRS("EPSG:4326"))


def test_units_turn_metre_tolerances_into_crs_units():
    feet = Units(0.3048, 0.3048)
    assert feet.horizontal(0.3048) == 1.0 and np.isclose(feet.vertical(1.0), 3.28084, atol=1e-5)


# --- the cloud -----------------------------------------------------------------------------------


def test_xyz_must_be_n_by_3():
    with pytest.raises(CloudError, match=r"N×3, got shape \(3,\)"):
        PointCloud(np.array([1.0, 2.0, 3.0]))


def test_a_bad_origin_or_crs_is_a_cloud_error():
    with pytest.raises(CloudError, match="origin must be 3 coordinates"):
        PointCloud(np.zeros((1, 3)), origin=[1.0, 2.0])
    with pytest.raises(CloudError, match="'EPSG:99999' is not a CRS"):
        PointCloud(np.zeros((1, 3)), "EPSG:99999")


def test_world_coordinates_are_float64_and_the_crs_is_parsed():
    cloud = PointCloud(UTM_XYZ.tolist(), "EPSG:32633")
    assert cloud.xyz.dtype == np.float64 and cloud.crs.to_epsg() == 32633 and len(cloud) == 2


def test_local_float32_offsets_keep_millimetres_at_utm_eastings():
    local = PointCloud(UTM_XYZ, 32633).to_local()
    assert local.xyz.dtype == np.float32 and np.array_equal(local.origin, UTM_XYZ.min(axis=0))
    assert np.abs(local.world_xyz - UTM_XYZ).max() < 1e-5
    assert np.abs(local.to_world().xyz - UTM_XYZ).max() < 1e-5
    assert np.abs(UTM_XYZ.astype(np.float32) - UTM_XYZ).max() > 0.01  # what the origin saves us from


def test_attributes_are_named_and_stored_in_their_dtype():
    cloud = PointCloud(UTM_XYZ, 32633, attributes={"intensity": [1, 2], "classification": [2.0, 1.0]})
    assert cloud.attributes["intensity"].dtype == ATTRIBUTE_DTYPES["intensity"] == np.float32
    assert cloud.attributes["classification"].dtype == np.uint8
    with pytest.raises(CloudError, match="unknown attribute 'colour'; known: intensity, snr"):
        PointCloud(UTM_XYZ, attributes={"colour": [1, 2]})
    with pytest.raises(CloudError, match=r"'snr' has shape \(3,\), expected \(2,\)"):
        PointCloud(UTM_XYZ, attributes={"snr": [1, 2, 3]})


def test_select_keeps_attributes_and_the_local_origin():
    local = PointCloud(UTM_XYZ, 32633, attributes={"snr": [10.0, 20.0]}).to_local()
    picked = local.select(np.array([False, True]))
    assert picked.attributes["snr"].tolist() == [20.0] and np.array_equal(picked.origin, local.origin)
    assert np.abs(picked.world_xyz - UTM_XYZ[1:]).max() < 1e-5


def test_with_xyz_keeps_attributes_and_can_change_the_crs():
    cloud = PointCloud(UTM_XYZ, 32633, attributes={"time": [1.0, 2.0]}).to_local()
    moved = cloud.with_xyz(np.zeros((2, 3)), enu_crs(LonLatAlt(15.0, 58.5, 0.0)))
    assert moved.origin is None and moved.attributes["time"].tolist() == [1.0, 2.0]
    assert moved.crs.is_projected and not moved.crs.equals(cloud.crs)


def test_require_crs_says_who_needed_it():
    with pytest.raises(CloudError, match="ground segmentation needs the cloud's CRS"):
        PointCloud(UTM_XYZ).require_crs("ground segmentation")
    with pytest.raises(CloudError, match="unit conversion"):
        _ = PointCloud(UTM_XYZ).units


def test_concatenate_keeps_shared_attributes_and_refuses_mixed_crs():
    a = PointCloud(UTM_XYZ, 32633, attributes={"snr": [1.0, 2.0], "time": [0.0, 1.0]})
    b = PointCloud(UTM_XYZ + 1.0, 32633, attributes={"snr": [3.0, 4.0]}).to_local()
    both = PointCloud.concatenate([a, b])
    assert len(both) == 4 and list(both.attributes) == ["snr"] and both.xyz.dtype == np.float64
    with pytest.raises(CloudError, match="different CRSs"):
        PointCloud.concatenate([a, PointCloud(UTM_XYZ, 32634)])
    with pytest.raises(CloudError, match="different CRSs"):
        PointCloud.concatenate([a, PointCloud(UTM_XYZ)])
    with pytest.raises(CloudError, match="nothing to concatenate"):
        PointCloud.concatenate([])


# --- the metric frame ----------------------------------------------------------------------------


def test_the_metric_frame_of_a_feet_cloud_measures_in_metres():
    feet = PointCloud(np.array([[636_000.0, 848_900.0, 400.0], [636_100.0, 849_000.0, 410.0]]), 2992)
    frame = MetricFrame.for_cloud(feet)
    assert np.array_equal(frame.origin, [636_000.0, 848_900.0, 400.0])
    assert np.allclose(frame.to_metric(feet.xyz), [[0, 0, 0], [30.48, 30.48, 3.048]])
    assert np.allclose(frame.to_world(frame.to_metric(feet.xyz)), feet.xyz)


def test_the_metric_frame_uses_each_axis_unit():
    cloud = PointCloud(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 10.0]]), "EPSG:2264+5703")  # ftUS, heights in m
    assert np.allclose(MetricFrame.for_cloud(cloud).to_metric(cloud.xyz)[1], [10 * US_FOOT, 0.0, 10.0])


def test_a_cloud_without_crs_is_taken_to_be_in_metres_about_a_given_origin():
    frame = MetricFrame.for_cloud(PointCloud(UTM_XYZ), origin=UTM_XYZ[0])
    assert frame.crs is None and frame.units == Units(1.0, 1.0)
    assert np.allclose(frame.to_metric(UTM_XYZ)[1], UTM_XYZ[1] - UTM_XYZ[0])


def test_a_geographic_cloud_has_no_metric_frame():
    with pytest.raises(CloudError, match="project it first"):
        MetricFrame.for_cloud(PointCloud(np.array([[15.0, 58.5, 100.0]]), 4979))
