"""Configuration: sections are the library's own classes, one name and one default per setting, bad
values and unknown names refused at load with the profile, section and field named."""

import dataclasses

import pytest

from resources.config import SECTIONS, SweetConfig, load_profile, settings_of
from sweet_pipeline.evaluation.edit_filter import FilterThresholds
from sweet_pipeline.predictor.configuration_goal_diffusion import PredictorSettings, PredictorTrainConfig


@pytest.mark.parametrize("section, library_class", [("predictor", PredictorSettings),
                                                     ("predictor_training", PredictorTrainConfig),
                                                     ("edit_filter", FilterThresholds)])
def test_a_section_has_exactly_the_library_fields_and_defaults(section, library_class):
    model = SECTIONS[section]
    assert model.library_class is library_class
    assert list(model.model_fields) == [f.name for f in dataclasses.fields(library_class)]
    # an unset section builds the library's own default object
    assert model().build() == library_class()
    assert all(f.metadata.get("help") for f in dataclasses.fields(library_class)), "every field says what it is"


def test_no_section_field_is_written_again_as_a_flat_setting():
    flat = set(SweetConfig.model_fields)
    for section, model in SECTIONS.items():
        assert not {f"{section}_{name}" for name in model.model_fields} & flat


def test_profiles_reach_the_library_in_one_hop():
    cpu = load_profile("cpu")
    settings, training = cpu.predictor.build(), cpu.predictor_training.build()
    assert isinstance(settings, PredictorSettings) and settings.crop_ratio == 1.0 and settings.image_size == 64
    assert settings.prediction_type == "sample" and training.steps == 1000 and training.lr == 1e-3
    # fields the profile leaves out keep the library's default
    assert settings.horizon == PredictorSettings().horizon and training.grad_clip == PredictorTrainConfig().grad_clip
    assert load_profile("tiny").edit_filter.build().require_gripper_state is False


def test_a_profile_inherits_another_and_overrides_sizes_field_by_field():
    cpu, full = load_profile("cpu"), load_profile("cpu-full")
    assert full.profile == "cpu-full" and full.predictor_training.steps == 2000 and full.episodes_per_task == 24
    # what cpu-full does not write is cpu's, sections field by field
    assert full.predictor_training.lr == cpu.predictor_training.lr == 1e-3
    # cpu-full writes one predictor field (the whole backbone) and inherits the others
    from dataclasses import replace

    assert full.predictor.build().backbone_stages == 4 and cpu.predictor.build().backbone_stages == 3
    assert full.predictor.build() == replace(cpu.predictor.build(), backbone_stages=4)
    assert full.task_episodes == cpu.task_episodes
    assert full.settings_hash("trained_predictor") != cpu.settings_hash("trained_predictor")


def test_an_inheritance_cycle_or_unknown_parent_is_named():
    from resources.config import profile_values

    with pytest.raises(ValueError, match=r"profile 'a' inherits in a cycle \(a -> b -> a\)"):
        profile_values({"a": {"inherits": "b"}, "b": {"inherits": "a"}}, "a")
    with pytest.raises(KeyError, match=r"unknown profile 'gone'.*'a' inherits it"):
        profile_values({"a": {"inherits": "gone"}}, "a")
    values = profile_values({"a": {"x": 1, "predictor": {"image_size": 64, "crop_ratio": 1.0}},
                             "b": {"inherits": "a", "predictor": {"image_size": 84}}}, "b")
    assert values == {"x": 1, "predictor": {"image_size": 84, "crop_ratio": 1.0}}


def test_a_bad_section_value_names_profile_section_and_field():
    with pytest.raises(ValueError, match=r"profile 'cpu'.*setting predictor\.crop_ratio = 1\.5: must be <= 1"):
        load_profile("cpu", {"predictor": {"crop_ratio": 1.5}})
    with pytest.raises(ValueError, match=r"predictor\.inference_sampler = 'euler': choose one of"):
        load_profile("cpu", {"predictor": {"inference_sampler": "euler"}})
    with pytest.raises(ValueError, match=r"predictor\.n_action_steps = 20: at most horizon"):
        load_profile("cpu", {"predictor": {"n_action_steps": 20}})
    with pytest.raises(ValueError, match=r"edit_filter\.gripper_px_max = -1"):
        load_profile("cpu", {"edit_filter": {"gripper_px_max": -1}})


def test_unknown_and_renamed_settings_are_named():
    with pytest.raises(ValueError, match=r"unknown setting predictor\.crop \(fields of predictor: image_size"):
        load_profile("cpu", {"predictor": {"crop": 1.0}})
    with pytest.raises(ValueError, match=r"'predictor_crop_ratio' \(it is now predictor\.crop_ratio\)"):
        load_profile("cpu", {"predictor_crop_ratio": 1.0})
    with pytest.raises(ValueError, match=r"'filter_gripper_max' \(it is now edit_filter\.gripper_px_max\)"):
        load_profile("cpu", {"filter_gripper_max": 0.2})


def test_a_user_file_sets_one_field_of_a_section_and_keeps_the_rest(tmp_path, monkeypatch):
    user = tmp_path / "mine.toml"
    user.write_text("eval_seed_base = 990000\n[predictor]\nimage_size = 84\n")
    monkeypatch.setenv("SWEET_CONFIG", str(user))
    cpu = load_profile("cpu")
    assert cpu.eval_seed_base == 990_000 and cpu.predictor.image_size == 84
    assert cpu.predictor.crop_ratio == 1.0 and cpu.predictor.prediction_type == "sample"  # the profile's, kept


def test_the_settings_hash_follows_a_section_field():
    cpu = load_profile("cpu")
    changed = load_profile("cpu", {"predictor": {"crop_ratio": 0.9}})
    assert cpu.settings_hash("trained_predictor") != changed.settings_hash("trained_predictor")
    assert cpu.settings_hash("filtered_edits") == changed.settings_hash("filtered_edits")
    assert "predictor" in settings_of("trained_predictor") and "edit_filter" in settings_of("filtered_edits")


def test_a_bad_executor_setting_names_the_file_it_came_from(tmp_path, monkeypatch):
    bad = tmp_path / "cluster.toml"
    bad.write_text('executor = {kind = "multiprocess", max_concurent = 2}\n')
    monkeypatch.setenv("SWEET_CONFIG", str(bad))
    where = rf"profile 'tiny' with SWEET_CONFIG={bad}"
    with pytest.raises(ValueError, match=rf"{where}: setting executor \(kind multiprocess\).*max_concurent"):
        load_profile("tiny")
    bad.write_text('executor = {kind = "slurm"}\n')
    with pytest.raises(ValueError, match=rf"SWEET_CONFIG={bad}: setting executor.kind = 'slurm'"):
        load_profile("tiny")


def test_a_task_overrides_predictor_fields_and_a_bad_override_is_named_at_load():
    cfg = load_profile("cpu", {"task_predictor": {"can": {"image_size": 128}},
                               "task_predictor_training": {"can": {"steps": 2500}}})
    assert cfg.predictor_for("can").image_size == 128 and cfg.predictor_for("lift").image_size == 64
    assert cfg.predictor_for("can").crop_ratio == 1.0  # the rest of the section is the profile's
    assert cfg.predictor_training_for("can").steps == 2500 and cfg.predictor_training_for("lift").steps == 1000
    assert cfg.settings_hash("trained_predictor") != load_profile("cpu").settings_hash("trained_predictor")
    with pytest.raises(ValueError, match=r"task_predictor\.can: unknown field\(s\) \['size'\]"):
        load_profile("cpu", {"task_predictor": {"can": {"size": 128}}})
    with pytest.raises(ValueError, match=r"task_predictor_training\.can: .*steps"):
        load_profile("cpu", {"task_predictor_training": {"can": {"steps": 0}}})
    with pytest.raises(ValueError, match=r"task_predictor\.stack: not a task"):
        load_profile("cpu", {"task_predictor": {"stack": {"image_size": 96}}})


def test_lora_only_options_reach_the_lora_stage_and_not_the_base():
    """planner_lora_options: read by planner_lora alone, so changing one leaves the base editor's version (and
    run) alone; kontext-tiny takes anchor_on_init from it, and refuses what it does not know; flux-kontext has
    none."""
    from sweet_pipeline.backends import make_backend

    config = load_profile("tiny")
    assert config.planner_lora_options == {"anchor_on_init": True, "lora_trains_change_head": True}
    assert config.planner_options == {}
    changed = load_profile("tiny", {"planner_lora_options": {}})
    assert config.settings_hash("planner_base") == changed.settings_hash("planner_base")
    assert config.settings_hash("planner_lora") != changed.settings_hash("planner_lora")
    assert config.planner_backend_settings().lora_options == {}
    settings = config.planner_backend_settings(lora=True)
    assert make_backend("planner", "kontext-tiny", settings).lora_settings["anchor_on_init"] is True
    unanchored = make_backend("planner", "kontext-tiny", changed.planner_backend_settings(lora=True))
    assert unanchored.lora_settings["anchor_on_init"] is False
    misspelt = load_profile("tiny", {"planner_lora_options": {"anchor": True}})
    with pytest.raises(ValueError, match="anchor_on_init"):
        make_backend("planner", "kontext-tiny", misspelt.planner_backend_settings(lora=True))
    with pytest.raises(ValueError, match="no LoRA-only options"):
        make_backend("planner", "flux-kontext", settings)


def test_per_task_counts_name_a_task_and_key_only_their_own_asset():
    """planner_displaced_exemplars is per task: an unknown task or a negative count is refused at load, and a
    change keys the counterfactual exemplars, not the planner's training."""
    cfg = load_profile("cpu", {"planner_displaced_exemplars": {"can": 96, "square": 10}})
    assert cfg.planner_displaced_exemplars == {"can": 96, "square": 10}
    base = load_profile("cpu")
    assert cfg.settings_hash("counterfactual_exemplars") != base.settings_hash("counterfactual_exemplars")
    assert cfg.settings_hash("planner_lora") == base.settings_hash("planner_lora")
    with pytest.raises(ValueError, match=r"planner_displaced_exemplars\.stack: not a task"):
        load_profile("cpu", {"planner_displaced_exemplars": {"stack": 10}})
    with pytest.raises(ValueError, match=r"planner_displaced_exemplars\.can = -1: must be >= 0"):
        load_profile("cpu", {"planner_displaced_exemplars": {"can": -1}})
    with pytest.raises(ValueError, match=r"task_episodes\.stack: not a task"):
        load_profile("cpu", {"task_episodes": {"stack": 10}})
