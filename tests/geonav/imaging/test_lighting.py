"""Scene lighting: shadows against their geometry, tone against the lighting table."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geonav.imaging.lighting import (
    CONDITIONS,
    LIGHTING,
    Lighting,
    condition_lighting,
    relight,
    shadow_mask,
)

GSD_M = 0.5


SIZE_PX = 140


BLOCK_ROWS = slice(60, 80)  # a 10 m x 10 m block at gsd 0.5 m


BLOCK_COLS = slice(60, 80)


BLOCK_CENTRE = (70, 70)  # a pixel on the block's centre lines


def block_height(height_m: float = 10.0) -> np.ndarray:
    h = np.zeros((SIZE_PX, SIZE_PX), dtype=np.float32)
    h[BLOCK_ROWS, BLOCK_COLS] = height_m
    return h


def neutral(**overrides: float) -> Lighting:
    values = dict(
        sun_azimuth_deg=0.0,
        sun_elevation_deg=45.0,
        color_temperature_k=6500.0,
        exposure=1.0,
        gamma=1.0,
        contrast=1.0,
        ambient=0.5,
    )
    values.update(overrides)
    return Lighting(**values)


def test_sun_in_east_casts_shadow_west_and_top_stays_lit() -> None:
    mask = shadow_mask(block_height(), GSD_M, sun_azimuth_deg=0.0, sun_elevation_deg=45.0)
    assert mask.shape == (SIZE_PX, SIZE_PX)
    assert mask.dtype == np.float32
    assert mask.min() >= 0.0 and mask.max() <= 1.0
    rows = slice(62, 78)  # away from the block's north/south edges
    # 2-8 m west of the west wall (col 60): cols 44..56 must be dark.
    assert mask[rows, 44:57].max() < 0.01
    # 2-8 m east of the east wall (col 79): lit.
    assert mask[rows, 83:96].min() > 0.99
    # Block top lit everywhere, including its edges.
    assert mask[BLOCK_ROWS, BLOCK_COLS].min() > 0.99
    # Beyond the 10 m shadow (20 px) the ground is lit again: cols < 40.
    assert mask[rows, 20:38].min() > 0.99
    # North and south of the block: lit.
    assert mask[40:56, 40:80].min() > 0.99
    assert mask[84:100, 40:80].min() > 0.99


@pytest.mark.parametrize("azimuth_deg", [0.0, 90.0, 180.0, 270.0, 45.0, 135.0, 225.0, 315.0])
def test_shadow_falls_away_from_the_sun(azimuth_deg: float) -> None:
    mask = shadow_mask(block_height(), GSD_M, azimuth_deg, 45.0)
    a = math.radians(azimuth_deg)
    # Sun direction in raster (col, row): east = +col, north = -row.
    sun_col, sun_row = math.cos(a), -math.sin(a)
    centre = 69.5  # the block spans pixels 60..79; walls are <= 7.07 m from the centre

    def probe(dist_m: float) -> float:  # > 0: towards the sun, < 0: away from it
        r = round(centre + sun_row * dist_m / GSD_M)
        c = round(centre + sun_col * dist_m / GSD_M)
        return float(mask[r, c])

    for dist_m in (9.0, 14.0):  # <= 9 m beyond a wall: inside the 10 m shadow
        assert probe(-dist_m) < 0.05, (azimuth_deg, dist_m, probe(-dist_m))
    assert probe(-20.0) > 0.99  # >= 12.9 m beyond every wall: past the shadow tip
    for dist_m in (9.0, 14.0, 20.0):  # sunny side
        assert probe(dist_m) > 0.99, (azimuth_deg, dist_m, probe(dist_m))


def test_azimuth_90_puts_shadow_south() -> None:
    mask = shadow_mask(block_height(), GSD_M, sun_azimuth_deg=90.0, sun_elevation_deg=45.0)
    cols = slice(62, 78)
    assert mask[84:96, cols].max() < 0.01  # south = larger rows
    assert mask[44:56, cols].min() > 0.99  # north stays lit


@pytest.mark.parametrize("elevation_deg", [30.0, 45.0, 60.0])
@pytest.mark.parametrize("azimuth_deg", [0.0, 90.0])
def test_shadow_length_is_height_over_tan_elevation(
    elevation_deg: float, azimuth_deg: float
) -> None:
    mask = shadow_mask(block_height(10.0), GSD_M, azimuth_deg, elevation_deg)
    expected_px = 10.0 / math.tan(math.radians(elevation_deg)) / GSD_M
    if azimuth_deg == 0.0:  # shadow west of the wall at col 60, along the centre row
        ground = mask[BLOCK_CENTRE[0], : BLOCK_COLS.start]
    else:  # shadow south of the wall at row 79, along the centre column
        ground = mask[BLOCK_ROWS.stop :, BLOCK_CENTRE[1]][::-1]
    dark_px = np.count_nonzero(ground < 0.5)
    assert abs(dark_px - expected_px) <= 1.5, (dark_px, expected_px)
    assert abs(float(np.sum(1.0 - ground)) - expected_px) <= 1.5


def test_no_height_variation_means_no_shadow() -> None:
    flat = np.full((50, 60), 3.0, dtype=np.float32)
    np.testing.assert_array_equal(shadow_mask(flat, 0.15, 30.0, 10.0), np.ones((50, 60)))
    # Ground rising towards a high sun (slope 6.4 deg, facing away from it) is not shadowed.
    ramp = np.tile(np.linspace(0.0, 1.0, 60, dtype=np.float32), (50, 1))
    assert shadow_mask(ramp, 0.15, 0.0, 60.0).min() > 0.99


def test_relight_without_heights_has_no_shadow_darkening() -> None:
    rgb = np.random.default_rng(3).integers(0, 256, (30, 40, 3), dtype=np.uint8)
    out = relight(rgb, neutral(ambient=0.2))
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - rgb.astype(int)).max() <= 1


def test_relight_darkens_cast_shadow_by_ambient_in_linear_light() -> None:
    rgb = np.full((SIZE_PX, SIZE_PX, 3), 180, dtype=np.uint8)
    out = relight(rgb, neutral(ambient=0.4), block_height(), GSD_M)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    lit = out[70, 100].astype(float) / 255.0
    dark = out[70, 50].astype(float) / 255.0
    np.testing.assert_allclose((dark / lit) ** 2.2, 0.4, atol=0.02)


def test_sunset_is_redder_than_noon() -> None:
    rgb = np.random.default_rng(4).integers(60, 200, (32, 32, 3), dtype=np.uint8)
    noon = relight(rgb, LIGHTING["noon"]).reshape(-1, 3).mean(axis=0)
    sunset = relight(rgb, LIGHTING["sunset"]).reshape(-1, 3).mean(axis=0)
    assert not np.allclose(noon, sunset)
    assert sunset[0] / sunset[2] > 1.2 * noon[0] / noon[2]


def test_lighting_table_is_plausible() -> None:
    assert set(LIGHTING) == set(CONDITIONS)
    for name in CONDITIONS:
        assert condition_lighting(name) is LIGHTING[name]

    def sun_col_row(name: str) -> tuple[float, float]:
        a = math.radians(LIGHTING[name].sun_azimuth_deg)
        return math.cos(a), -math.sin(a)

    assert sun_col_row("morning")[0] > 0.5  # sun in the east
    assert sun_col_row("evening")[0] < -0.5  # sun in the west
    assert sun_col_row("noon")[1] > 0.9  # sun in the south (larger rows)
    elevations = {n: LIGHTING[n].sun_elevation_deg for n in CONDITIONS}
    assert max(elevations, key=elevations.__getitem__) == "noon"
    assert elevations["sunrise"] < 15.0 and elevations["sunset"] < 15.0
    temps = {n: LIGHTING[n].color_temperature_k for n in CONDITIONS}
    assert temps["sunrise"] < temps["morning"] < temps["noon"]
    assert temps["sunset"] < temps["evening"] < temps["noon"]


def test_unknown_condition_raises_value_error_listing_conditions() -> None:
    with pytest.raises(ValueError, match="sunrise"):
        condition_lighting("midnight")


def test_bad_lighting_arguments_raise() -> None:
    with pytest.raises(ValueError):
        neutral(sun_elevation_deg=0.0)
    with pytest.raises(ValueError):
        neutral(ambient=0.0)
    with pytest.raises(ValueError):
        shadow_mask(np.zeros((4, 4, 2), np.float32), 0.5, 0.0, 45.0)
    with pytest.raises(ValueError):
        relight(np.zeros((4, 4), np.uint8), neutral())


def test_long_low_sun_shadow_at_fine_gsd() -> None:
    # 15 m block at 0.15 m gsd, sun at 10 deg: shadow 85.1 m = 567 px long.
    h = np.zeros((80, 700), dtype=np.float32)
    h[30:50, 650:670] = 15.0
    mask = shadow_mask(h, 0.15, 0.0, 10.0)
    expected_px = 15.0 / math.tan(math.radians(10.0)) / 0.15
    dark_px = float(np.sum(1.0 - mask[40, :650]))
    assert abs(dark_px - expected_px) <= 2.0, (dark_px, expected_px)
    assert mask[30:50, 650:670].min() > 0.99


def test_slope_steeper_than_the_sun_shadows_itself() -> None:
    # Ground rising east at 45 deg with the sun low in the east (20 deg): the hill hides the sun.
    ramp = np.tile(np.arange(40, dtype=np.float32) * 0.5, (10, 1))
    mask = shadow_mask(ramp, 0.5, 0.0, 20.0)
    assert mask[:, :-1].max() < 0.01
    assert mask[:, -1].min() > 0.99  # the crest sees the sun
