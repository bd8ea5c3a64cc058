"""geonav.imaging.tilt: a fixed camera's tilt from its image, against the renderer's truth."""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np
import pytest

from factors.tilted_fix import up_factor
from geonav.geo.ortho import Orthophoto
from geonav.imaging.camera import NadirCamera, rot_zyx
from geonav.imaging.live_camera import LiveCamera
from geonav.imaging.live_render import LiveRenderer
from geonav.imaging.render import Renderer
from geonav.imaging.tilt import TiltMeter, fit_tilt
from geonav.world.build import write_world

ALT = 40.0
CAM = NadirCamera(640, 320, 60.0)
E_UP = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def ortho(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_world(tmp_path_factory.mktemp("tilt") / "w.tif", (300.0, 200.0), seed=5).ortho


def _live() -> LiveCamera:
    body_T_cam = np.array(
        [[0.0, -1.0, 0.0, 0.1], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.05], [0, 0, 0, 1.0]]
    )
    return LiveCamera(1280, 720, (640.0, 641.0, 641.3, 358.2), "radial-tangential",
                      (-0.1, 0.008, 5e-4, -3e-4), body_T_cam, "fixed")  # fmt: skip


@pytest.mark.parametrize(
    ("pitch_deg", "roll_deg", "offset_m"), [(0.3, -0.2, (0.4, -0.3)), (-0.8, 0.6, (-1.0, 0.5))]
)
def test_fit_tilt_finds_the_tilt_of_a_view_rendered_tilted(
    ortho: Path, pitch_deg: float, roll_deg: float, offset_m: tuple[float, float]
) -> None:
    # The view is the renderer's own, from a pose off the render's by a tilt, a position
    # and a small turn: the fit's pitch and roll are the view's.
    with Orthophoto.open(ortho) as o:
        r = Renderer(o, CAM, ALT)
        x, y, yaw = 20.0, -10.0, 0.7
        view = r.render((x + offset_m[0], y + offset_m[1], yaw + 0.002), ALT,
                        math.radians(pitch_deg), math.radians(roll_deg))  # fmt: skip
        render = r.render((x, y, yaw), ALT)
    fit = fit_tilt(view, render, CAM, ALT)
    assert fit is not None and fit.ncc > 0.95
    assert math.degrees(fit.pitch_rad) == pytest.approx(pitch_deg, abs=0.02)
    assert math.degrees(fit.roll_rad) == pytest.approx(roll_deg, abs=0.02)
    assert fit.yaw_rad == pytest.approx(0.002, abs=3e-4)
    # the offset in the render's heading frame (forward, left)
    c, s = math.cos(yaw), math.sin(yaw)
    fwd, left = c * offset_m[0] + s * offset_m[1], -s * offset_m[0] + c * offset_m[1]
    assert fit.offset_xy_m == pytest.approx((fwd, left), abs=0.05)
    assert fit.cov_rad2.shape == (2, 2) and np.all(np.linalg.eigvalsh(fit.cov_rad2) > 0)


def test_fit_tilt_refuses_images_of_another_size(ortho: Path) -> None:
    with pytest.raises(ValueError, match="640x320"):
        fit_tilt(np.zeros((160, 320), np.uint8), np.zeros((320, 640), np.uint8), CAM, ALT)


def test_the_meter_measures_the_bodys_up_through_a_fixed_lens(ortho: Path) -> None:
    # A fixed, distorted 1280 x 720 camera under roll and pitch, levelled under an attitude
    # 0.5 deg off: the measured up is the true body's, well inside the levelling's error,
    # and its sigma covers the error left.
    live = _live()
    rng = np.random.default_rng(3)
    with Orthophoto.open(ortho) as o:
        render = LiveRenderer(o, live, ALT)
        meter = TiltMeter(o, live, ALT)
        errs, zs = [], []
        for x, y, yaw, pitch, roll, dp, dr in [
            (10.0, 5.0, 0.3, 0.06, -0.04, 0.5, -0.4),
            (-40.0, 20.0, 2.5, -0.09, 0.03, -0.3, 0.5),
            (60.0, -30.0, -1.2, 0.02, 0.1, 0.4, 0.3),
        ]:
            image = render.render((x, y, yaw), ALT, pitch, roll)
            lev = (yaw, pitch + math.radians(dp), roll + math.radians(dr))
            m = meter.measure(image, np.array([x, y]) + rng.normal(0, 0.3, 2), ALT, lev)
            assert m is not None
            up = rot_zyx(yaw, pitch, roll).T @ E_UP
            levelled_up = rot_zyx(*lev).T @ E_UP
            err = math.acos(min(1.0, float(up @ m.body_up)))
            assert err < 0.1 * math.acos(float(up @ levelled_up))
            errs.append(err)
            zs.append(err / m.sigma_rad)
    assert math.degrees(max(errs)) < 0.05
    assert max(zs) < 3.0


def test_the_meter_says_nothing_where_it_cannot_see_or_match(ortho: Path) -> None:
    live = _live()
    with Orthophoto.open(ortho) as o:
        render = LiveRenderer(o, live, ALT)
        meter = TiltMeter(o, live, ALT)
        image = render.render((10.0, 5.0, 0.3), ALT, 0.05, 0.0)
        # rendered 60 m away from where the image was taken: nothing matches
        assert meter.measure(image, (70.0, 5.0), ALT, (0.3, 0.05, 0.0)) is None
        # the render would leave the orthophoto
        assert meter.measure(image, (149.0, 5.0), ALT, (0.3, 0.05, 0.0)) is None
        # levelled 30 deg off: the live view no longer covers the meter's
        assert meter.measure(image, (10.0, 5.0), ALT, (0.3, 0.55, 0.0)) is None


def test_the_up_factor_is_zero_at_the_measured_attitude_and_grows_with_the_tilt() -> None:
    R = gtsam.Rot3.Ypr(0.4, 0.05, -0.03)
    up = R.matrix().T @ E_UP
    f = up_factor(1, up, 0.001)
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3(R, np.array([1.0, 2.0, 40.0])))
    assert np.linalg.norm(f.unwhitenedError(v)) < 1e-9
    for axis in (np.array([0.01, 0.0, 0.0]), np.array([0.0, -0.01, 0.0])):
        v.update(1, gtsam.Pose3(R.compose(gtsam.Rot3.Expmap(axis)), np.zeros(3)))
        assert np.linalg.norm(f.unwhitenedError(v)) == pytest.approx(0.01, rel=0.01)
    # a turn about the world's up is not seen
    v.update(1, gtsam.Pose3(gtsam.Rot3.Rz(0.3).compose(R), np.zeros(3)))
    assert np.linalg.norm(f.unwhitenedError(v)) < 1e-9


def test_a_fix_row_with_a_measured_tilt_puts_an_up_factor_on_its_keyframe() -> None:
    from geonav.nav.config import FuseConfig
    from geonav.nav.fix_table import GrowingFixes
    from geonav.nav.keyframe_factors import KeyframeFactors

    R = gtsam.Rot3.Ypr(0.2, 0.03, -0.02)
    fixes = GrowingFixes()
    fixes.append(1, (1.0, 2.0), np.eye(2) * 0.04)  # a gimbal's: no tilt
    fixes.append(2, (1.0, 2.0), np.eye(2) * 0.04, ref_ypr_rad=(0.2, 0.0, 0.0),
                 tilt_up_body=R.matrix().T @ E_UP, std_tilt_rad=3e-4)  # fmt: skip
    kf = KeyframeFactors(FuseConfig(fix_loss=None), fixes, None, False)  # the plain Gaussian
    assert kf.tilt_factor(7, 0) is None
    f = kf.tilt_factor(7, 1)
    assert f is not None
    v = gtsam.Values()
    v.insert(7, gtsam.Pose3(R, np.zeros(3)))
    assert f.error(v) < 1e-12
    v.update(7, gtsam.Pose3(R.compose(gtsam.Rot3.Rx(3e-4)), np.zeros(3)))
    assert f.error(v) == pytest.approx(0.5, rel=0.01)  # one sigma: 0.5 chi^2
