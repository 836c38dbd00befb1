"""Partitions shared by the stages: one per task; the closed loop's task x (variant, seed block) cells."""

from dagster import DynamicPartitionsDefinition, MultiPartitionsDefinition, StaticPartitionsDefinition

from sweet_pipeline.predictor.configuration_goal_diffusion import VARIANTS
from sweet_pipeline.tasks import TASK_NAMES

task_partitions = StaticPartitionsDefinition(list(TASK_NAMES))

# one partition per recording dropped into the drop folder (file or directory name), added by the sensor
recording_partitions = DynamicPartitionsDefinition(name="recordings")

CELL_DIMENSION = "variant_block"  # sorts after "task", so keys read "lift|mix@b0" (Dagster orders dimensions by name)


def evaluation_cells(blocks: int) -> list[str]:
    """The second dimension of the closed loop: predictor variant x seed block, ``mix@b0`` ... (block i holds
    the evaluation's seeds i*eval_block_trials .. (i+1)*eval_block_trials - 1)."""
    return [f"{v}@b{i}" for v in VARIANTS for i in range(blocks)]


def evaluation_partitions(blocks: int) -> MultiPartitionsDefinition:
    return MultiPartitionsDefinition({"task": task_partitions,
                                      CELL_DIMENSION: StaticPartitionsDefinition(evaluation_cells(blocks))})


def cell_key(task: str, variant: str, block: int) -> str:
    """The multi-partition key string of one evaluation cell ("lift|mix@b0")."""
    return f"{task}|{variant}@b{block}"


def parse_cell(partition: str) -> tuple[str, str, int]:
    """``"lift|mix@b0"`` -> ("lift", "mix", 0); anything else is a ValueError naming the key."""
    try:
        task, cell = partition.split("|")
        variant, block = cell.split("@b")
        if variant in VARIANTS and task in TASK_NAMES:
            return task, variant, int(block)
    except ValueError:
        pass
    raise ValueError(f"{partition!r} is not an evaluation partition (task|variant@bN, e.g. lift|mix@b0)")
