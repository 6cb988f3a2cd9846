import json

import pytest

from clients.sim.domains import DomainError, DomainSpec, domain_names, load_domain

PRESETS = [
    "source",
    "target",
    "ood_background",
    "ood_objects",
    "ood_reflective",
    "ood_size",
    "ood_appearance",
]


def test_every_preset_loads_and_is_named_after_its_file():
    assert sorted(domain_names()) == sorted(PRESETS)
    for name in PRESETS:
        assert load_domain(name).name == name


def test_target_differs_from_source_in_light_table_camera_and_spawn():
    source, target = load_domain("source"), load_domain("target")
    assert target.lighting != source.lighting
    assert target.table.colour != source.table.colour
    assert target.camera.pos_offset != (0.0, 0.0, 0.0)
    assert target.spawn.offset != source.spawn.offset


def test_ood_variants_extend_the_target():
    target = load_domain("target")
    for name in ("ood_background", "ood_objects", "ood_reflective", "ood_size", "ood_appearance"):
        variant = load_domain(name)
        assert variant.camera == target.camera and variant.spawn == target.spawn, name
    assert load_domain("ood_background").table.texture == "plaid"
    assert load_domain("ood_reflective").table.reflectance > 0
    assert load_domain("ood_objects").style("small_bowl").variant == "wide"
    assert load_domain("ood_size").style("pringles_can").size_scale != 1.0
    assert load_domain("ood_appearance").style("sevenup_can").colour is not None


def test_a_user_domain_from_yaml_extends_a_preset(tmp_path):
    path = tmp_path / "my_lab.yaml"
    path.write_text("extends: target\ntable:\n  colour: [0.1, 0.5, 0.1]\ndistractors:\n  count: 2\n")
    spec = load_domain(path)
    assert spec.name == "my_lab"
    assert spec.table.colour == (0.1, 0.5, 0.1)
    assert spec.table.texture == load_domain("target").table.texture  # inherited
    assert spec.distractors.count == 2


def test_a_user_domain_from_json(tmp_path):
    raw = load_domain("source").model_dump(mode="json")
    raw["name"] = "json_lab"
    raw["camera"]["tilt_deg"] = 4.0
    path = tmp_path / "lab.json"
    path.write_text(json.dumps(raw))
    spec = load_domain(str(path))
    assert spec.name == "json_lab" and spec.camera.tilt_deg == 4.0
    assert isinstance(load_domain(spec), DomainSpec)


def test_unknown_field_is_rejected_with_its_path(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("extends: source\ntable:\n  colour: [0.1, 0.1, 0.1]\n  glitter: true\n")
    with pytest.raises(DomainError, match=r"table\.glitter: unknown field"):
        load_domain(path)


def test_out_of_range_value_is_rejected_with_its_path(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("extends: source\ncamera:\n  pan_deg: 45\n")
    with pytest.raises(DomainError, match=r"camera\.pan_deg: .*less than or equal to 20"):
        load_domain(path)
    path.write_text("extends: source\ntable:\n  colour: [1.5, 0.1, 0.1]\n")
    with pytest.raises(DomainError, match=r"table\.colour\.0"):
        load_domain(path)


def test_unknown_object_and_variant_are_rejected(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("extends: source\nobjects:\n  teapot: {size_scale: 1.0}\n")
    with pytest.raises(DomainError, match="unknown object 'teapot'"):
        load_domain(path)
    path.write_text("extends: source\nobjects:\n  mug: {variant: square}\n")
    with pytest.raises(DomainError, match="variant 'square' is not one of"):
        load_domain(path)


def test_unknown_name_and_missing_file_list_what_is_valid(tmp_path):
    with pytest.raises(DomainError, match=r"unknown domain 'mars'; expected one of \[.*'source'.*\]"):
        load_domain("mars")
    with pytest.raises(DomainError, match="does not exist"):
        load_domain(tmp_path / "absent.yaml")


def test_malformed_file_and_extends_cycle(tmp_path):
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(DomainError, match="not valid JSON"):
        load_domain(broken)
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("extends: b.yaml\n")
    b.write_text("extends: a.yaml\n")
    with pytest.raises(DomainError, match="cycle"):
        load_domain(a)


def test_structure_key_separates_recompiles_from_in_place_changes():
    source, target = load_domain("source"), load_domain("target")
    assert source.structure_key() != load_domain("ood_objects").structure_key()
    recoloured = source.model_copy(update={"lighting": target.lighting, "camera": target.camera})
    assert recoloured.structure_key() == source.structure_key()
