"""End-to-end runs of the paper's protocol: configuration, cached stages, report."""

from ganloc.pipeline.config import DEFAULTS, PRESETS, load_config, parse_override
from ganloc.pipeline.experiment import check_config, run_pipeline, validate
from ganloc.pipeline.report import write_report
from ganloc.pipeline.runner import StageRunner
from ganloc.pipeline.stages import STAGE_NAMES

__all__ = ["DEFAULTS", "PRESETS", "STAGE_NAMES", "StageRunner", "check_config", "load_config",
           "parse_override", "run_pipeline", "validate", "write_report"]
