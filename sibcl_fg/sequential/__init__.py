"""sibcl_fg.sequential: the sequential localizer of ``sibcl-fg smooth``.

KISS-ICP odometry + per-frame SIBCL satellite fixes, fused in GTSAM, over one drive:

* :mod:`.modes`: what each mode does (one table);
* :mod:`.config`: :class:`SmoothConfig` and its loader;
* :mod:`.localizer`: :class:`SequentialLocalizer`, whose ``run()`` is the per-frame loop
  load -> truth -> odometry -> prior -> fix -> fuse, then batch smoothing, evaluation and the
  outputs; :func:`smooth` runs it;
* :mod:`.fixer`: the SIBCL fix of one frame; :mod:`.satcache`: the satellite feature windows;
* :mod:`.records`: the per-frame records and the ``frames.csv`` / ``trajectory.csv`` tables;
* :mod:`.summary` and :mod:`.writer`: ``summary.json`` and the files of a finished run;
* :mod:`.progress`: the saved progress a killed run resumes from;
* :mod:`.calibrate`: the fix calibration fitted on runs.
"""

from .calibrate import calibrate_fixes
from .config import SmoothConfig, load_smooth_config
from .fixer import SEARCH_MIN_WINDOW_M, load_model, search_window
from .localizer import SequentialLocalizer, smooth
from .modes import MODES, Mode
from .records import FRAMES_COLUMNS, TRAJECTORY_COLUMNS, FrameRecord, read_frames_csv
from .satcache import SatFeatureCache

__all__ = [
    "FRAMES_COLUMNS",
    "MODES",
    "SEARCH_MIN_WINDOW_M",
    "TRAJECTORY_COLUMNS",
    "FrameRecord",
    "Mode",
    "SatFeatureCache",
    "SequentialLocalizer",
    "SmoothConfig",
    "calibrate_fixes",
    "load_model",
    "load_smooth_config",
    "read_frames_csv",
    "search_window",
    "smooth",
]
