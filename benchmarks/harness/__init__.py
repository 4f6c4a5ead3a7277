"""What the benchmark drivers share: command lines, results files, runs, reports and statistics.

Drivers run as `python benchmarks/<name>.py`, so benchmarks/ is on sys.path and they import
`from harness import ...` (the names below) or a module of it (`from harness.sketch_error import ...`).
"""

from .cli import (
    add_flags,
    as_typed,
    make_parser,
    parse_arm_seeds,
    parse_ints,
    parse_list,
    parse_sizes,
    parse_unique,
    require_positive,
)
from .report import ARM_COLORS, fmt, markdown_table, stage_counts
from .results import load_results, read_json, set_result, update_results, write_json
from .runs import checkpoint_dir, checkpoint_steps, run_logged, say
from .stats import wilson

__all__ = [
    "ARM_COLORS",
    "add_flags",
    "as_typed",
    "checkpoint_dir",
    "checkpoint_steps",
    "fmt",
    "load_results",
    "make_parser",
    "markdown_table",
    "parse_arm_seeds",
    "parse_ints",
    "parse_list",
    "parse_sizes",
    "parse_unique",
    "read_json",
    "require_positive",
    "run_logged",
    "say",
    "set_result",
    "stage_counts",
    "update_results",
    "wilson",
    "write_json",
]
