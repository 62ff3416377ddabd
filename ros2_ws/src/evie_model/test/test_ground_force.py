"""Ground-force families: docs/design.md's 12 V curve, Fig. 5 (V^2 scaling), Fig. 8
(roughness), tables."""

import numpy as np
import pytest

from evie_model.errors import GroundForceTableError, ParameterError
from evie_model.ground_force import (
    ForwardMotionGroundForce,
    JetGroundForce,
    TabulatedGroundForce,
    make_ground_force,
)
from evie_model.plant_params import PlantParams

H = np.linspace(0.0, 0.1, 100001)


def zero_crossings(h, f):
    s = np.sign(f)
    i = np.nonzero(s[:-1] * s[1:] < 0)[0]
    return h[i]


@pytest.fixture
def jet():
    return make_ground_force(PlantParams())


class TestJetFamily:
    def test_design_figures_at_12v(self, jet):
        f = jet.force(H, 12.0)
        assert f[0] == pytest.approx(0.70, abs=0.005)
        zeros = zero_crossings(H, f)
        assert zeros[0] == pytest.approx(2.5e-3, abs=0.1e-3)
        assert zeros[1] == pytest.approx(32e-3, abs=1e-3)
        assert f.min() == pytest.approx(-0.31, abs=0.01)
        assert H[np.argmin(f)] == pytest.approx(7.7e-3, abs=0.1e-3)
        bump = f[(H > 35e-3) & (H < 80e-3)]
        assert 0.0 < bump.max() < 0.1
        assert np.all(np.abs(f[H > 0.08]) < 3e-3)

    def test_fig5_fg_over_v_squared_coincide(self, jet):
        curves = [jet.force(H, v) / v**2 for v in (6.0, 9.0, 12.0, 15.0)]
        for c in curves[1:]:
            np.testing.assert_allclose(c, curves[0], rtol=1e-12, atol=1e-15)
        assert curves[0][0] == pytest.approx(0.70 / 144.0, rel=0.01)

    def test_fig8_roughness(self):
        smooth = make_ground_force(PlantParams())
        rough = make_ground_force(PlantParams(roughness=0.008))
        small, large = np.linspace(3e-3, 7e-3, 50), np.linspace(10e-3, 25e-3, 50)
        # suction is the negative part: stronger = more negative at small gaps
        assert np.all(rough.force(small, 12.0) < smooth.force(small, 12.0))
        assert np.all(rough.force(large, 12.0) > smooth.force(large, 12.0))
        assert rough.force(8e-3, 12.0) == pytest.approx(smooth.force(8e-3, 12.0))

    def test_area_scaling(self):
        base = make_ground_force(PlantParams())
        big = make_ground_force(PlantParams(plate_length=0.4))
        np.testing.assert_allclose(big.force(H[:2000], 12.0), 2.0 * base.force(H[:2000], 12.0))

    def test_vectorised_broadcast(self, jet):
        h = np.array([1e-3, 2e-3, 5e-3])[:, None]
        v = np.array([10.0, 12.0])[None, :]
        f = jet.force(h, v)
        assert f.shape == (3, 2)
        assert f[1, 1] == pytest.approx(float(jet.force(2e-3, 12.0)))

    @pytest.mark.parametrize("roughness", [0.0, 0.008])
    def test_scalar_path_matches(self, roughness):
        g = make_ground_force(PlantParams(roughness=roughness))
        fg = g.scalar()
        for h in (0.0, 1e-3, 7.7e-3, 0.05):
            assert fg(h, 121.0) == pytest.approx(float(g.force(h, 11.0)), rel=1e-12, abs=1e-15)


class TestForwardFamily:
    def test_zero_crossing_moves_to_1_5_mm_at_half_a_metre_per_second(self):
        g = make_ground_force(PlantParams(ground_force="forward"))
        assert isinstance(g, ForwardMotionGroundForce)
        assert zero_crossings(H, g.force(H, 12.0))[0] == pytest.approx(1.5e-3, abs=1e-5)

    def test_at_rest_it_is_the_jet_family(self):
        g = make_ground_force(PlantParams(ground_force="forward", forward_speed=0.0))
        np.testing.assert_allclose(g.force(H, 12.0), JetGroundForce().force(H, 12.0) * 1.0,
                                   rtol=1e-12, atol=1e-14)

    def test_impossible_zero_crossing_refused(self):
        with pytest.raises(ParameterError, match="forward_zero_crossing"):
            make_ground_force(PlantParams(ground_force="forward", forward_zero_crossing=0.045))


def write_table(path, rows, header="h,fg"):
    path.write_text(header + "\n" + "\n".join(f"{a},{b}" for a, b in rows) + "\n")
    return path


class TestTabulatedFamily:
    def test_csv_of_the_jet_curve_reproduces_it(self, tmp_path, jet):
        hs = np.concatenate([np.linspace(0, 0.01, 41), np.linspace(0.0105, 0.1, 90)])
        path = write_table(tmp_path / "fg.csv", zip(hs, jet.force(hs, 12.0), strict=True),
                           header="h [m],fg [N]")
        p = PlantParams(ground_force="table", ground_force_table=str(path))
        tab = make_ground_force(p)
        assert isinstance(tab, TabulatedGroundForce)
        hh = np.linspace(0, 0.1, 3001)
        np.testing.assert_allclose(tab.force(hh, 12.0), jet.force(hh, 12.0), atol=3e-3)
        # scaled by (V/V_ref)^2 like the analytic family (Fig. 5)
        np.testing.assert_allclose(tab.force(hh, 6.0), 0.25 * tab.force(hh, 12.0))
        fg = tab.scalar()
        for h in (0.0, 3.3e-3, 0.05, 0.2):
            assert fg(h, 81.0) == pytest.approx(float(tab.force(h, 9.0)), rel=1e-9, abs=1e-12)

    def test_monotone_interpolation_never_overshoots(self):
        h = [0.0, 1e-3, 2e-3, 3e-3, 10e-3]
        f = [0.7, 0.7, 0.0, -0.3, -0.3]
        tab = TabulatedGroundForce(h, f)
        hh = np.linspace(0, 10e-3, 2001)
        v = tab.force(hh, 12.0)
        assert v.max() <= 0.7 + 1e-12 and v.min() >= -0.3 - 1e-12

    @pytest.mark.parametrize(
        ("rows", "match"),
        [
            ([(0, 1), (2e-3, 0.5), (1e-3, 0), (3e-3, -0.1), (4e-3, 0)], "row 3.*increase"),
            ([(0, 1), (1e-3, "nan"), (2e-3, 0), (3e-3, 0)], "row 2.*non-finite"),
            ([(0, 1), (1e-3, 0), (2e-3, 0)], "at least 4 rows"),
            ([(0, 1), (1e-3, "x"), (2e-3, 0), (3e-3, 0)], "row 2.*not a number"),
            ([(-1e-3, 1), (1e-3, 0), (2e-3, 0), (3e-3, 0)], "row 1.*>= 0"),
        ],
    )
    def test_malformed_tables_name_the_row(self, tmp_path, rows, match):
        path = write_table(tmp_path / "bad.csv", rows)
        with pytest.raises(GroundForceTableError, match=match):
            TabulatedGroundForce.from_csv(path)

    def test_wrong_columns(self, tmp_path):
        path = write_table(tmp_path / "bad.csv", [(0, 1)] * 5, header="height,force")
        with pytest.raises(GroundForceTableError, match="columns"):
            TabulatedGroundForce.from_csv(path)
        path.write_text("h,fg\n0,1,2\n")
        with pytest.raises(GroundForceTableError, match="row 1.*2 columns"):
            TabulatedGroundForce.from_csv(path)
        with pytest.raises(GroundForceTableError, match="cannot read"):
            TabulatedGroundForce.from_csv(tmp_path / "missing.csv")


def test_a_table_error_never_quotes_the_file(tmp_path):
    """The table path is a runtime parameter: whatever file it names, a refusal says which
    and why, and nothing of its contents."""
    import pytest

    from evie_model.errors import GroundForceTableError
    from evie_model.ground_force import TabulatedGroundForce

    secret = tmp_path / "secret.txt"
    secret.write_text("root:x:0:0:TOPSECRET:/root:/bin/bash\nPATH=/very/secret\n")
    for path in (secret, "/etc/passwd", "/dev/zero"):
        with pytest.raises(GroundForceTableError) as info:
            TabulatedGroundForce.from_csv(path)
        message = str(info.value)
        assert str(path) in message
        assert "TOPSECRET" not in message and "root:x" not in message and "/bin" not in message
    bad = tmp_path / "bad.csv"
    bad.write_text("h,fg\n0.001,0.5\n0.002,SECRETVALUE\n")
    with pytest.raises(GroundForceTableError, match="row 2.*fg is not a number") as info:
        TabulatedGroundForce.from_csv(bad)
    assert "SECRETVALUE" not in str(info.value)
