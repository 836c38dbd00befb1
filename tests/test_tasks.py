import pytest

from sweet_pipeline.tasks import TASK_NAMES, get_task_spec, task_for_env_name


def test_specs_match_the_paper_horizons_and_texts():
    horizons = {name: get_task_spec(name).editing_horizon for name in TASK_NAMES}
    assert horizons == {"lift": 2, "can": 3, "square": 3}
    can = get_task_spec("can")
    assert can.subtask_prompt(2) == ("Grasp the red can and move it to the target area on the right. "
                                     "Step2: Move the grasped red can to the target area on the right.")
    assert get_task_spec("lift").subgoal_step_budgets == (48, 48)
    assert get_task_spec("square").subgoal_step_budgets == (64, 64, 64)
    # the scripted expert cannot carry a can across the bins in 64 steps: its trials get their own budgets
    assert get_task_spec("can").step_budgets(scripted=True) == (96, 96, 32)
    assert get_task_spec("can").step_budgets(scripted=False) == (64, 64, 64)
    assert get_task_spec("lift").step_budgets(scripted=True) == (48, 48)
    assert task_for_env_name("NutAssemblySquare").name == "square"


def test_unknown_task_is_a_clear_error():
    with pytest.raises(KeyError, match="unknown task 'stack'"):
        get_task_spec("stack")
