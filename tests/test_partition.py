"""Specification of delegation.partition: balanced, connected, compact parts near their agents."""

import time

import numpy as np
import pydantic
import pytest
import shapely
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, box

from delegation.partition import PartitionConfig, PartitionError, PartitionResult, partition_region

# A U-shaped field, 1 km across, with a pond in its left arm. Area 670 000 m^2.
U_FIELD = Polygon(
    [(0, 0), (1000, 0), (1000, 1000), (700, 1000), (700, 300), (300, 300), (300, 1000), (0, 1000)],
    holes=[[(100, 100), (200, 100), (200, 600), (100, 600)]],
)
U_STARTS = np.array([(0.0, 0.0), (1000.0, 0.0), (500.0, 1000.0)])  # the last one is outside, in the gap

SQUARE = box(0, 0, 1000, 1000)
SQUARE_CORNERS = np.array([(0.0, 0.0), (1000.0, 0.0), (0.0, 1000.0), (1000.0, 1000.0)])

# A hole spanning the square but for a 2 m passage at its right end.
NEARLY_SPLIT = SQUARE.difference(box(-1, 495, 998, 505))

# Nine 20 cm walls hanging from the bottom edge, far thinner than a grid cell.
COMB = SQUARE.difference(shapely.union_all([box(x, 0, x + 0.2, 900) for x in range(100, 1000, 100)]))


def assert_tiles(result: PartitionResult, region) -> None:
    """Parts are single valid polygons, pairwise disjoint, and cover the region."""
    parts = np.array(result.parts, dtype=object)
    assert all(isinstance(p, Polygon) for p in parts)
    assert shapely.is_valid(parts).all()
    i, j = np.triu_indices(len(parts), k=1)
    overlap = shapely.area(shapely.intersection(parts[i], parts[j])).sum()
    assert overlap < 1e-6 * region.area
    union = shapely.union_all(parts)
    assert union.symmetric_difference(region).area < 1e-3 * region.area


def assert_balanced(result: PartitionResult, region, weights, tolerance=0.01) -> None:
    """Each part holds its weight's share of the region, to within ``tolerance``."""
    share = np.asarray(weights, float) / np.sum(weights)
    areas = np.array([p.area for p in result.parts])
    np.testing.assert_allclose(areas / (share * region.area), 1.0, atol=tolerance)


def own_part_is_nearest(result: PartitionResult, starts) -> np.ndarray:
    """Per agent: its start lies in its own part or no other part is closer."""
    parts = np.array(result.parts, dtype=object)
    distance = shapely.distance(parts[None, :], shapely.points(np.asarray(starts))[:, None])
    return np.diag(distance) <= distance.min(axis=1) + 1e-9


# --- areas and tiling ---------------------------------------------------------


def test_parts_of_a_concave_region_with_a_hole_have_the_weighted_areas():
    weights = [1.0, 2.0, 3.5]
    result = partition_region(U_FIELD, weights, U_STARTS)

    assert len(result.parts) == 3
    assert_balanced(result, U_FIELD, weights)
    assert result.max_area_error < 0.01


def test_parts_are_disjoint_single_polygons_whose_union_is_the_region():
    result = partition_region(U_FIELD, [1.0, 2.0, 3.5], U_STARTS)

    assert_tiles(result, U_FIELD)


def test_result_carries_its_own_quality_figures():
    weights = [1.0, 2.0, 3.5]
    result = partition_region(U_FIELD, weights, U_STARTS)

    areas = np.array([p.area for p in result.parts])
    perimeters = np.array([p.length for p in result.parts])
    np.testing.assert_allclose(result.target_areas, np.array(weights) / 6.5 * U_FIELD.area)
    np.testing.assert_allclose(result.areas, areas)
    np.testing.assert_allclose(result.area_errors, (areas - result.target_areas) / result.target_areas)
    np.testing.assert_allclose(result.compactness, 4 * np.pi * areas / perimeters**2)
    assert result.max_area_error == pytest.approx(np.abs(result.area_errors).max())
    assert result.min_compactness == pytest.approx(result.compactness.min())
    assert result.iterations > 0
    # The grid holds about min_cells cells of the chosen size.
    assert result.n_cells * result.cell_size**2 == pytest.approx(U_FIELD.area, rel=0.2)
    assert all(part.covers(Point(site)) for part, site in zip(result.parts, result.sites))


def test_one_part_is_the_whole_region():
    result = partition_region(U_FIELD, [2.0], [(0.0, 0.0)])

    assert result.parts[0].symmetric_difference(U_FIELD).area < 1e-9 * U_FIELD.area


def test_a_multipolygon_of_one_piece_is_accepted():
    result = partition_region(MultiPolygon([SQUARE]), [1.0, 1.0], SQUARE_CORNERS[[0, 3]])

    assert_tiles(result, SQUARE)


def test_the_same_input_gives_the_same_parts():
    first = partition_region(U_FIELD, [1.0, 2.0, 3.5], U_STARTS)
    again = partition_region(U_FIELD, [1.0, 2.0, 3.5], U_STARTS)

    assert all(a.equals(b) for a, b in zip(first.parts, again.parts))


# --- near the start, compact, connected ---------------------------------------


@pytest.mark.parametrize("weights", [[1.0, 1.0], [1.0, 2.0], [3.0, 1.0]])
@pytest.mark.parametrize("corners", [[0, 3], [1, 2]], ids=["sw-ne", "se-nw"])
def test_two_agents_at_opposite_corners_each_get_the_part_at_their_start(weights, corners):
    starts = SQUARE_CORNERS[corners]
    result = partition_region(SQUARE, weights, starts)

    assert all(part.covers(Point(start)) for part, start in zip(result.parts, starts))


def test_three_agents_around_a_u_each_get_the_part_nearest_their_start():
    result = partition_region(U_FIELD, [1.0, 1.0, 1.0], U_STARTS)

    assert own_part_is_nearest(result, U_STARTS).all()


def test_four_unequal_agents_at_the_corners_each_get_their_corner():
    result = partition_region(SQUARE, [1.0, 2.0, 3.0, 4.0], SQUARE_CORNERS)

    assert all(part.covers(Point(start)) for part, start in zip(result.parts, SQUARE_CORNERS))


def test_a_square_split_in_four_gives_compact_parts():
    result = partition_region(SQUARE, [1.0, 1.0, 1.0, 1.0], SQUARE_CORNERS)

    assert result.compactness.shape == (4,)
    assert result.min_compactness > 0.5  # a quarter square scores pi/4 = 0.785


def test_parts_stay_connected_when_a_hole_nearly_splits_the_region():
    starts = np.array([(0.0, 0.0), (0.0, 1000.0), (1000.0, 500.0)])
    result = partition_region(NEARLY_SPLIT, [1.0, 1.0, 1.0], starts)

    assert_tiles(result, NEARLY_SPLIT)
    assert_balanced(result, NEARLY_SPLIT, [1.0, 1.0, 1.0])


def test_walls_thinner_than_a_cell_are_respected():
    # A part may wrap around a wall's free end, but never through the wall:
    # through-wall parts would come out in pieces and break the balance.
    starts = np.array([(50.0, 50.0), (350.0, 50.0), (550.0, 50.0), (750.0, 50.0), (950.0, 50.0)])
    result = partition_region(COMB, [1.0] * 5, starts)

    assert result.cell_size > 50 * 0.2
    assert_tiles(result, COMB)
    assert_balanced(result, COMB, [1.0] * 5)


def test_a_thin_diagonal_wall_through_many_cells_is_respected():
    wall = LineString([(100, 100), (900, 850)]).buffer(0.15, cap_style="flat")
    region = SQUARE.difference(wall)
    result = partition_region(region, [1.0, 2.0, 3.0], [(0.0, 1000.0), (1000.0, 0.0), (500.0, 500.0)])

    assert_tiles(result, region)
    assert_balanced(result, region, [1.0, 2.0, 3.0])


def test_thirty_parts_of_ten_square_km_are_fast_and_balanced():
    # An L-shaped 9.75 km^2 block with a lake, 30 agents of mixed sweep rates.
    region = box(0, 0, 4000, 4000).difference(box(1500, 1500, 4000, 4000)).difference(Point(700, 700).buffer(300))
    rng = np.random.default_rng(7)
    weights = rng.uniform(1.0, 3.0, 30)
    starts = rng.uniform(-500.0, 4500.0, (30, 2))

    began = time.perf_counter()
    result = partition_region(region, weights, starts)
    elapsed = time.perf_counter() - began

    assert elapsed < 5.0
    assert_tiles(result, region)
    assert_balanced(result, region, weights)
    assert result.min_compactness > 0.2


# --- errors ---------------------------------------------------------------------

TWO_FIELDS = MultiPolygon([box(0, 0, 100, 100), box(200, 0, 300, 100)])
BOW_TIE = Polygon([(0, 0), (100, 100), (100, 0), (0, 100)])


@pytest.mark.parametrize(
    "region, weights, starts, message",
    [
        (Polygon(), [1.0], [(0, 0)], "region is empty"),
        (BOW_TIE, [1.0], [(0, 0)], "region is invalid"),
        (LineString([(0, 0), (1, 1)]), [1.0], [(0, 0)], "Polygon or MultiPolygon"),
        (TWO_FIELDS, [1.0, 1.0], [(0, 0), (1, 1)], "2 disconnected pieces"),
        (SQUARE, [1.0, 0.0], [(0, 0), (1, 1)], "weights must be positive"),
        (SQUARE, [1.0, -2.0], [(0, 0), (1, 1)], "weights must be positive"),
        (SQUARE, [1.0, np.nan], [(0, 0), (1, 1)], "weights must be finite"),
        (SQUARE, [1.0, np.inf], [(0, 0), (1, 1)], "weights must be finite"),
        (SQUARE, [1.0, 1.0], [(0, 0), (1, 1), (2, 2)], "len(weights) = 2 but len(starts) = 3"),
        (SQUARE, [], np.empty((0, 2)), "n == 0"),
        (SQUARE, [1.0], [(0, 0, 0)], "starts must have shape (n, 2)"),
        (SQUARE, [1.0], [(0, np.nan)], "starts must be finite"),
    ],
    ids=[
        "empty",
        "self-intersecting",
        "not-a-polygon",
        "two-pieces",
        "zero-weight",
        "negative-weight",
        "nan-weight",
        "inf-weight",
        "length-mismatch",
        "no-parts",
        "starts-shape",
        "nan-start",
    ],
)
def test_bad_input_raises_a_partition_error_naming_the_problem(region, weights, starts, message):
    with pytest.raises(PartitionError) as caught:
        partition_region(region, weights, starts)
    assert message in str(caught.value)


def test_more_parts_than_grid_cells_is_refused():
    tiny_grid = PartitionConfig(cells_per_part=1, min_cells=1, max_cells=10)
    starts = np.zeros((50, 2))

    with pytest.raises(PartitionError, match=r"more parts \(50\) than grid cells"):
        partition_region(SQUARE, np.ones(50), starts, tiny_grid)


# --- configuration ------------------------------------------------------------------


def test_config_refuses_min_cells_above_max_cells_and_a_zero_balance_tolerance():
    with pytest.raises(pydantic.ValidationError, match="min_cells"):
        PartitionConfig(min_cells=10, max_cells=5)
    with pytest.raises(pydantic.ValidationError):
        PartitionConfig(balance_tolerance=0.0)


def test_a_coarser_config_still_balances_to_one_percent():
    coarse = PartitionConfig(min_cells=1_500, cells_smallest_part=100, lloyd_iterations=1)
    result = partition_region(U_FIELD, [1.0, 2.0, 3.5], U_STARTS, coarse)

    assert result.n_cells < 2_000
    assert_balanced(result, U_FIELD, [1.0, 2.0, 3.5])


def test_a_small_share_grows_next_to_its_agents_start():
    # A radar multicopter sweeps ~1/50 as fast as a fixed-wing: its part should sit by its start,
    # not wherever k-means would put an equal-sized cluster.
    square = shapely.box(0, 0, 1000, 1000)
    starts = np.array([[-50.0, 1050.0], [1050.0, 1050.0], [500.0, -40.0]])
    result = partition_region(square, [40.0, 40.0, 1.0], starts)
    small = result.parts[2]
    assert small.distance(shapely.Point(500, -40)) < 45.0  # touches the edge nearest its start
    assert small.centroid.y < 150.0
    assert result.max_area_error < 0.01


def test_small_shares_crowding_one_start_still_balance():
    # Eight radar multicopters launched from one spot: anchoring them all there cannot balance,
    # so the partition falls back to spread sites and still meets 1 %.
    square = shapely.box(0, 0, 1000, 1000)
    starts = np.array([[-50.0, 1050.0], [1050.0, 1050.0]] + [[500.0 + 3 * i, -40.0] for i in range(8)])
    weights = [40.0, 40.0] + [1.0] * 8
    crowded = partition_region(square, weights, starts, PartitionConfig(anchor_max_error=10.0))
    assert crowded.max_area_error > 0.05  # what anchoring alone gives
    result = partition_region(square, weights, starts)
    assert result.max_area_error < 0.01
    assert all(isinstance(p, shapely.Polygon) and p.is_valid for p in result.parts)


# --- the overlap band (issue 12: neighbouring agents map a common band for registration) -----------------------


def test_each_scan_part_grows_by_the_overlap_into_its_neighbours_and_stays_in_the_region():
    result = partition_region(U_FIELD, [1.0, 1.0, 1.0], U_STARTS, PartitionConfig(part_overlap_m=15.0))
    tiles, grown = result.parts, result.scan_parts
    assert_tiles(result, U_FIELD)  # the tiles themselves are unchanged
    for i, (tile, part) in enumerate(zip(tiles, grown)):
        assert isinstance(part, Polygon) and part.is_valid
        assert part.covers(tile) and U_FIELD.buffer(1e-6).covers(part)
        for j, other in enumerate(tiles):
            if i != j and tile.intersection(other).length > 0:  # a neighbour: the band reaches 15 m into it
                band = part.intersection(other)
                assert band.area == pytest.approx(15.0 * tile.intersection(other).length, rel=0.2)
                assert band.within(other.buffer(1e-6))
                assert band.within(tile.buffer(15.0 * 2**0.5 + 1e-6, join_style="mitre"))  # a mitre reaches √2 further
    # The figures are the tiling's: the balance does not count the band twice.
    np.testing.assert_allclose(result.areas, [t.area for t in tiles])


def test_no_overlap_leaves_the_scan_parts_the_tiles():
    result = partition_region(SQUARE, [1.0, 1.0], SQUARE_CORNERS[:2], PartitionConfig(part_overlap_m=0.0))
    assert all(a.equals(b) for a, b in zip(result.parts, result.scan_parts))
    assert PartitionConfig().part_overlap_m == 15.0


def test_the_band_does_not_jump_a_notch_to_ground_that_is_not_next_to_the_part():
    # Two arms 10 m apart across a notch: a 15 m buffer of the left arm's tile reaches the right arm's tile,
    # which touches it only at the far end, through the base.
    notch = Polygon([(0, 0), (210, 0), (210, 300), (110, 300), (110, 40), (100, 40), (100, 300), (0, 300)])
    tiles = [box(0, 0, 100, 300).intersection(notch), notch.difference(box(0, 0, 100, 300))]
    from delegation.partition import overlapping_parts

    grown = overlapping_parts(tiles, notch, 15.0)
    assert all(isinstance(g, Polygon) for g in grown)
    assert grown[0].intersection(box(110, 40, 210, 300)).area < 15.0 * 260  # only the base, no strip up the arm
