"""Partitions shared by the stages: one per task."""

from dagster import DynamicPartitionsDefinition, StaticPartitionsDefinition

from sweet_pipeline.tasks import TASK_NAMES

task_partitions = StaticPartitionsDefinition(list(TASK_NAMES))

# one partition per recording dropped into the drop folder (file or directory name), added by the sensor
recording_partitions = DynamicPartitionsDefinition(name="recordings")
