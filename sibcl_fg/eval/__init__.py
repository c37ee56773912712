"""sibcl_fg.eval: the paper's metrics (``metrics``) for ``sibcl-fg evaluate``."""

from sibcl_fg.eval.metrics import (
    POSITION_THRESHOLDS_M,
    YAW_THRESHOLDS_DEG,
    axis_stats,
    metrics_dict,
    print_table,
    recall,
    table_header,
    table_row,
)

__all__ = [
    "POSITION_THRESHOLDS_M",
    "YAW_THRESHOLDS_DEG",
    "axis_stats",
    "metrics_dict",
    "print_table",
    "recall",
    "table_header",
    "table_row",
]
