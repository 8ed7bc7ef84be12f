"""Partitions: one dynamic partition per recording sequence (added by the catalogue, and by the sensor)."""

from dagster import DynamicPartitionsDefinition

sequence_partitions = DynamicPartitionsDefinition(name="sequence")
