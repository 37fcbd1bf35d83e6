"""Pictures. Every figure topmos draws lives in this package (one module per topic); any layer
above ``data`` may call it. matplotlib is used with the non-interactive Agg backend."""

import matplotlib

matplotlib.use("Agg")
