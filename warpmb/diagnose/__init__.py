"""Diagnostics of trained models, stored evaluation episodes and run folders.

    python -m warpmb.diagnose --help                 # the diagnostics, one line each
    python -m warpmb.diagnose NAME [ARGS ...]        # one of them; NAME --help for its arguments

Each diagnostic is a module here with ``main(argv) -> int``; ``DIAGNOSTICS`` names them with the
first line of each module's docstring (the listing does not import them: several load torch and
dm_control).
"""

from __future__ import annotations

DIAGNOSTICS: dict[str, str] = {
    "finger_trap": "Which finger-spin episodes of an ablation store got trapped at the joint limits.",
    "walker_getup": "Whether the walker got back up after a fall at the start of its episode "
                    "(most of them start with one).",
    "head_probe": "Per-dimension one-step fit of trained ensembles on their dataset's test split.",
    "mse_by_dim": "The 0.5 s multi-step MSE of checkpoints split by observation dimension and field.",
    "plan_disagreement": "What a disagreement penalty sees: an ensemble's predicted returns at states "
                         "of a stored episode.",
    "plan_precision": "How much mixed precision changes what the planner picks: one checkpoint ranking "
                      "the same sequences at fp32 and at 16 bits.",
    "summarize_runs": "Markdown tables of a run folder: per-level returns, training, planning.",
}
"""Name -> one-line description (the first line of the module's docstring)."""


def prog(name: str) -> str:
    """The command line that runs diagnostic ``name`` (argparse's ``prog``)."""
    return f"python -m warpmb.diagnose {name}"
