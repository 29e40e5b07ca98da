"""Ablation studies of the paper's Tables 6 and 7 (``lerobot-layerroute-ablate``).

A tool on top of the policies' existing routing switches and the project's command-line tools:
it runs ``lerobot-layerroute-train``, ``lerobot-eval`` and ``lerobot-layerroute-analyze`` as
subprocesses and reads their outputs, so it never reaches into a policy.

* :mod:`.variants`: the tables' rows as ``--policy.routing.*`` switches;
* :mod:`.config`: the study's flags and the ``--train.* / --eval.* / --analyze.*`` pass-through;
* :mod:`.plan`: run directories, every stage's command line, what is already done;
* :mod:`.runner`: runs the stages (resumable, ``--jobs`` at a time, progress and ETA);
* :mod:`.results` / :mod:`.plots`: results.json / .csv / .md and the figures;
* :mod:`.digests`: per-step hashes of the training batches (same batches across variants);
* :mod:`.presets`: ``--preset=fetch_tiny``, the study that runs on a CPU (``make study``).
"""

from .variants import TABLES, VARIANTS, Table, Variant, resolve_table

__all__ = ["TABLES", "VARIANTS", "Table", "Variant", "resolve_table"]
