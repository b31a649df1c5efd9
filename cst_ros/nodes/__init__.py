# first: a stop request while the heavy imports run is remembered, not raised
from cst_ros.ros import early_signals  # noqa: F401
