from pathlib import Path

import pytest

from hairfield import load_scene
from hairfield.errors import NotImplementedYetError, SceneError
from hairfield.scene import builtin_scene_path, scene_to_dict, schema_rows


def test_builtin_default_is_the_papers_tress():
    sc = load_scene(builtin_scene_path("tress"))
    assert sc.hair.layout == "tress"
    assert sc.hair.count == 300
    assert sc.hair.length == pytest.approx(0.30)
    assert sc.hair.n_segments == 100
    assert sc.environment.humidity == pytest.approx(0.65)
    assert sc.environment.temperature == pytest.approx(298.15)
    assert sc.hair.curl is not None
    assert not sc.charged


def test_units_converted_at_load_time():
    sc = load_scene({"hair": {"layout": "single", "length": "12 cm", "root": ["1 cm", 0, "2 mm"],
                              "node_spacing": "3 mm"},
                     "environment": {"humidity": "40 %", "gravity": [0, "-9.81 m/s^2", 0]},
                     "material": {"youngs_modulus": "4 GPa", "diameter": "80 um"}})
    assert sc.hair.length == pytest.approx(0.12)
    assert sc.hair.root == pytest.approx((0.01, 0.0, 0.002))
    assert sc.hair.n_segments == 40
    assert sc.environment.gravity == pytest.approx((0.0, -9.81, 0.0))
    assert sc.material.youngs_modulus == pytest.approx(4e9)
    assert sc.material.diameter == pytest.approx(80e-6)


def test_gravity_magnitude_acts_along_minus_z_and_zero_switches_it_off():
    assert load_scene({"environment": {"gravity": 9.81}}).environment.gravity == (0.0, 0.0, -9.81)
    assert load_scene({"environment": {"gravity": 0}}).environment.gravity == (0.0, 0.0, -0.0)


@pytest.mark.parametrize(
    ("raw", "key", "fragment"),
    [
        ({"hair": {"lenght": "30 cm"}}, "hair.lenght", "unknown key"),
        ({"hiar": {}}, "hiar", "unknown section"),
        ({"hair": {"length": "30 kg"}}, "hair.length", "dimension"),
        ({"hair": {"length": "-3 cm"}}, "hair.length", "out of range"),
        ({"hair": {"length": float("nan")}}, "hair.length", "finite"),
        ({"hair": {"count": 0}}, "hair.count", "out of range"),
        ({"hair": {"count": 2.5}}, "hair.count", "integer"),
        ({"hair": {"layout": "braid"}}, "hair.layout", "must be one of"),
        ({"hair": {"direction": [0, 0, 0]}}, "hair.direction", "zero vector"),
        ({"hair": {"segments": 10, "node_spacing": "1 cm"}}, "hair.node_spacing", "not both"),
        ({"hair": {"layout": "single", "count": 3}}, "hair.count", "exactly one"),
        ({"hair": {"curl": {"radius": "5 mm", "pich": "2 cm"}}}, "hair.curl.pich", "unknown key"),
        ({"hair": {"curl": {"radius": "5 mm", "handedness": "up"}}}, "hair.curl.handedness", "must be one of"),
        ({"environment": {"humidity": 65}}, "environment.humidity", "out of range"),
        ({"environment": {"gravity": -9.81}}, "environment.gravity", "magnitude"),
        ({"solver": {"tolerance": 0}}, "solver.tolerance", "out of range"),
        ({"output": {"vtp": "yes"}}, "output.vtp", "true or false"),
    ],
)
def test_bad_input_names_key_value_and_allowed(raw, key, fragment):
    with pytest.raises(SceneError) as e:
        load_scene(raw)
    assert e.value.key == key
    assert fragment in str(e.value)
    assert key in str(e.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(SceneError, match="file not found"):
        load_scene(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[hair\nlength = 3")
    with pytest.raises(SceneError, match="not valid TOML"):
        load_scene(bad)


def test_unbuilt_sections_are_rejected_not_ignored():
    from hairfield.scene import NOT_IMPLEMENTED_SECTIONS

    for name in NOT_IMPLEMENTED_SECTIONS:
        if "." in name:
            continue
        raw = {name: [{"position": [0, 0, 0]}]} if name == "probe" else {name: {}}
        with pytest.raises(NotImplementedYetError, match="not implemented yet"):
            load_scene(raw)


def test_toml_file_with_relative_units(tmp_path: Path):
    p = tmp_path / "s.toml"
    p.write_text('[hair]\nlayout = "tress"\ncount = 7\nlength = "20 cm"\nsegments = 30\n'
                 'cross_section = ["3 mm", "2 mm"]\ncurl = { radius = "4 mm", pitch = "15 mm", handedness = "left" }\n')
    sc = load_scene(p)
    assert sc.hair.count == 7 and sc.hair.curl.handedness == "left"
    assert sc.hair.cross_section == pytest.approx((0.003, 0.002))
    d = scene_to_dict(sc)
    assert d["hair"]["curl"]["pitch"] == pytest.approx(0.015)


def test_schema_rows_cover_the_contract_keys():
    keys = {k for k, _, _ in schema_rows()}
    for k in ["hair.layout", "hair.count", "hair.length", "hair.segments", "hair.root", "hair.direction",
              "hair.cross_section", "hair.curl", "environment.humidity", "environment.temperature",
              "environment.gravity", "material.youngs_modulus", "material.shear_modulus", "material.density",
              "material.diameter", "solver.tolerance", "solver.max_iterations", "output.directory"]:
        assert k in keys, k


def test_every_scene_key_is_documented():
    import re

    doc = (Path(__file__).resolve().parents[1] / "docs" / "scene.md").read_text()
    words = set(re.findall(r"`([a-z0-9_]+)`", doc)) | set(re.findall(r"\b([a-z0-9_]+) =", doc))
    missing = [k for k, _, _ in schema_rows() if k.split(".")[-1] not in words]
    assert not missing, f"keys missing from docs/scene.md: {missing}"


def test_keys_show_defaults_with_units_that_parse_back(capsys):
    import dataclasses
    import math

    from hairfield.cli import main
    from hairfield.scene import _SECTIONS, PARSER_DIMENSIONS, Curl, FemPlane, Grid, Probe, _Context

    rows = {k: d for k, d, _ in schema_rows()}
    assert rows["environment.temperature"] == "25 degC"
    assert rows["hair.comb_angle"] == "60 deg"
    assert rows["environment.humidity"] == "65 %"
    assert rows["hair.length"] == "30 cm" and rows["coulomb.regularisation"] == "50 um"
    assert rows["head.semi_axes"] == "[7.5, 9.5, 11.5] cm"
    assert rows["environment.gravity"] == "[0, 0, -9.81] m/s^2"
    assert rows["charge.line_density"] == "0 statC/cm" and rows["charge.tracer_density"] == "330 /m"
    assert rows["hair.segments"] == "absent" and rows["output.vtp"] == "true" and rows["hair.layout"] == '"tress"'
    # every scalar quantity's text parses back to its default
    ctx = _Context(Path.cwd())
    classes = {**_SECTIONS, "probe": Probe, "hair.curl": Curl, "output.grid": Grid, "fem.plane": FemPlane}
    checked = 0
    for prefix, cls in classes.items():
        for f in dataclasses.fields(cls):
            parse = f.metadata.get("parse")
            if parse in PARSER_DIMENSIONS and isinstance(f.default, float):
                text = rows[f"{prefix}.{f.name}"]
                assert math.isclose(parse(text, f.name, ctx), f.default, rel_tol=1e-6, abs_tol=1e-300), (f.name, text)
                checked += 1
    assert checked > 20
    assert main(["keys"]) == 0
    out = capsys.readouterr().out
    assert "25 degC" in out and "60 deg" in out and "default" in out.splitlines()[0]
