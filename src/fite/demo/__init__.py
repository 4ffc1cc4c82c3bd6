"""``fite demo``: the embedded default, every stage end to end, with a report."""

from fite.demo.pipeline import DemoResult, StageRecord, run_demo, stage_commands

__all__ = ["DemoResult", "StageRecord", "run_demo", "stage_commands"]
