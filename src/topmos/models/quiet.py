"""Library messages that are understood and say nothing to a topmos user, silenced where they
arise (each one named with why), so that a command prints its own lines and real warnings.

Called by the trainer factory and by inference (:func:`topmos.mos.evaluate.resolve_device`);
idempotent. Everything else (a real problem reported by a library) still shows.
"""

from __future__ import annotations

import logging
import warnings

#: (warning message regex, why it is noise here)
QUIET_WARNINGS = (
    # CSVLogger: the run folder already holds config.yaml / fewshot.json written by topmos
    (r".*exists and is not empty.*", "the run folder is topmos's own"),
    # the profiles choose the loader workers (0 on the CPU profiles, on purpose)
    (r".*does not have many workers.*", "workers are a profile setting"),
    # Lightning's own use of a deprecated torch API; nothing a user can change
    (r".*LeafSpec.*deprecated.*", "inside Lightning"),
    (r".*treespec.*deprecated.*", "inside Lightning"),
    # logging at every step is a profile setting (log_every_n_steps) on tiny CPU runs
    (r".*number of training batches.*is smaller than the logging interval.*", "profile setting"),
)

#: loggers whose INFO lines are adverts or restate the chosen device
QUIET_LOGGERS = {
    "lightning.pytorch.utilities.rank_zero": logging.WARNING,  # GPU/TPU/HPU lines, 'Tip:' adverts
    "lightning.fabric.utilities.rank_zero": logging.WARNING,
    "lightning.pytorch.accelerators.cuda": logging.WARNING,  # LOCAL_RANK / CUDA_VISIBLE_DEVICES
    "torch.fx._symbolic_trace": logging.ERROR,  # is_fx_tracing API note, not about topmos
}


def quiet_libraries() -> None:
    """Install the filters above (process-wide)."""
    for pattern, _why in QUIET_WARNINGS:
        warnings.filterwarnings("ignore", message=pattern)
    for name, level in QUIET_LOGGERS.items():
        logging.getLogger(name).setLevel(level)
