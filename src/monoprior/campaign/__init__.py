"""The training campaign's library (``scripts/campaign.py`` is its entry point): the cached evaluation
of a weights file on the validation (and, for tables only, test) sets, the score that ranks candidates,
a run folder's bookkeeping (:mod:`.evaluation`), the tables of docs/ablation.md (:mod:`.tables`) and
the shipped weights' model cards (:mod:`.cards`). Above ``training`` and ``pipeline`` (it runs both),
below ``cli``."""

from .evaluation import EVAL_PROTOCOL, NAMES, PRIOR_NAME, SCORE_SETS, evaluate, run_summary, score

__all__ = ["EVAL_PROTOCOL", "NAMES", "PRIOR_NAME", "SCORE_SETS", "evaluate", "run_summary", "score"]
