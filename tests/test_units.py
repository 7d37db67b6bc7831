import math

import pytest

from hairfield.errors import SceneError
from hairfield.units import STATCOULOMB, parse_quantity


@pytest.mark.parametrize(
    ("text", "dim", "si"),
    [
        ("30 cm", "length", 0.30),
        ("70 um", "length", 70e-6),
        ("65 %", "dimensionless", 0.65),
        ("3.89 GPa", "pressure", 3.89e9),
        ("1.32 g/cm^3", "density", 1320.0),
        ("25 degC", "temperature", 298.15),
        ("330 /m", "inverse_length", 330.0),
        (0.3, "length", 0.3),
        (2, "length", 2.0),
    ],
)
def test_parse_to_si(text, dim, si):
    assert parse_quantity(text, dim, key="k") == pytest.approx(si, rel=1e-12)


def test_statcoulomb_per_cm_is_the_papers_line_density():
    # -7.7e-4 statC/cm = -7.7e-4 * 3.33564e-10 C / 0.01 m = -2.568e-11 C/m (reference/hair_properties.md)
    v = parse_quantity("-7.7e-4 statC/cm", "line_charge", key="charge.line_density")
    assert v == pytest.approx(-7.7e-4 * STATCOULOMB / 0.01, rel=1e-12)
    assert v == pytest.approx(-2.568e-11, rel=1e-3)
    assert STATCOULOMB == pytest.approx(3.33564e-10, rel=1e-5)


@pytest.mark.parametrize(
    ("value", "dim", "fragment"),
    [
        ("30 kg", "length", "dimension"),
        ("thirty", "length", "cannot parse"),
        (float("nan"), "length", "finite"),
        ("inf cm", "length", "finite"),
        (True, "length", "expected"),
        ([1, 2], "length", "expected"),
    ],
)
def test_bad_quantities_name_key_value_and_allowed(value, dim, fragment):
    with pytest.raises(SceneError) as e:
        parse_quantity(value, dim, key="hair.length")
    msg = str(e.value)
    assert "hair.length" in msg
    assert fragment in msg
    assert e.value.key == "hair.length"
    if not (isinstance(value, float) and math.isnan(value)):
        assert repr(value) in msg


# --- bounded cost (issue 23) ---------------------------------------------------------------


@pytest.mark.parametrize("text", ["9**9**9 cm", "9^9^9 cm", "2**(9**9) m", "10**99999 m", "1 " + "m*" * 60 + "m",
                                  "(" * 60 + "1" + ")" * 60 + " m", "m**1e9"])
def test_unit_strings_of_unbounded_cost_are_refused_at_once(text):
    import time

    t0 = time.perf_counter()
    with pytest.raises(SceneError) as e:
        parse_quantity(text, "length", key="hair.length")
    assert time.perf_counter() - t0 < 0.5
    assert e.value.key == "hair.length"


@pytest.mark.parametrize(("text", "dim", "si"), [("2**3 cm", "length", 0.08), ("9.81 m/s^2", "acceleration", 9.81),
                                                 ("1.32 g/cm^3", "density", 1320.0),
                                                 ("1e-6 m**2 / m", "length", 1e-6),
                                                 ("10**-9 C", "charge", 1e-9)])
def test_ordinary_powers_still_parse(text, dim, si):
    assert parse_quantity(text, dim, key="k") == pytest.approx(si)


def test_units_parse_with_pint_cache_unusable_or_in_place(tmp_path, monkeypatch):
    from hairfield import units

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    for root in (blocker, tmp_path / "cache", tmp_path / "cache"):  # unusable; fresh; filled
        monkeypatch.setenv("HAIRFIELD_CACHE", str(root))
        units.registry.cache_clear()
        try:
            line = units.parse_quantity("-7.7e-4 statC/cm", "line_charge", key="k")
            assert line == pytest.approx(-7.7e-4 * units.STATCOULOMB / 0.01, rel=1e-12)
            assert units.parse_quantity("3 cm", "length", key="k") == pytest.approx(0.03)
        finally:
            units.registry.cache_clear()
    assert any((tmp_path / "cache" / "pint").iterdir())
