"""qcsane: QC_SANE, robust continuous control with spiking actor ensembles and quantile critics."""

from qcsane.config import Config, ConfigError

__version__ = "0.1.0"
__all__ = ["Config", "ConfigError", "__version__"]
