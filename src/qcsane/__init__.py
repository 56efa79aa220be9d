"""qcsane: QC_SANE, robust continuous control with spiking actor ensembles and quantile critics."""

__version__ = "0.1.0"

from qcsane.caches import use_compile_cache  # noqa: E402

use_compile_cache()  # before torch compiles anything: Inductor reads its cache folder once

from qcsane.algorithm import QCSANE  # noqa: E402
from qcsane.config import Config, ConfigError  # noqa: E402
from qcsane.model import Model, ModelError  # noqa: E402
from qcsane.runtime import Runtime  # noqa: E402

__all__ = ["QCSANE", "Config", "ConfigError", "Model", "ModelError", "Runtime", "__version__"]
