"""End-to-end runs of the paper's protocol: configuration, cached stages, report."""

from ganloc.pipeline.config import DEFAULTS, PRESETS, load_config, parse_override
from ganloc.pipeline.experiment import run_pipeline
from ganloc.pipeline.report import write_report
from ganloc.pipeline.stages import StageRunner

__all__ = ["DEFAULTS", "PRESETS", "StageRunner", "load_config", "parse_override", "run_pipeline",
           "write_report"]
