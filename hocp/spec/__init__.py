"""Problem specs in YAML: loader, validation and the safe expression language."""
from .expr import FUNCTIONS, parse_expr
from .loader import PaperStudy, Study, apply_overrides, build_study, cached_study, load_spec, load_study

__all__ = ["FUNCTIONS", "PaperStudy", "Study", "apply_overrides", "build_study", "cached_study", "load_spec", "load_study", "parse_expr"]
