import numpy as np
import pytest

from hairfield.rod import material
from hairfield.rod.material import at_humidity, from_scene
from hairfield.scene import Material


def test_anchors_exact_at_65_percent():
    m = at_humidity(0.65)
    assert m.youngs_modulus == pytest.approx(3.89e9, rel=1e-12)
    assert m.shear_modulus == pytest.approx(0.89e9, rel=1e-12)
    assert m.diameter == pytest.approx(70e-6, rel=1e-12)
    assert m.density == pytest.approx(1320.0, rel=1e-12)


def test_trends_at_100_percent_softer_heavier_thicker():
    wet, mid, dry = at_humidity(1.0), at_humidity(0.65), at_humidity(0.0)
    assert wet.youngs_modulus < mid.youngs_modulus < dry.youngs_modulus
    assert wet.shear_modulus < mid.shear_modulus < dry.shear_modulus
    assert wet.diameter > mid.diameter > dry.diameter
    assert wet.linear_mass > mid.linear_mass > dry.linear_mass
    # swelling +15 % from dry to saturated, regain 32 % at saturation
    assert wet.diameter / dry.diameter == pytest.approx(1.15, rel=1e-12)
    assert wet.linear_mass / dry.linear_mass == pytest.approx(1.32, rel=1e-12)


def test_interpolation_is_monotone_between_table_points():
    rh = np.linspace(0, 1, 201)
    e = np.array([at_humidity(h).youngs_modulus for h in rh])
    g = np.array([at_humidity(h).shear_modulus for h in rh])
    r = np.array([material.water_regain(h) for h in rh])
    assert np.all(np.diff(e) < 0) and np.all(np.diff(g) < 0) and np.all(np.diff(r) > 0)


def test_every_table_point_has_a_source():
    rows = material.table()
    assert len(rows) >= 15
    assert all(p.source.strip() for p in rows)
    assert {p.quantity for p in rows} == {"youngs_modulus", "shear_modulus", "water_regain"}


def test_overrides_win_and_the_rest_follows_humidity():
    m = from_scene(1.0, Material(youngs_modulus=5e9))
    assert m.youngs_modulus == 5e9
    assert m.shear_modulus == pytest.approx(at_humidity(1.0).shear_modulus)
    m2 = from_scene(0.65, Material(diameter=100e-6, density=1000.0))
    assert m2.linear_mass == pytest.approx(1000.0 * np.pi * (50e-6) ** 2)


def test_stiffness_of_circle_and_ellipse():
    m = at_humidity(0.65)
    r = m.diameter / 2
    c = m.stiffness
    assert c[0] == pytest.approx(m.youngs_modulus * np.pi * r**4 / 4)
    assert c[1] == pytest.approx(c[0])
    assert c[2] == pytest.approx(m.shear_modulus * np.pi * r**4 / 2)
    e = material.FiberMaterial(m.youngs_modulus, m.shear_modulus, m.diameter, m.density, ellipticity=2.0)
    a, b = e.semi_axes
    assert a / b == pytest.approx(2.0) and np.pi * a * b == pytest.approx(m.area)
    assert e.stiffness[0] < c[0] < e.stiffness[1]  # flat fiber bends easily about its major axis


def test_humidity_out_of_range_is_rejected():
    from hairfield.errors import SceneError

    with pytest.raises(SceneError, match="environment.humidity"):
        at_humidity(1.5)
