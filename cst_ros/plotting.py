"""matplotlib for the commands' --plot options: optional, headless."""

from typing import Any


def pyplot() -> Any:
    """matplotlib.pyplot with the Agg backend, or a clear exit if matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("--plot needs matplotlib: pip install 'cst_ros[plot]'") from None
    return plt
