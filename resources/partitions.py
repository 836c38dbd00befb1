"""Partitions shared by the stages: one per task."""

from dagster import StaticPartitionsDefinition

from sweet_pipeline.tasks import TASK_NAMES

task_partitions = StaticPartitionsDefinition(list(TASK_NAMES))
