import json

import pytest

from expres.clients.sim.domains import DomainError, DomainSpec, domain_names, load_domain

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


def test_a_preset_loads_by_version_and_an_unknown_version_names_what_exists():
    for name in PRESETS:
        spec = load_domain(name)
        assert spec.label == f"{name}@{spec.version}"
        assert load_domain(spec.label) == spec  # the current version by its label
    with pytest.raises(DomainError, match="no version 999"):
        load_domain("target@999")
    with pytest.raises(DomainError, match="must be a number"):
        load_domain("target@latest")


def test_an_archived_version_loads_by_label_and_can_be_extended(tmp_path, monkeypatch):
    import expres.clients.sim.domains as domains

    archive = tmp_path / "archive"
    archive.mkdir()
    (archive / "target@1.yaml").write_text("name: target\nversion: 1\nextends: source\ndescription: old\n")
    monkeypatch.setattr(domains, "ARCHIVE_DIR", archive)
    old = load_domain("target@1")
    assert old.label == "target@1" and old.description == "old" and old.camera == load_domain("source").camera
    user = tmp_path / "mine.yaml"
    user.write_text("extends: target@1\nname: mine\n")
    mine = load_domain(str(user))
    assert mine.label == "mine@1" and mine.table == old.table  # a child is its own version


def test_camera_randomization_draws_reproducible_poses_inside_its_bounds():
    import numpy as np

    from expres.clients.sim.domains import CameraRandomization

    source = load_domain("source")
    assert CameraRandomization().sample(source, np.random.default_rng(0)) is source  # off: unchanged
    jitter = CameraRandomization(0.04, 4.0)
    poses = [jitter.sample(source, np.random.default_rng(seed)).camera for seed in range(50)]
    assert poses[0] == jitter.sample(source, np.random.default_rng(0)).camera
    assert len({p.pos_offset for p in poses}) == 50
    for pose in poses:
        assert max(abs(v) for v in pose.pos_offset) <= 0.04
        assert max(abs(pose.pan_deg), abs(pose.tilt_deg), abs(pose.roll_deg)) <= 4.0
    spread = np.array([p.pos_offset for p in poses])
    assert spread.std(axis=0).min() > 0.01  # uniform over +-4 cm, not a narrow cluster
    target = load_domain("target")
    moved = jitter.sample(target, np.random.default_rng(1)).camera
    assert abs(moved.pan_deg - target.camera.pan_deg) <= 4.0  # around the domain's own pose
    with pytest.raises(ValueError, match="position_m"):
        CameraRandomization(0.5, 1.0)


def test_every_archived_version_loads_and_the_ood_variants_follow_their_target_version():
    from expres.clients.sim.domains import ARCHIVE_DIR

    archived = sorted(p.stem for p in ARCHIVE_DIR.glob("*.yaml"))
    assert "target@1" in archived
    for label in archived:
        assert load_domain(label).label == label
    old, new = load_domain("target@1"), load_domain("target")
    assert new.version > old.version and new.camera != old.camera
    for name in ("ood_background", "ood_objects", "ood_reflective", "ood_size", "ood_appearance"):
        assert load_domain(f"{name}@1").camera == old.camera, name
        assert load_domain(name).camera == new.camera, name


def test_ood_version_3_is_version_2s_shift_scaled_as_its_file_says():
    import re
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))
    from calibrate_ood import interpolated

    from expres.clients.sim.domains import DomainSpec

    target = load_domain("target")
    for name in ("ood_background", "ood_objects", "ood_reflective", "ood_size", "ood_appearance"):
        v2, v3 = load_domain(f"{name}@2"), load_domain(name)
        assert (v2.version, v3.version) == (2, 3), name
        scale = float(re.search(r"\(([\d.]+) of version 2's shift\)", v3.description).group(1))
        expected = DomainSpec.model_validate(interpolated(target, v2, scale))
        labels = {"name", "description", "version"}
        assert expected.model_dump(exclude=labels) == v3.model_dump(exclude=labels), name
        # the method's ends: scale 1 is version 2 itself, scale 0 is target
        assert DomainSpec.model_validate(interpolated(target, v2, 1.0)).table == v2.table
        assert DomainSpec.model_validate(interpolated(target, v2, 0.0)).camera == target.camera
